"""Keyframe local maps: plain accumulation of the scans before a keyframe, or the single scan."""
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
    """Keeps recent downsampled scans; `build` merges those within `window_m` of travel.

    The map is expressed in the keyframe's sensor frame, voxel-downsampled and cropped to
    `max_range` metres around the keyframe.
    """

    def __init__(self, window_m: float, max_scans: int, voxel_size: float, max_range: float):
        self.window_m = window_m
        self.voxel_size = voxel_size
        self.max_range = max_range
        self._scans: deque[_Stored] = deque(maxlen=max_scans)
        self._travelled = 0.0

    def add_scan(self, T_world_scan: np.ndarray, points: np.ndarray, labels: np.ndarray | None) -> None:
        if self._scans:
            self._travelled += float(np.linalg.norm(T_world_scan[:3, 3] - self._scans[-1].T_world_scan[:3, 3]))
        near = np.einsum("ij,ij->i", points, points) < self.max_range**2
        pts, lab, _ = geometry.voxel_downsample(points[near], self.voxel_size, None if labels is None else labels[near])
        self._scans.append(_Stored(T_world_scan.copy(), pts.astype(np.float32), lab, self._travelled))

    def build(self, T_world_keyframe: np.ndarray) -> LocalMap:
        """Merge the stored scans within the travel window into the keyframe frame."""
        T_kf_world = geometry.inv(T_world_keyframe)
        chunks, labels = [], []
        for s in reversed(self._scans):
            if self._travelled - s.travelled > self.window_m:
                break
            chunks.append(geometry.transform_points(T_kf_world @ s.T_world_scan, s.points.astype(np.float64)))
            labels.append(s.labels)
        points = np.concatenate(chunks)
        merged_labels = None if any(l is None for l in labels) else np.concatenate(labels)
        near = np.einsum("ij,ij->i", points, points) < self.max_range**2
        points, merged_labels, _ = geometry.voxel_downsample(
            points[near], self.voxel_size, None if merged_labels is None else merged_labels[near])
        return LocalMap(points.astype(np.float32), merged_labels)


def get_local_map(config: LocalMapConfig) -> AccumulatedLocalMap:
    """`accumulate` merges a travel window; `scan` keeps only the keyframe's own scan."""
    if config.kind == "scan":
        return AccumulatedLocalMap(0.0, 1, config.voxel_size, config.max_range)
    return AccumulatedLocalMap(config.window_m, config.max_scans, config.voxel_size, config.max_range)
