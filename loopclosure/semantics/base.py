"""The segmenter protocol and its registry."""
from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Segmenter(Protocol):
    """Assigns an attribute (see `attributes`) to every point of a cloud in its sensor frame.

    points: (N,3) float metres, sensor frame (z up, sensor at the origin), a single scan or a
    keyframe's local map. labels: (N,) SemanticKITTI ids when the data has them, else None.
    Returns (N,) uint8 attributes.
    """

    name: str

    def segment(self, points: np.ndarray, labels: np.ndarray | None = None) -> np.ndarray: ...


_REGISTRY: dict[str, Callable[..., Segmenter]] = {}


def register_segmenter(name: str) -> Callable:
    """Class decorator adding a segmenter factory under `name`."""

    def wrap(cls):
        _REGISTRY[name] = cls
        return cls

    return wrap


def available_segmenters() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def get_segmenter(name: str, **params) -> Segmenter:
    """Build the segmenter registered as `name`; raises ConfigError on unknown names."""
    _load_builtin()
    if name not in _REGISTRY:
        from slam.errors import ConfigError

        raise ConfigError(f"unknown segmenter {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**params)


def _load_builtin() -> None:
    """Import the built-in segmenter modules so that they register themselves."""
    from loopclosure.semantics import labels  # noqa: F401
    try:
        from loopclosure.semantics import geometric  # noqa: F401
    except ImportError:
        pass
    try:
        from loopclosure.semantics import learned  # noqa: F401
    except ImportError:
        pass
