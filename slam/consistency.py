"""Loop admission: which verified loops enter the pose graph, and leave it. This module alone
adds and removes loop factors (`offer`, `group_check`, `reinsert`, `force`), on top of the robust kernel.

Two checks (config section `consistency`):
1. Mahalanobis gate: the loop's measured relative pose must agree with the graph's current
   estimate within the graph's uncertainty (the joint marginal of the two keyframes, so drift that
   both share cancels) plus the loop's own covariance.
2. Group check: graduated non-convexity (GTSAM's GncLMOptimizer, truncated least squares) over
   the verified loops at once, odometry as known inliers; a loop it calls an outlier leaves the
   graph, a loop the gate held back that it calls an inlier enters. Loops the gate found far off
   (chi-square over `readmit_factor` times the bound) never enter, and are left out of it. During
   a run it is local: the loops offered since the last check and the loops among the keyframes
   within `group_window_keyframes` odometry edges of theirs, on that part of the graph
   (`PoseGraph.gnc_weights` with keys), so its cost does not grow with the map; at the end of a
   run (`everything`) over every loop.

The loop's covariance is the verifier's (`VerificationResult.information`, its inverse): the
gate, the group check and the pose graph's loop factor weigh a loop with the same matrix.

For testing, `inject_outliers` offers random wrong loops alongside the real ones.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy.stats import chi2

from slam import geometry
from slam.config import ConsistencyConfig
from slam.keyframes import Keyframe
from slam.loops import LoopRecord
from slam.pose_graph import PoseGraph
from verification.types import VerificationResult

logger = logging.getLogger(__name__)

GATE_REASON = "inconsistent with the graph"
GROUP_REASON = "disagrees with the other loops (GNC)"


class LoopConsistency:
    """Decides which verified loops enter the graph, puts them in and takes them out; keeps every
    loop it was offered (a loop is in the graph while its `handle` is set)."""

    def __init__(self, config: ConsistencyConfig):
        self.config = config
        self.threshold = float(chi2.ppf(config.probability, 6))
        self.offered: list[LoopRecord] = []  # every loop offered with both keyframes in the graph's frame
        self.gated = self.group_rejected = self.readmitted = 0
        self._rng = np.random.default_rng([config.inject_seed, 6])
        self._real = self.injected = 0
        self._keyframes_since_group = 0
        self._new_since_group = 0
        self._offered_now = False  # a loop was offered on this keyframe (the gate's joint marginal ran)
        self._checked = 0  # offered[:_checked] were there at the last group check

    @staticmethod
    def information(rec: LoopRecord) -> np.ndarray:
        """The loop's (6,6) information, rotation first: the one matrix the gate (as its inverse),
        the group check and the graph's loop factor all use."""
        return rec.result.information

    def covariance(self, rec: LoopRecord) -> np.ndarray:
        """The loop's covariance in the gate: the inverse of `information`."""
        return np.linalg.inv(self.information(rec))

    def offer(self, graph: PoseGraph, rec: LoopRecord) -> bool:
        """A verified loop in the graph's frame: into the graph if it passes the gate. True if it went in."""
        if not self.admit(graph, rec):
            return False
        _insert(graph, rec)
        return True

    def reinsert(self, graph: PoseGraph) -> None:
        """Into a rebuilt `graph` (a run aligned to a saved map), every offered loop that was in the old one."""
        for rec in self.offered:
            if rec.handle is not None:
                _insert(graph, rec)

    def force(self, graph: PoseGraph, rec: LoopRecord) -> None:
        """Into the graph without the gate (the loops that aligned a run to a saved map); the group check sees it."""
        self.offered.append(rec)
        _insert(graph, rec)

    def finish(self, graph: PoseGraph) -> None:
        """The end of a run: one group check over every loop (`group_check` with everything), the
        graph optimized with its verdict, and the loops the graph dropped marked (`settle`)."""
        self.group_check(graph, everything=True)
        graph.optimize()
        self.settle(graph)

    def settle(self, graph: PoseGraph) -> None:
        """Mark rejected the loops the graph dropped by itself because no solve was possible with
        them (`PoseGraph.dropped_loops`)."""
        for rec in self.offered:
            if rec.handle is not None and rec.handle in graph.dropped_loops:
                reason = graph.dropped_loops[rec.handle]
                rec.handle = None
                _reject(rec, f"dropped by the pose graph ({reason})")

    def admit(self, graph: PoseGraph, rec: LoopRecord) -> bool:
        """Record the offered loop; True if it passes the gate (or the gate is off). Does not touch the graph."""
        self.offered.append(rec)
        self._new_since_group += 1
        self._offered_now = True
        if not rec.injected:
            self._real += 1
        if not self.config.enabled:
            return True
        rec.chi2 = graph.loop_chi2(rec.match, rec.query, rec.result.T_match_query, self.covariance(rec))
        if rec.chi2 <= self.threshold:
            return True
        self.gated += 1
        _reject(rec, f"{GATE_REASON} (chi2 {rec.chi2:.0f} > {self.threshold:.0f})")
        logger.debug("loop %d->%d gated: chi2 %.1f", rec.query, rec.match, rec.chi2)
        return False

    def keyframe_done(self) -> bool:
        """Count a keyframe; True when the group check is due: group_every_keyframes since the last
        one, on a keyframe no loop was offered on, or at most half that many keyframes later
        whatever comes. The gate's and the group check's joint marginals (each tens of ms on a long
        map) so fall on different keyframes instead of adding up on one."""
        self._keyframes_since_group += 1
        offered, self._offered_now = self._offered_now, False
        every = self.config.group_every_keyframes
        return (self.config.group_check != "none" and self._new_since_group > 0
                and self._keyframes_since_group >= every
                and (not offered or self._keyframes_since_group >= every + every // 2))

    def _may_enter(self, rec: LoopRecord) -> bool:
        """Whether the group check may have the loop in the graph: it is there, or the gate did not
        find it far off (chi-square at most readmit_factor times the bound)."""
        return rec.handle is not None or (rec.chi2 or 0.0) <= self.config.readmit_factor * self.threshold

    def group_check(self, graph: PoseGraph, everything: bool = False) -> None:
        """GNC over the offered loops that may be in the graph (`_may_enter`): those offered since
        the last check and those near them (`group_window_keyframes`), or every one if `everything`,
        if the window is None, or if the part of the graph near them is half of it or more; loops it
        calls inliers go in, outliers come out. A loop the gate found far off stays out whatever GNC
        says, so it is not in GNC's problem either: weighed as it is (not softened), a cluster of
        such loops, e.g. aliased one block over, could outweigh the odometry there and drag GNC's
        solution to itself, making outliers of the right loops."""
        fresh, self._checked = self.offered[self._checked:], len(self.offered)
        self._keyframes_since_group = self._new_since_group = 0
        if self.config.group_check == "none" or not self.offered or not (fresh or everything):
            return
        self.settle(graph)
        keys, window = None, self.config.group_window_keyframes
        if not everything and window is not None:
            near = graph.around({k for r in fresh for k in (r.match, r.query)}, window)
            keys = near if len(near) < len(graph) / 2 else None
        candidates = [r for r in self.offered if self._may_enter(r)
                      and (keys is None or (r.match in keys and r.query in keys))]
        if not candidates:
            return
        loops = [(r.match, r.query, r.result.T_match_query, self.information(r)) for r in candidates]
        weights = graph.gnc_weights(loops, self.config.probability, keys=keys)
        for rec, w in zip(candidates, weights):
            inlier = w >= 0.5
            if inlier and rec.handle is None:
                _insert(graph, rec)
                rec.result.accepted = True
                rec.result.reason = ("injected, " if rec.injected else "") + "accepted by the group check (GNC)"
                self.readmitted += 1
            elif not inlier and rec.handle is not None:
                graph.remove_loop(rec.handle)
                rec.handle = None
                _reject(rec, GROUP_REASON)
                self.group_rejected += 1

    def inject(self, kf: Keyframe, keyframes: list[Keyframe], exclusion: int, template: LoopRecord,
               graph_pose=None) -> list[LoopRecord]:
        """Wrong loops from `kf` to older keyframes, as many as keep the injected share of offered
        loops at `inject_outliers`, with the confidence of the real loop `template`. Kind
        `random`: any older keyframe, a pose within inject_max_m at any yaw. Kind `slide` (needs
        graph_pose(id) -> (4,4)): an older keyframe within 2 inject_max_m in the graph, its
        graph pose slid 1 to inject_max_m forward or back."""
        cfg = self.config
        f = cfg.inject_outliers
        older = [k for k in keyframes if k.id <= kf.id - exclusion]
        if cfg.inject_kind == "slide" and graph_pose is not None and older:
            here = graph_pose(kf.id)[:3, 3]
            older = [k for k in older if np.linalg.norm(graph_pose(k.id)[:3, 3] - here) < 2 * cfg.inject_max_m]
        records = []
        while f > 0 and older and self.injected < f / (1 - f) * self._real:
            match = older[int(self._rng.integers(len(older)))]
            if cfg.inject_kind == "slide" and graph_pose is not None:
                slide = self._rng.uniform(1.0, cfg.inject_max_m) * self._rng.choice([-1.0, 1.0])
                T = geometry.inv(graph_pose(match.id)) @ graph_pose(kf.id) @ geometry.make(t=[slide, 0.0, 0.0])
            else:
                r = cfg.inject_max_m
                t = np.r_[self._rng.uniform(-r, r, 2), self._rng.uniform(-1, 1)]
                T = geometry.make(geometry.rot_z(self._rng.uniform(-np.pi, np.pi)), t)
            result = VerificationResult(True, T, template.result.information.copy(), np.nan, np.nan, np.nan,
                                        "injected", initial_guess="injected")
            records.append(LoopRecord(kf.id, match.id, kf.scan, match.scan, np.nan, result, injected=True))
            self.injected += 1
        return records

    def summary(self) -> dict:
        offered_injected = [r for r in self.offered if r.injected]
        return {"gate_threshold_chi2": self.threshold, "offered": len(self.offered), "gated": self.gated,
                "group_check": self.config.group_check, "group_rejected": self.group_rejected,
                "readmitted_by_group": self.readmitted, "injected": len(offered_injected),
                "injected_in_graph": sum(r.handle is not None for r in offered_injected),
                "real_out_of_graph": sum(r.handle is None for r in self.offered if not r.injected)}


def _reject(rec: LoopRecord, reason: str) -> None:
    rec.result.accepted = False
    rec.result.reason = ("injected, " if rec.injected else "") + reason


def _insert(graph: PoseGraph, rec: LoopRecord) -> None:
    rec.handle = graph.add_loop(rec.match, rec.query, rec.result.T_match_query, LoopConsistency.information(rec))
