"""The SLAM loop: odometry, keyframes, local maps, loop closure, pose graph. No disk, no UI."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from slam import geometry
from slam.config import SlamConfig
from slam.consistency import LoopConsistency
from slam.datasets.base import Frame
from slam.keyframes import Keyframe, KeyframeSelector
from slam.local_maps.builders import get_local_map, scan_subset
from slam.loop_closer import LoopCloser
from slam.loops import LoopRecord
from slam.noise_fit import fit_chain_loops
from slam.odometry.deskew import sweep_times, to_mid_sweep, wants_deskew
from slam.odometry.edges import EdgeCovariance, OdometryEdge
from slam.odometry.refine import MapPoseRefiner
from slam.odometry.worker import get_odometry_worker
from slam.pose_graph import PoseGraph, external_edge_information, own_edge_information
from slam.session import Session
from slam.timing import StageTimer

logger = logging.getLogger(__name__)


def maps_at_external_poses(config: SlamConfig, external_odometry: bool) -> bool:
    """Whether the keyframe maps are merged at an external odometry's own poses (it feeds the run
    and `odometry.external.refine_maps` is off): their loops take `verification.external_covariance_scale`."""
    return external_odometry and not config.odometry.external.refine_maps


@dataclass
class ScanResult:
    """What one `process_scan` produced: the odometry pose, a new keyframe (or None), verified loops."""

    index: int
    T_odom: np.ndarray
    points: np.ndarray = field(repr=False)  # the scan as the local map took it (sensor frame, deskewed)
    sigma: float  # the odometry uncertainty (m) the local map took with it (NaN: unknown)
    keyframe: Keyframe | None = None
    loops: list[LoopRecord] = field(default_factory=list)


class SlamPipeline:
    """Feed scans in order with `process_scan` (our odometry, `odometry.kind`) or `process_pose` (poses from
    an odometry of your own); read poses at any time.

    Frames: every pose is T_world_sensor (4x4). The world is the odometry's world frame (the
    first scan's sensor frame for our odometry); with a saved `session`, it becomes the session's map
    frame once enough loops into the map agree (`aligned`), and stays the odometry's until then.
    """

    def __init__(self, config: SlamConfig, azimuth_times: bool = False, session: Session | None = None,
                 background_odometry: bool = False, verifier=None, external_odometry: bool = False):
        """azimuth_times: derive per-point times from azimuth for frames without them (see
        `odometry.azimuth_timestamps`); `resolve_azimuth_times` picks it from config and dataset.
        session: a saved map to close loops into; it stays fixed, this run is joined to it.
        background_odometry: run the odometry in a worker process (slam.odometry.worker), so that
        `submit_scan` can go ahead of `complete_scan`; call `close` at the end.
        verifier: what verifies loop candidates (`verification.verifier.Verifier.verify`); default
        the one `config.verification` describes. external_odometry: scans will come with an external
        odometry's poses (`process_pose`); loops take `verification.external_covariance_scale` where
        the maps are merged at its poses (`maps_at_external_poses`)."""
        self.config = config
        self.azimuth_times = azimuth_times
        self.background_odometry = background_odometry
        self.timer = StageTimer()
        self._worker = None  # the odometry (inline or in a worker process), made on the first scan
        self.selector = KeyframeSelector(config.keyframes.distance_m, config.keyframes.angle_deg)
        self.local_map = get_local_map(config.local_map)
        self.session = session
        self.first_id = 0 if session is None else session.num_keyframes  # keyframe ids of this run start here
        self.aligned = session is None
        self.alignment: np.ndarray | None = None  # T_map_odometry once aligned to a session
        self.graph = self._new_graph(anchor_first=True)
        self.external = external_odometry
        self.noise_scales = None  # pose_graph.fit_noise's NoiseScales, once fitted (`finish`)
        self.loop_closer = (LoopCloser(config.loop_closure, config.verification, self.timer, verifier,
                                       external=maps_at_external_poses(config, external_odometry))
                            if config.loop_closure.enabled else None)
        if session is not None and self.loop_closer is not None:
            self.loop_closer.add_map(session)
        self.consistency = LoopConsistency(config.consistency)
        self.keyframes: list[Keyframe] = []
        self.odom_poses: list[np.ndarray] = []
        self.scan_keyframe: list[int] = []  # position in self.keyframes each scan hangs from
        self.loops: list[LoopRecord] = []
        self.jumps = 0  # keyframe edges down-weighted because the odometry jumped
        self._pending: list[tuple[Keyframe, float]] = []  # keyframes waiting for their local map
        self._leading_skips = 0
        self._edges: list[tuple] = []  # odometry factors of this run, replayed when it is aligned to the session
        self._unaligned: list[LoopRecord] = []  # accepted loops into the session, before alignment
        self.odometry_edges: list[OdometryEdge] = []  # what each keyframe edge got, for odometry_edges.csv
        self._steps = EdgeCovariance()  # step covariances since the last keyframe, compounded
        self._step_source = "model"  # where this edge's step covariances come from
        self._said_fallback = False
        self._jumped = False
        self.map_poses = None  # odometry.external.refine_maps: MapPoseRefiner, made on the first external pose

    @property
    def odometry(self):
        """The odometry worker (`slam.odometry.worker`): submit scans, take results in order."""
        if self._worker is None:
            # an accumulated local map keeps a voxel subset of each scan: the worker takes it when
            # the scan comes back through the pipe, or when this side is behind; otherwise the
            # scan comes back whole and the local map takes it here (slam.odometry.worker)
            self._worker = get_odometry_worker(self.config.data, self.config.odometry, self.background_odometry,
                                               getattr(self.local_map, "scan_reduction", None))
        return self._worker

    def close(self) -> None:
        """Stop the odometry worker process, if any (the graph and results stay readable)."""
        if self._worker is not None:
            self._worker.close()

    def _new_graph(self, anchor_first: bool) -> PoseGraph:
        return PoseGraph.from_config(self.config.pose_graph, anchor_first=anchor_first)

    def _sweep_times(self, frame: Frame) -> np.ndarray | None:
        return sweep_times(frame, self.azimuth_times)

    def process_scan(self, index: int, frame: Frame, stamp: float) -> ScanResult:
        """Register one scan (sensor frame) with the odometry (`odometry.kind`), update the keyframe graph, close loops."""
        self.submit_scan(frame)
        return self.complete_scan(index, frame, stamp)

    def submit_scan(self, frame: Frame) -> None:
        """Hand the next scan to the odometry; with background odometry it registers while the
        back-end works on earlier scans. Each submitted scan is then passed, in the same order,
        to `complete_scan` (at most `odometry.max_ahead` may wait)."""
        self.odometry.submit(frame.points, self._sweep_times(frame))

    def complete_scan(self, index: int, frame: Frame, stamp: float) -> ScanResult:
        """The oldest submitted scan (this `frame`): take its odometry pose (waiting for it if
        need be), update the keyframe graph, close loops."""
        with self.timer("odometry_wait"):
            odom, seconds = self.odometry.result()
        self.timer.add("odometry", seconds)
        pg = self.config.pose_graph
        registered = pg.odometry_covariance == "registration" and odom.covariance is not None
        self._add_step(odom.T_world_scan, pg.odometry_covariance_inflation * odom.covariance if registered else None,
                       "registration")
        labels = frame.labels if odom.kept is None or frame.labels is None else frame.labels[odom.kept]
        return self._add(index, stamp, odom.T_world_scan, odom.points, labels, odom.sigma, reduced=odom.kept is not None)

    def process_pose(self, index: int, frame: Frame, stamp: float, T_odom: np.ndarray,
                     covariance: np.ndarray | None = None, jump: bool = False, motion: np.ndarray | None = None,
                     sigma: float | None = None) -> ScanResult:
        """Add one scan at a pose from an external odometry: T_odom (4,4) is T_odom_sensor, the
        LiDAR in the odometry's world frame, at mid-sweep (as KITTI's ground truth). With per-point
        times (or azimuth times, see __init__) and `data.deskew`, the sweep is motion-compensated
        to its middle with `motion`, the (4,4) sensor motion over the sweep (default: the step from
        the previous pose, constant velocity). covariance: (6,6) of the step from the previous scan
        to this one, rotation (rad) first, then translation (m), right perturbation (GTSAM); compounded
        between keyframes (slam.odometry.external.compound_covariance) into the edge's noise when
        `odometry.external.use_covariance`. jump: the step into this scan is not
        to be trusted (the edge across it gets sigmas times `jump_sigma_scale`, so loops can correct
        it). sigma: the odometry uncertainty (m) the local map weighs the scan with (default: from
        the covariance, else `odometry.external.sigma_m`)."""
        ext = self.config.odometry.external
        T_odom = np.asarray(T_odom, dtype=float)
        cov = None if covariance is None or not ext.use_covariance else np.asarray(covariance, float).reshape(6, 6)
        self._add_step(T_odom, cov, "external")
        stated = ext.sigma_m if cov is None else float(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0)))
        sigma = stated if sigma is None or not np.isfinite(sigma) else float(sigma)
        self._jumped |= bool(jump)
        points, times = frame.points, self._sweep_times(frame)
        if motion is None and self.odom_poses:
            motion = geometry.inv(self.odom_poses[-1]) @ T_odom
        if motion is not None:
            points = self._deskew(points, times, motion)
        T_map, labels, reduced = None, frame.labels, False
        if self.external and ext.refine_maps:
            if self.map_poses is None:
                self.map_poses = MapPoseRefiner(self.config.data, self.config.odometry, ext)
            reduction = getattr(self.local_map, "scan_reduction", None)
            with self.timer("refine_maps"):
                if reduction is not None:  # the subset an accumulated map keeps: 3x faster, as good on KITTI 08 (docs 27)
                    keep = scan_subset(points, *reduction)
                    points, labels, reduced = points[keep], None if labels is None else labels[keep], True
                T_map = self.map_poses.pose(T_odom, points)
        return self._add(index, stamp, T_odom, points, labels, sigma, reduced=reduced, T_map=T_map)

    def _add_step(self, T_odom: np.ndarray, covariance: np.ndarray | None, source: str) -> None:
        """Compound the step from the previous scan to T_odom, with its (6,6) covariance or None (unknown)."""
        step = geometry.inv(self.odom_poses[-1]) @ T_odom if self.odom_poses else np.eye(4)
        self._steps.add(step, covariance)
        self._step_source = source

    def _deskew(self, points: np.ndarray, times: np.ndarray | None, delta: np.ndarray) -> np.ndarray:
        """The sweep moved to mid-sweep with the motion `delta` over it, when it has per-point
        times and `data.deskew` is on (else as given)."""
        if not wants_deskew(points, times, self.config.data.deskew):
            return points
        with self.timer("deskew"):
            return to_mid_sweep(points, times, delta)

    def continue_odometry(self, scans: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Go on with our odometry after scans fed with `process_pose` (a resumed run): scans are
        the last few (points deskewed, T_odom) to start its local map from."""
        self.odometry.prime(scans)

    def _add(self, index: int, stamp: float, T_odom: np.ndarray, points: np.ndarray,
             labels: np.ndarray | None, sigma: float, reduced: bool = False,
             T_map: np.ndarray | None = None) -> ScanResult:
        """reduced: `points` already are the local map's subset of the scan (the odometry made it).
        T_map: the pose the local map merges the scan at, where it is not T_odom (`MapPoseRefiner`)."""
        with self.timer("local_map"):
            self.local_map.add_scan(T_odom if T_map is None else T_map, points, labels, sigma, reduced=reduced)
        result = ScanResult(index, T_odom, points, sigma)
        if self.selector.is_keyframe(T_odom):
            self.selector.accept(T_odom)
            result.keyframe = self._new_keyframe(index, stamp, T_odom, T_map)
        for _ in range(1 + (self._leading_skips if not self.odom_poses else 0)):
            self.odom_poses.append(T_odom)
            self.scan_keyframe.append(len(self.keyframes) - 1)
        while self._pending and self.local_map.ready(self._pending[0][1]):
            result.loops.extend(self._finish_keyframe(*self._pending.pop(0)))
        return result

    def finish(self) -> list[LoopRecord]:
        """End of the sequence: build the maps of keyframes still waiting for scans, close their loops."""
        records = []
        while self._pending:
            records.extend(self._finish_keyframe(*self._pending.pop(0)))
        if self.loop_closer is not None:
            with self.timer("consistency"):
                self.consistency.finish(self.graph)
            self._fit_noise()
        if self.map_poses is not None and self.map_poses.rejected:
            logger.info("local maps: %d of %d scans left at the external odometry's step (the registration "
                        "moved them farther than odometry.external.refine_max_correction_*)",
                        self.map_poses.rejected, self.map_poses.scans)
        return records

    def _fit_noise(self) -> None:
        """pose_graph.fit_noise: the graph's noise scaled to its loops (`PoseGraph.calibrate`), the
        scaled edges in `odometry_edges`, the scales in `noise_scales` (also when not applied)."""
        pg = self.config.pose_graph
        if pg.fit_noise == "off" or (pg.fit_noise == "external" and not self.external):
            return
        with self.timer("fit_noise"):
            scales = self.graph.calibrate(pg.fit_noise_min_loops, fit_chain_loops)
        self.noise_scales = scales
        if scales is None or not scales.applied:
            return
        D = scales.edge_weights()
        for edge in self.odometry_edges:
            edge.information = D @ edge.information @ D
        logger.info("%s", scales.describe())

    def _finish_keyframe(self, kf: Keyframe, centre: float) -> list[LoopRecord]:
        with self.timer("local_map"):
            kf.local_map = self.local_map.build(kf.T_odom if kf.T_map is None else kf.T_map, centre)
        return self._close_loops(kf)

    def skip_scan(self, index: int) -> bool:
        """A scan could not be read: give it a predicted pose (constant velocity) so outputs stay
        aligned with scan indices. Returns False for scans before the first readable one, which
        get the first pose once it exists."""
        if not self.odom_poses:
            self._leading_skips += 1
            return False
        self._steps.add(np.eye(4), None)  # the skipped step's covariance is unknown: the edge takes the noise model
        prev = self.odom_poses[-1]
        delta = geometry.inv(self.odom_poses[-2]) @ prev if len(self.odom_poses) > 1 else np.eye(4)
        self.odom_poses.append(prev @ delta)
        self.scan_keyframe.append(len(self.keyframes) - 1)
        return True

    def _new_keyframe(self, index: int, stamp: float, T_odom: np.ndarray, T_map: np.ndarray | None = None) -> Keyframe:
        """Add the keyframe to the graph now; its local map (and loop search) waits for later scans.
        T_map: the pose its local map is merged at, where it is not T_odom (`Keyframe.T_map`)."""
        kf = Keyframe(self.first_id + len(self.keyframes), index, stamp, T_odom.copy(),
                      travelled=self.local_map.travelled, T_map=T_map)
        self._pending.append((kf, self.local_map.travelled))
        with self.timer("graph_update"):
            if self.keyframes:
                prev = self.keyframes[-1]
                T_prev_kf = geometry.inv(prev.T_odom) @ T_odom
                guess = self.graph.pose(prev.id) @ T_prev_kf
                info = self._odometry_information(T_prev_kf, prev.scan, index)
                self.graph.add_keyframe(kf.id, guess)
                self.graph.add_odometry(prev.id, kf.id, T_prev_kf, info)
                self._edges.append((prev.id, kf.id, T_prev_kf, info))
            else:
                self.graph.add_keyframe(kf.id, T_odom)
        self._steps.reset()
        self._jumped = False
        self.keyframes.append(kf)
        return kf

    def _odometry_information(self, T_rel: np.ndarray, from_scan: int, to_scan: int) -> np.ndarray:
        """The edge's information: the inverse of the compounded step covariances when every step had
        one, else a drift model (sigma = rate * sqrt(distance), per axis: an external odometry's,
        odometry.external.drift_*, or kiss-icp's, odometry.kiss_icp_drift_*) and otherwise the fixed
        noise model (sigma = floor + rate * distance, per axis); divided by jump_sigma_scale^2 when
        the odometry jumped on the way. Kept in `odometry_edges`."""
        pg, ext = self.config.pose_graph, self.config.odometry.external
        info, source = self._steps.information(), self._step_source
        if info is None:
            if source == "external":  # poses without covariances: the drift model, else the fixed one
                info, source = external_edge_information(self.config, T_rel)
            else:
                said = source == "registration" and pg.odometry_covariance == "registration"
                info, source = own_edge_information(self.config, T_rel)  # kiss-icp's drift model, else the fixed one
                if said and not self._said_fallback:
                    self._said_fallback = True
                    model = ("kiss-icp's drift model (odometry.kiss_icp_drift_*)" if source == "drift"
                             else "the fixed pose_graph.odom_* model")
                    logger.info("keyframe edge from scan %d: the %s odometry gave a step no covariance (kiss-icp has "
                                "no Hessian; or a registration failed): such edges take %s",
                                from_scan, self.config.odometry.kind, model)
        if self._jumped:
            self.jumps += 1
            info = info / ext.jump_sigma_scale**2
        self.odometry_edges.append(OdometryEdge(from_scan, to_scan, info, source, self._jumped))
        return info

    def pose(self, keyframe_id: int) -> np.ndarray:
        """Current estimate of a keyframe's pose: the saved map's for session keyframes."""
        if keyframe_id < self.first_id:
            return self.session.T_map[keyframe_id]
        return self.graph.pose(keyframe_id)

    def keyframe_scan(self, keyframe_id: int) -> int | None:
        """The scan index of one of this run's keyframes; None for a saved map's."""
        return None if keyframe_id < self.first_id else self.keyframes[keyframe_id - self.first_id].scan

    def _same_frame(self, keyframe_id: int) -> bool:
        """Whether pose(keyframe_id) is in the same frame as this run's poses (for ICP guesses)."""
        return self.aligned or keyframe_id >= self.first_id

    def _close_loops(self, kf: Keyframe) -> list[LoopRecord]:
        records = [] if self.loop_closer is None else self.loop_closer.process(kf, self.pose, self._same_frame)
        with self.timer("graph_update"):
            offered = []
            for rec in records:
                if not rec.result.accepted:
                    continue
                if rec.in_map and not self.aligned:
                    self._unaligned.append(rec)
                    continue
                offered.append(rec)
            if offered:
                injected = self.consistency.inject(kf, self.keyframes[:kf.id - self.first_id],
                                                   self.config.loop_closure.exclusion_keyframes, offered[0],
                                                   self.graph.pose)
                records = records + injected
                offered += injected
            for rec in offered:
                self._offer(rec)
            if not self.aligned and self._unaligned:
                self._try_align()
            self.graph.optimize()
            self.consistency.settle(self.graph)
        if self.loop_closer is not None and self.consistency.keyframe_done():
            with self.timer("consistency"):
                self.consistency.group_check(self.graph)
        self.loops.extend(records)
        return records

    def _offer(self, rec: LoopRecord) -> None:
        """A verified loop in the graph's frame: into the graph if the consistency gate passes it."""
        if rec.in_map and rec.match not in self.graph:
            self.graph.add_fixed(rec.match, self.session.T_map[rec.match])
        self.consistency.offer(self.graph, rec)

    def _try_align(self) -> None:
        """Place this run in the session's map once `session.alignment_loops` accepted loops into
        the map imply the same T_map_odometry (within the tolerances); the graph is then rebuilt
        in the map frame with the session's keyframes fixed and no prior of its own."""
        cfg = self.config.session
        implied = [self.session.T_map[r.match] @ r.result.T_match_query @ geometry.inv(self.graph.pose(r.query))
                   for r in self._unaligned]
        best: list[int] = []
        for A in implied:
            errors = [geometry.pose_error(A, B) for B in implied]
            agree = [j for j, (m, deg) in enumerate(errors)
                     if m <= cfg.alignment_tolerance_m and deg <= cfg.alignment_tolerance_deg]
            best = agree if len(agree) > len(best) else best
        if len(best) < cfg.alignment_loops:
            return
        A = implied[best[-1]]
        current = {k.id: self.graph.pose(k.id) for k in self.keyframes}
        self.graph = self._new_graph(anchor_first=False)
        for k in self.keyframes:
            self.graph.add_keyframe(k.id, A @ current[k.id])
        for i, j, T, info in self._edges:
            self.graph.add_odometry(i, j, T, info)
        self.consistency.reinsert(self.graph)  # loops within this run that were in the old graph
        for j in best:  # they define the alignment: in without the gate, but the group check sees them
            rec = self._unaligned[j]
            if rec.match not in self.graph:
                self.graph.add_fixed(rec.match, self.session.T_map[rec.match])
            self.consistency.force(self.graph, rec)
        for j, rec in enumerate(self._unaligned):
            if j not in best:  # verified, but contradicted by the loops that placed the run
                rec.result.accepted, rec.result.reason = False, "disagrees with the map alignment"
                logger.warning("loop %d->%d into the saved map disagrees with the alignment; rejected",
                               rec.query, rec.match)
        self.aligned, self.alignment, self._unaligned = True, A, []
        logger.info("aligned to the saved map with %d loops", len(best))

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
