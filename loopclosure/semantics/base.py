"""The segmenter protocol and its registry."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from slam.registry import Registry


@runtime_checkable
class Segmenter(Protocol):
    """Assigns an attribute (see `attributes`) to every point of a cloud in its sensor frame.

    points: (N,3) float metres, sensor frame (z up, sensor at the origin), a single scan or a
    keyframe's local map. labels: (N,) SemanticKITTI ids when the data has them, else None.
    view: (M,3) the single sweep from the same origin (a local map: its keyframe's scan,
    `LocalMap.segmenter_view`); None: the points are themselves one sweep (a scan); an empty
    (0,3) array: no sweep is known. Returns (N,) uint8 attributes.
    """

    name: str

    def segment(self, points: np.ndarray, labels: np.ndarray | None = None,
                view: np.ndarray | None = None) -> np.ndarray: ...


_REGISTRY: Registry[Segmenter] = Registry("segmenter", {
    "labels": "loopclosure.semantics.labels:LabelSegmenter",
    "geometric": "loopclosure.semantics.geometric:GeometricSegmenter",
    "learned": "loopclosure.semantics.learned:LearnedSegmenter",
})


def available_segmenters() -> list[str]:
    return _REGISTRY.names()


def get_segmenter(name: str, **params) -> Segmenter:
    """Build the segmenter registered as `name`; ConfigError on unknown names."""
    return _REGISTRY.build(name, **params)
