"""Named plug-ins (descriptors, segmenters, readers, odometry kinds), one style for all: a table
of name -> "module:attribute", imported when a name is first built. A plug-in module imports
nothing of its registry, so no import cycle, and a plug-in's heavy dependency (torch, rosbags,
Patchwork++) is only imported when that plug-in is used. A leaf module."""
from __future__ import annotations

import importlib
from typing import Callable, Generic, TypeVar

from slam.errors import ConfigError, DependencyError

T = TypeVar("T")


class Registry(Generic[T]):
    """`kind` names what is registered, for the error message of an unknown name."""

    def __init__(self, kind: str, entries: dict[str, str]):
        self.kind = kind
        self._entries = dict(entries)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def get(self, name: str) -> Callable[..., T]:
        """The factory registered as `name`; ConfigError on unknown names, DependencyError when
        the plug-in's module cannot be imported (a missing optional package)."""
        if name not in self._entries:
            raise ConfigError(f"unknown {self.kind} {name!r}; available: {', '.join(self.names())}")
        module, _, attr = self._entries[name].partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ImportError as e:
            raise DependencyError(f"{self.kind} {name!r} needs {e.name or e}: install it (pip install -e .)") from e

    def build(self, name: str, **params) -> T:
        """The object registered as `name`, built with `params`."""
        return self.get(name)(**params)
