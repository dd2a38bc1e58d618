"""The library back-end: verified loop closure and an optimised trajectory for *your* odometry.

    backend = LoopClosureBackend()                 # or LoopClosureBackend(config, session="map/")
    for stamp, points, T_odom in my_odometry():    # your loop: LOAM, FAST-LIO, VIO, wheels...
        for loop in backend.add(stamp, points, T_odom):
            print(loop.query_scan, loop.match_scan, loop.accepted)
    poses = backend.trajectory()                   # (N,4,4), one per scan added

No KISS-ICP is involved. Frames: `points` are (N,3) metres in the LiDAR sensor frame; `T_odom` is
T_odom_sensor, the LiDAR's pose in your odometry's world frame (if your odometry tracks an IMU or
base frame, pass T_odom_body @ T_body_lidar). `trajectory()` returns T_world_sensor in that same
world frame, corrected by the loops; with a saved session it is the session's map frame once
enough loops into the map agree (`aligned`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam import geometry
from slam.config import SlamConfig, dump_config, load_config
from slam.datasets.base import Frame, check_points
from slam.errors import DataError
from slam.loops import LoopRecord
from slam.pipeline import SlamPipeline
from slam.session import Session, build_session, check_compatible, load_session, save_session

logger = logging.getLogger(__name__)


@dataclass
class LoopClosure:
    """One verified loop candidate, accepted into the graph or not.

    query_scan / match_scan: indices of the scans (0-based, in the order they were added; for a
        loop into a saved session, match_scan indexes the session's scans and in_map is True).
    T_match_query: (4,4) measured pose of the query LiDAR in the match LiDAR's frame.
    information: (6,6) of that measurement, rotation (rad) first, then translation (m).
    fitness / rmse (m) / overlap: the ICP verification's scores; reason: "accepted" or why not.
    """

    query_scan: int
    match_scan: int
    T_match_query: np.ndarray
    information: np.ndarray
    accepted: bool
    reason: str
    fitness: float
    rmse: float
    overlap: float
    descriptor_distance: float
    in_map: bool

    @classmethod
    def from_record(cls, rec: LoopRecord) -> LoopClosure:
        r = rec.result
        return cls(rec.query_scan, rec.match_scan, r.T_match_query, r.information, r.accepted, r.reason,
                   r.fitness, r.rmse, r.overlap, rec.distance, rec.in_map)


class LoopClosureBackend:
    """Feed (stamp, points, odometry pose[, covariance]) in time order; read loops and poses any time."""

    def __init__(self, config: SlamConfig | None = None, session: Session | str | Path | None = None):
        """config: the full configuration (defaults when None; the `odometry.external` section
        sets the jump limits); session: a saved session (or its folder) to close loops into."""
        self.config = config if config is not None else load_config()
        if isinstance(session, (str, Path)):
            session = load_session(session)
        if session is not None:
            check_compatible(session, self.config.loop_closure.descriptor)
        self.pipeline = SlamPipeline(self.config, session=session, external_odometry=True)
        self._stamps: list[float] = []
        self.jumps: list[int] = []  # scans whose step from the previous one exceeded the limits

    @property
    def aligned(self) -> bool:
        """Whether poses are in the saved session's frame (always True without a session)."""
        return self.pipeline.aligned

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp: float, points: np.ndarray, T_odom_sensor: np.ndarray,
            covariance: np.ndarray | None = None, labels: np.ndarray | None = None,
            times: np.ndarray | None = None) -> list[LoopClosure]:
        """Add one scan; returns the loops verified because of it (often none: a keyframe's loops
        are searched once the robot is half a local-map window past it).

        stamp: seconds, strictly increasing. points: (N,3) LiDAR frame. T_odom_sensor: (4,4).
        covariance: optional (6,6) of the step from the previous scan, rotation (rad) first.
        labels: optional (N,) SemanticKITTI ids (else the descriptor's segmenter labels the points).
        times: optional (N,) per-point sweep times in [0,1]: the sweep is then deskewed to its middle
        with the motion from the previous pose (T_odom_sensor is taken as the mid-sweep pose).
        Raises DataError for a stamp that does not advance, a malformed pose, or a scan with no
        usable point; a step faster than the configured limits is logged as a jump and its
        graph edge down-weighted, so loop closure can repair it.
        """
        index = len(self._stamps)
        stamp = float(stamp)
        if not np.isfinite(stamp) or (self._stamps and stamp <= self._stamps[-1]):
            raise DataError(None, f"scan {index}: stamp {stamp} s does not come after the previous one "
                                  f"({self._stamps[-1] if self._stamps else None} s)")
        problem = geometry.rigid_problem(T_odom_sensor)
        if problem is not None:
            raise DataError(None, f"scan {index}: T_odom_sensor {problem}; it must be a finite (4,4) rigid transform")
        T = geometry.orthonormalize(np.asarray(T_odom_sensor, dtype=float))  # float32 or accumulated round-off
        pts, keep = check_points(np.asarray(points), f"scan {index}")
        lab = None if labels is None else np.asarray(labels).reshape(-1)[keep]
        sweep = None if times is None else np.asarray(times, dtype=float).reshape(-1)[keep]
        jump = self._is_jump(index, stamp, T)
        self._stamps.append(stamp)
        result = self.pipeline.process_pose(index, Frame(index, pts, timestamps=sweep, labels=lab), stamp, T, covariance, jump=jump)
        return [LoopClosure.from_record(r) for r in result.loops]

    def _is_jump(self, index: int, stamp: float, T: np.ndarray) -> bool:
        if not self.pipeline.odom_poses:
            return False
        ext = self.config.odometry.external
        dt = stamp - self._stamps[-1]
        metres, degrees = geometry.pose_error(self.pipeline.odom_poses[-1], T)
        if metres / dt <= ext.max_speed_mps and degrees / dt <= ext.max_rot_deg_per_s:
            return False
        logger.warning("odometry jump at scan %d: %.2f m and %.1f deg in %.3f s", index, metres, degrees, dt)
        self.jumps.append(index)
        return True

    def finish(self) -> list[LoopClosure]:
        """End of the stream: build the maps of the last keyframes and close their loops."""
        return [LoopClosure.from_record(r) for r in self.pipeline.finish()]

    def trajectory(self) -> np.ndarray:
        """(N,4,4) optimised T_world_sensor of every scan added (see the module docstring for the world)."""
        if not self.pipeline.odom_poses:
            return np.zeros((0, 4, 4))
        return self.pipeline.scan_poses()

    def keyframe_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """((K,) scan index of each keyframe, (K,4,4) optimised keyframe poses)."""
        return np.array([k.scan for k in self.pipeline.keyframes]), self.pipeline.keyframe_poses()

    @property
    def loops(self) -> list[LoopClosure]:
        """Every loop verified so far, accepted or not, in the order they were found."""
        return [LoopClosure.from_record(r) for r in self.pipeline.loops]

    def save_session(self, folder: str | Path) -> Path:
        """Save this run (joined with the loaded session when aligned to it) for later runs or
        `pse-slam relocalize`; call `finish()` first so the last keyframes have their maps."""
        session = build_session(self.pipeline, np.eye(4), np.asarray(self._stamps), "backend")
        return save_session(session, Path(folder), dump_config(self.config), self.pipeline.graph)
