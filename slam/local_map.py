"""Keyframe local maps: plain accumulation of the scans around a keyframe, or its single scan.

The map of a keyframe is built once the robot has travelled half a window past it, from the scans
within +-window/2 of travel around it, so it is centred on the keyframe: scale drift of the
odometry then stretches it symmetrically instead of biasing where its origin lies, and a revisit
from the opposite direction sees the same stretch of street.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from loopclosure.types import LocalMap
from slam import geometry
from slam.config import LocalMapConfig


@dataclass
class _Stored:
    T_world_scan: np.ndarray
    points: np.ndarray  # (N,3) float32, sensor frame, downsampled
    labels: np.ndarray | None
    travelled: float  # odometry distance (m) from the start at this scan


class AccumulatedLocalMap:
    """Keeps recent downsampled scans; `build` merges those within `window_m`/2 of a keyframe.

    The map is expressed in the keyframe's sensor frame, voxel-downsampled and cropped to
    `max_range` metres around the keyframe. window_m = 0 gives the keyframe's own scan.
    """

    def __init__(self, window_m: float, max_scans: int, voxel_size: float, max_range: float):
        self.half_window = window_m / 2.0
        self.voxel_size = voxel_size
        self.max_range = max_range
        self._scans: deque[_Stored] = deque(maxlen=max_scans)
        self.travelled = 0.0

    def add_scan(self, T_world_scan: np.ndarray, points: np.ndarray, labels: np.ndarray | None) -> None:
        """Store one scan ((N,3) in its sensor frame, optional (N,) labels) at its odometry pose."""
        if self._scans:
            self.travelled += float(np.linalg.norm(T_world_scan[:3, 3] - self._scans[-1].T_world_scan[:3, 3]))
        near = np.einsum("ij,ij->i", points, points) < self.max_range**2
        pts, lab, _ = geometry.voxel_downsample(points[near], self.voxel_size, None if labels is None else labels[near])
        self._scans.append(_Stored(T_world_scan.copy(), pts.astype(np.float32), lab, self.travelled))

    def ready(self, centre: float) -> bool:
        """Whether the scans after a keyframe at travel `centre` (m) cover its half window."""
        return self.travelled - centre >= self.half_window or len(self._scans) == self._scans.maxlen

    def build(self, T_world_keyframe: np.ndarray, centre: float) -> LocalMap:
        """Merge the stored scans within half a window of travel `centre` into the keyframe frame."""
        T_kf_world = geometry.inv(T_world_keyframe)
        chunks, labels = [], []
        for s in self._scans:
            if abs(s.travelled - centre) <= self.half_window:
                chunks.append(geometry.transform_points(T_kf_world @ s.T_world_scan, s.points.astype(np.float64)))
                labels.append(s.labels)
        if not chunks:
            return LocalMap(np.zeros((0, 3), np.float32), None)
        points = np.concatenate(chunks)
        merged = None if any(l is None for l in labels) else np.concatenate(labels)
        near = np.einsum("ij,ij->i", points, points) < self.max_range**2
        points, merged, _ = geometry.voxel_downsample(points[near], self.voxel_size, None if merged is None else merged[near])
        return LocalMap(points.astype(np.float32), merged)


def get_local_map(config: LocalMapConfig) -> AccumulatedLocalMap:
    """`accumulate` merges a travel window around the keyframe; `scan` keeps only its own scan."""
    if config.kind == "scan":
        return AccumulatedLocalMap(0.0, 1, config.voxel_size, config.max_range)
    return AccumulatedLocalMap(config.window_m, config.max_scans, config.voxel_size, config.max_range)
