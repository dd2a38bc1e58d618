"""The segmenter protocol and its registry."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from loopclosure.registry import Registry


@runtime_checkable
class Segmenter(Protocol):
    """Assigns an attribute (see `attributes`) to every point of a cloud in its sensor frame.

    points: (N,3) float metres, sensor frame (z up, sensor at the origin), a single scan or a
    keyframe's local map. labels: (N,) SemanticKITTI ids when the data has them, else None.
    Returns (N,) uint8 attributes.
    """

    name: str

    def segment(self, points: np.ndarray, labels: np.ndarray | None = None) -> np.ndarray: ...


_REGISTRY: Registry[Segmenter] = Registry("segmenter")
register_segmenter = _REGISTRY.register


def available_segmenters() -> list[str]:
    _load_builtin()
    return _REGISTRY.names()


def get_segmenter(name: str, **params) -> Segmenter:
    """Build the segmenter registered as `name`; raises ConfigError on unknown names."""
    _load_builtin()
    return _REGISTRY.build(name, **params)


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
