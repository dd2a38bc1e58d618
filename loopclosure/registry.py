"""A named registry of factories (descriptors, segmenters): register by decorator, build by name."""
from __future__ import annotations

from typing import Callable, Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """`kind` names what is registered, for the error message of an unknown name."""

    def __init__(self, kind: str):
        self.kind = kind
        self._factories: dict[str, Callable[..., T]] = {}

    def register(self, name: str) -> Callable:
        """Class decorator adding a factory under `name`."""

        def wrap(cls):
            self._factories[name] = cls
            return cls

        return wrap

    def names(self) -> list[str]:
        return sorted(self._factories)

    def build(self, name: str, **params) -> T:
        """The object registered as `name`, built with `params`; ConfigError on unknown names."""
        if name not in self._factories:
            from slam.errors import ConfigError

            raise ConfigError(f"unknown {self.kind} {name!r}; available: {', '.join(self.names())}")
        return self._factories[name](**params)
