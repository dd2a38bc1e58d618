"""Keyframe selection: a new keyframe every few metres or degrees of odometry motion."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from loopclosure.types import LocalMap
from slam import geometry


@dataclass
class Keyframe:
    """id: keyframe number; scan: input scan index; T_odom: (4,4) odometry pose (sensor frame).

    local_map: dense map in this keyframe's sensor frame (None until built); stamp: seconds.
    travelled: odometry path length (m) from the start of the run to this keyframe.
    T_map: (4,4) the pose the local map builder was given for this scan, where it is not T_odom
        (an external odometry's scans re-registered, `odometry.external.refine_maps`).
    """

    id: int
    scan: int
    stamp: float
    T_odom: np.ndarray
    local_map: LocalMap | None = field(default=None, repr=False)
    travelled: float = 0.0
    T_map: np.ndarray | None = field(default=None, repr=False)


class KeyframeSelector:
    """Decides when the odometry has moved enough since the last keyframe."""

    def __init__(self, distance_m: float, angle_deg: float):
        self.distance_m = distance_m
        self.angle_rad = np.radians(angle_deg)
        self._last: np.ndarray | None = None

    def is_keyframe(self, T_world_scan: np.ndarray) -> bool:
        if self._last is None:
            return True
        rel = geometry.inv(self._last) @ T_world_scan
        moved = np.linalg.norm(rel[:3, 3]) >= self.distance_m
        turned = geometry.rotation_angle(rel[:3, :3]) >= self.angle_rad
        return bool(moved or turned)

    def accept(self, T_world_scan: np.ndarray) -> None:
        self._last = T_world_scan.copy()
