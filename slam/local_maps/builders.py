"""Keyframe local maps, three kinds behind one interface (`LocalMapBuilder`):

- `dom`: the dynamic occupancy map (slam/local_maps/dom.py) updated by every scan; a keyframe's map is its
  export: the occupied leaves around the keyframe, with majority-vote attributes (no `LocalMap.view`).
- `accumulate`: the scans within +-window/2 of travel around the keyframe, merged and voxelised; its
  view is the keyframe's own (downsampled) scan.
- `scan`: the keyframe's own scan (its own view).

Every kind builds the map of a keyframe once the robot has travelled half a window past it, so
it holds the street on both sides of the keyframe: scale drift of the odometry then stretches it
symmetrically instead of biasing where its origin lies, and a revisit from the opposite
direction sees the same stretch of street.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from loopclosure.semantics.attributes import attributes_from_labels, labels_from_attributes
from loopclosure.types import LocalMap
from slam import geometry
from slam.config import LocalMapConfig
from slam.local_maps.dom import DynamicOccupancyMap


class LocalMapBuilder(Protocol):
    """Fed every scan in order; builds the local map of a keyframe once enough scans followed it.

    travelled: odometry distance (m) from the start at the latest scan.
    """

    travelled: float

    def add_scan(self, T_world_scan: np.ndarray, points: np.ndarray, labels: np.ndarray | None,
                 sigma: float = 0.0, reduced: bool = False) -> None:
        """One scan: (N,3) points in its sensor frame at its odometry pose, optional (N,) labels,
        sigma: the odometry's uncertainty for the step (m; KISS-ICP's adaptive threshold).
        reduced: the points already are the subset `scan_reduction` names (an odometry worker
        sent only that)."""

    def ready(self, centre: float) -> bool:
        """Whether a keyframe at travel `centre` (m) can be built now."""

    def build(self, T_world_keyframe: np.ndarray, centre: float) -> LocalMap:
        """The keyframe's map in its sensor frame."""


class _Travel:
    """Odometry distance travelled, and the half-window rule shared by every builder."""

    def __init__(self, window_m: float):
        self.half_window = window_m / 2.0
        self.travelled = 0.0
        self._last: np.ndarray | None = None

    def advance(self, T_world_scan: np.ndarray) -> None:
        if self._last is not None:
            self.travelled += float(np.linalg.norm(T_world_scan[:3, 3] - self._last))
        self._last = T_world_scan[:3, 3].copy()

    def ready(self, centre: float) -> bool:
        return self.travelled - centre >= self.half_window


@dataclass
class _Stored:
    T_world_scan: np.ndarray
    points: np.ndarray  # (N,3) float32, sensor frame, downsampled
    labels: np.ndarray | None
    travelled: float  # odometry distance (m) from the start at this scan


def scan_subset(points: np.ndarray, max_range: float, voxel_size: float) -> np.ndarray:
    """Indices of the points an accumulated map keeps of one scan ((N,3), sensor frame): those
    within `max_range` (m), the first of each voxel of edge `voxel_size` (m). Applied again to
    the subset it keeps every point, in the same order."""
    near = np.flatnonzero(np.einsum("ij,ij->i", points, points) < max_range**2)
    return geometry.voxel_downsample(points, voxel_size, rows=near)[-1]


class AccumulatedLocalMap(_Travel):
    """Keeps recent downsampled scans; `build` merges those within `window_m`/2 of a keyframe.

    The map is expressed in the keyframe's sensor frame, voxel-downsampled and cropped to
    `max_range` metres around the keyframe. window_m = 0 gives the keyframe's own scan.
    """

    def __init__(self, window_m: float, max_scans: int, voxel_size: float, max_range: float):
        super().__init__(window_m)
        self.voxel_size = voxel_size
        self.max_range = max_range
        self._scans: deque[_Stored] = deque(maxlen=max_scans)

    def add_scan(self, T_world_scan: np.ndarray, points: np.ndarray, labels: np.ndarray | None,
                 sigma: float = 0.0, reduced: bool = False) -> None:
        """Store one scan ((N,3) in its sensor frame, optional (N,) labels) at its odometry pose;
        `reduced`: it already is its `scan_subset` (which would keep every point)."""
        self.advance(T_world_scan)
        if not reduced:
            keep = scan_subset(points, self.max_range, self.voxel_size)
            points, labels = points[keep], None if labels is None else labels[keep]
        self._scans.append(_Stored(T_world_scan.copy(), points.astype(np.float32), labels, self.travelled))

    @property
    def scan_reduction(self) -> tuple[float, float]:
        """(max_range, voxel_size) of `scan_subset`: an odometry worker may send only that subset."""
        return self.max_range, self.voxel_size

    def ready(self, centre: float) -> bool:
        """Whether the scans after a keyframe at travel `centre` (m) cover its half window."""
        return super().ready(centre) or len(self._scans) == self._scans.maxlen

    def build(self, T_world_keyframe: np.ndarray, centre: float) -> LocalMap:
        """Merge the stored scans within half a window of travel `centre` into the keyframe frame."""
        T_kf_world = geometry.inv(T_world_keyframe)
        window = [s for s in self._scans if abs(s.travelled - centre) <= self.half_window]
        if not window:
            return LocalMap(np.zeros((0, 3), np.float32), None)
        # each scan moved straight into its rows of one float64 array (no per-scan copies)
        points = np.empty((sum(len(s.points) for s in window), 3))
        start = 0
        for s in window:
            T = T_kf_world @ s.T_world_scan
            rows = points[start:start + len(s.points)]
            np.matmul(s.points, T[:3, :3].T, out=rows)
            rows += T[:3, 3]
            start += len(s.points)
        merged = None if any(s.labels is None for s in window) else np.concatenate([s.labels for s in window])
        own = min(window, key=lambda s: abs(s.travelled - centre))  # the keyframe's own scan
        T = T_kf_world @ own.T_world_scan
        view = (own.points @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        near = np.flatnonzero(x * x + y * y + z * z < self.max_range**2)
        points, merged, _ = geometry.voxel_downsample(points, self.voxel_size, merged, rows=near)
        return LocalMap(points.astype(np.float32), merged, view)


class DomLocalMap(_Travel):
    """Every scan updates one dynamic occupancy map; a keyframe's map is its export, taken half a
    window of travel later: the occupied leaves within max_range metres of the keyframe that were
    hit during its window (+-window/2 of travel), as for accumulation, with the occupancy the
    whole history gave them. Labels, when the data has them, vote per leaf as attributes; the
    export carries the winner as a representative SemanticKITTI id (`labels_from_attributes`),
    which maps back to the same attribute."""

    def __init__(self, config: LocalMapConfig):
        super().__init__(config.window_m)
        self.max_range = config.max_range
        self.map = DynamicOccupancyMap(**config.dom.model_dump())
        self._travel: deque[tuple[float, int]] = deque(maxlen=max(config.max_scans, 1) * 4)

    def add_scan(self, T_world_scan: np.ndarray, points: np.ndarray, labels: np.ndarray | None,
                 sigma: float = 0.0, reduced: bool = False) -> None:
        self.advance(T_world_scan)
        self.map.update(T_world_scan, points, None if labels is None else attributes_from_labels(labels), sigma)
        self._travel.append((self.travelled, self.map.scans))

    def build(self, T_world_keyframe: np.ndarray, centre: float) -> LocalMap:
        start = centre - self.half_window
        since = next((k for t, k in self._travel if t >= start), self.map.scans)
        out = self.map.export(T_world_keyframe, self.max_range, since_scan=since)
        labels = None if out.attributes is None else labels_from_attributes(out.attributes)
        return LocalMap(out.points.astype(np.float32), labels)


def get_local_map(config: LocalMapConfig) -> LocalMapBuilder:
    """`dom` exports the occupancy map, `accumulate` merges a travel window around the keyframe,
    `scan` keeps only its own scan."""
    if config.kind == "dom":
        return DomLocalMap(config)
    if config.kind == "scan":
        return AccumulatedLocalMap(0.0, 1, config.voxel_size, config.max_range)
    return AccumulatedLocalMap(config.window_m, config.max_scans, config.voxel_size, config.max_range)
