"""Poses to merge an external odometry's scans into local maps at: each scan registered on the
scans before it (VGICP frame-to-map, `slam.odometry.kinds.VgicpOdometry`), starting from the
external odometry's step.

A local map is merged at its scans' poses, so an odometry's local errors (a heading slip of a
degree over a few scans) bend it, and the loop measured on two bent maps carries both bends. The
external odometry stays what the graph's edges say; only where each scan lands in its map comes
from the registration.
"""
from __future__ import annotations

import numpy as np

from slam import geometry
from slam.config import DataConfig, ExternalOdometryConfig, OdometryConfig
from slam.odometry.kinds import VgicpOdometry


class MapPoseRefiner:
    """`pose(T_external, points)` for each scan in order: where its local map should take it."""

    def __init__(self, data: DataConfig, odometry: OdometryConfig, external: ExternalOdometryConfig):
        self._vgicp = VgicpOdometry(data, odometry)
        self._max_correction = (external.refine_max_correction_m, external.refine_max_correction_deg)
        self._weak_ratio = external.refine_weak_ratio
        self._last_external: np.ndarray | None = None
        self.scans = 0

    @property
    def rejected(self) -> int:
        """Scans left at the external step: the registration moved them too far from it."""
        return self._vgicp.rejected

    def pose(self, T_external: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(4,4) the scan's pose for the local map, given its external pose and its (N,3) points
        (sensor frame, deskewed). The first scan keeps its external pose; each later one starts
        from the external step since the previous scan."""
        guess = T_external if self._last_external is None else \
            self._vgicp.last_pose @ geometry.inv(self._last_external) @ T_external
        self._last_external = np.asarray(T_external, float).copy()
        self.scans += 1
        return self._vgicp.register(points, None, guess=guess, max_correction=self._max_correction,
                                    weak_ratio=self._weak_ratio).T_world_scan
