"""Result types shared by descriptors, the index and the SLAM loop."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class LocalMap:
    """A keyframe's dense local map, in the keyframe's sensor frame.

    points: (N,3) float64 metres; labels: (N,) uint32 SemanticKITTI ids or None; view: (M,3) the
    keyframe's own sweep in the same frame (a single scan's map: its points), for tests that need
    one viewpoint (the geometric segmenter's porosity), or None where the map has none.
    """

    points: np.ndarray
    labels: np.ndarray | None = None
    view: np.ndarray | None = None

    def segmenter_view(self) -> np.ndarray:
        """The `view` to segment the map with (`Segmenter.segment`): its keyframe's sweep, or an
        empty one when it has none (a map is not one sweep: no porosity test)."""
        return self.view if self.view is not None else np.zeros((0, 3), np.float32)


@dataclass
class LoopCandidate:
    """A proposed revisit: keyframe `query` looks like older keyframe `match`.

    distance: descriptor distance (smaller is more similar).
    yaw: estimated heading of the query sensor in the match sensor frame, radians, or None
        when the descriptor does not estimate it.
    offset_m: where along the match's heading (x of its sensor frame, m) the descriptor saw the
        query best from, for descriptors with virtual origins (`distance_along`); 0: its own origin,
        or one across its heading.
    """

    query: int
    match: int
    distance: float
    yaw: float | None = None
    offset_m: float = 0.0


@dataclass
class Description:
    """What a descriptor computes for one place.

    vector: (D,) float32 global descriptor, rows comparable by Euclidean distance (for `describe`).
    key: (K,) float32 retrieval key (may equal vector).
    extra: descriptor-specific data for `distance` (e.g. the full Scan Context matrix).
    """

    vector: np.ndarray
    key: np.ndarray
    extra: Any = None


@runtime_checkable
class Descriptor(Protocol):
    name: str

    def describe(self, local_map: LocalMap) -> Description: ...

    def distance(self, query: Description, match: Description) -> tuple[float, float | None]:
        """(distance, yaw in radians of the query sensor in the match sensor frame, or None)."""
        ...
