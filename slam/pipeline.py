"""The SLAM loop: odometry, keyframes, local maps, loop closure, pose graph. No disk, no UI."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from slam import geometry
from slam.config import SlamConfig
from slam.datasets.base import Frame
from slam.keyframes import Keyframe, KeyframeSelector
from slam.local_map import get_local_map
from slam.loop_closer import LoopCloser, LoopRecord
from slam.odometry import KissOdometry, azimuth_timestamps
from slam.pose_graph import PoseGraph, sigmas_to_information
from slam.timing import StageTimer

logger = logging.getLogger(__name__)


@dataclass
class ScanResult:
    """What one `process_scan` produced: the odometry pose, a new keyframe (or None), verified loops."""

    index: int
    T_odom: np.ndarray
    keyframe: Keyframe | None = None
    loops: list[LoopRecord] = field(default_factory=list)


def resolve_azimuth_times(config: SlamConfig, dataset) -> bool:
    """config.data.azimuth_timestamps: always / never, or auto = what the reader declares (`azimuth_times`)."""
    mode = config.data.azimuth_timestamps
    return mode == "always" or (mode == "auto" and bool(getattr(dataset, "azimuth_times", False)))


class SlamPipeline:
    """Feed scans in order with `process_scan`; read poses at any time.

    Frames: every pose is T_world_sensor (4x4) with the world = the first scan's sensor frame.
    """

    def __init__(self, config: SlamConfig, azimuth_times: bool = False):
        """azimuth_times: derive per-point times from azimuth for frames without them (see
        `odometry.azimuth_timestamps`); `resolve_azimuth_times` picks it from config and dataset."""
        self.config = config
        self.azimuth_times = azimuth_times
        self.timer = StageTimer()
        self.odometry = KissOdometry(config.data, config.odometry)
        self.selector = KeyframeSelector(config.keyframes.distance_m, config.keyframes.angle_deg)
        self.local_map = get_local_map(config.local_map)
        self.graph = PoseGraph(config.pose_graph.robust_kernel, config.pose_graph.kernel_width,
                               extra_iterations=config.pose_graph.extra_iterations)
        self.loop_closer = (LoopCloser(config.loop_closure, config.verification, self.timer)
                            if config.loop_closure.enabled else None)
        self.keyframes: list[Keyframe] = []
        self.odom_poses: list[np.ndarray] = []
        self.scan_keyframe: list[int] = []  # keyframe each scan hangs from
        self.loops: list[LoopRecord] = []
        self._pending: list[tuple[Keyframe, float]] = []  # keyframes waiting for their local map
        self._leading_skips = 0

    def process_scan(self, index: int, frame: Frame, stamp: float) -> ScanResult:
        """Register one scan (sensor frame), update the keyframe graph, close loops."""
        times = frame.timestamps
        if times is None and self.azimuth_times:
            times = azimuth_timestamps(frame.points)
        with self.timer("odometry"):
            odom = self.odometry.register(frame.points, times)
        with self.timer("local_map"):
            self.local_map.add_scan(odom.T_world_scan, odom.points, frame.labels, odom.sigma)
        result = ScanResult(index, odom.T_world_scan)
        if self.selector.is_keyframe(odom.T_world_scan):
            self.selector.accept(odom.T_world_scan)
            result.keyframe = self._new_keyframe(index, stamp, odom.T_world_scan)
        for _ in range(1 + (self._leading_skips if not self.odom_poses else 0)):
            self.odom_poses.append(odom.T_world_scan)
            self.scan_keyframe.append(self.keyframes[-1].id)
        while self._pending and self.local_map.ready(self._pending[0][1]):
            result.loops.extend(self._finish_keyframe(*self._pending.pop(0)))
        return result

    def finish(self) -> list[LoopRecord]:
        """End of the sequence: build the maps of keyframes still waiting for scans, close their loops."""
        records = []
        while self._pending:
            records.extend(self._finish_keyframe(*self._pending.pop(0)))
        return records

    def _finish_keyframe(self, kf: Keyframe, centre: float) -> list[LoopRecord]:
        with self.timer("local_map"):
            kf.local_map = self.local_map.build(kf.T_odom, centre)
        return self._close_loops(kf)

    def skip_scan(self, index: int) -> bool:
        """A scan could not be read: give it a predicted pose (constant velocity) so outputs stay
        aligned with scan indices. Returns False for scans before the first readable one, which
        get the first pose once it exists."""
        if not self.odom_poses:
            self._leading_skips += 1
            return False
        prev = self.odom_poses[-1]
        delta = geometry.inv(self.odom_poses[-2]) @ prev if len(self.odom_poses) > 1 else np.eye(4)
        self.odom_poses.append(prev @ delta)
        self.scan_keyframe.append(self.keyframes[-1].id)
        return True

    def _new_keyframe(self, index: int, stamp: float, T_odom: np.ndarray) -> Keyframe:
        """Add the keyframe to the graph now; its local map (and loop search) waits for later scans."""
        kf = Keyframe(len(self.keyframes), index, stamp, T_odom.copy())
        self._pending.append((kf, self.local_map.travelled))
        with self.timer("graph_update"):
            if self.keyframes:
                prev = self.keyframes[-1]
                T_prev_kf = geometry.inv(prev.T_odom) @ T_odom
                guess = self.graph.pose(prev.id) @ T_prev_kf
                self.graph.add_keyframe(kf.id, guess)
                self.graph.add_odometry(prev.id, kf.id, T_prev_kf, self._odometry_information(T_prev_kf))
            else:
                self.graph.add_keyframe(kf.id, T_odom)
        self.keyframes.append(kf)
        return kf

    def _odometry_information(self, T_rel: np.ndarray) -> np.ndarray:
        """Stated noise model: sigma = floor + rate * distance, per axis, rotation and translation."""
        pg = self.config.pose_graph
        dist = float(np.linalg.norm(T_rel[:3, 3]))
        trans = pg.odom_trans_sigma_m + pg.odom_trans_sigma_per_m * dist
        rot = np.radians(pg.odom_rot_sigma_deg + pg.odom_rot_sigma_deg_per_m * dist)
        return sigmas_to_information(rot, trans)

    def _close_loops(self, kf: Keyframe) -> list[LoopRecord]:
        records = [] if self.loop_closer is None else self.loop_closer.process(kf, self.graph.pose)
        with self.timer("graph_update"):
            for rec in records:
                if rec.result.accepted:
                    self.graph.add_loop(rec.match, rec.query, rec.result.T_match_query, rec.result.information)
            self.graph.optimize()
        self.loops.extend(records)
        return records

    def keyframe_poses(self) -> np.ndarray:
        """(K,4,4) optimised keyframe poses."""
        est = self.graph.poses()
        return np.stack([est[k.id] for k in self.keyframes])

    def scan_poses(self) -> np.ndarray:
        """(N,4,4) optimised per-scan poses: the odometry pose of each scan, corrected by the
        loop-closure correction (optimised @ inv(odometry)) of the keyframes on either side of it,
        blended by where the scan lies between them, so corrections do not jump at keyframes."""
        kf_opt = self.keyframe_poses()
        corr = kf_opt @ geometry.inv(np.stack([k.T_odom for k in self.keyframes]))
        kf_scan = np.array([k.scan for k in self.keyframes], dtype=float)
        a = np.asarray(self.scan_keyframe)
        b = np.minimum(a + 1, len(self.keyframes) - 1)
        span = kf_scan[b] - kf_scan[a]
        alpha = np.clip((np.arange(len(a)) - kf_scan[a]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
        return geometry.blend(corr[a], corr[b], np.where(span > 0, alpha, 0.0)) @ np.stack(self.odom_poses)
