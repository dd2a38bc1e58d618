"""Pose graph on GTSAM iSAM2. The only module of pse-slam that imports gtsam.

Variables are keyframe poses T_world_keyframe (4x4, sensor frame). Factors:
a prior on the first keyframe (or on the fixed keyframes of a saved map), odometry between-factors with a Gaussian noise model, and loop
between-factors behind a robust kernel. Information matrices are 6x6 in GTSAM's Pose3 tangent
order: rotation (rad) first, then translation (m).

No GTSAM exception leaves this module. What enters is checked first (`GraphError` naming the
factor: finite rigid poses; (6,6) finite, symmetric, positive definite information; keyframes that
exist). A solve GTSAM cannot do (e.g. an indeterminate system) is recovered in `optimize`: a new
iSAM2 is solved on this class's own copy of the factors from the last estimate, with weak odometry
strengthened and the newest loops left out as needed; GraphError if nothing solves. Loops left
out so are in `PoseGraph.dropped_loops`.
"""
from __future__ import annotations

import logging
from pathlib import Path

import gtsam
import numpy as np

from slam import geometry
from slam.errors import GraphError

logger = logging.getLogger(__name__)

# What the gtsam bindings raise for its C++ exceptions (IndeterminantLinearSystemException and most
# others arrive as RuntimeError, std::invalid_argument as ValueError, std::out_of_range as IndexError).
_GTSAM_ERRORS = (RuntimeError, ValueError, IndexError)
# The odometry floor of a recovery: an edge whose information's largest eigenvalue is under this
# fraction of the median edge's (or, if larger, the median loop's) is scaled up to it. Scaled, not
# clipped per eigenvalue: GTSAM cannot solve a long chain whose rotation is no stiffer than its
# translation (information near isotropic), so the edge's shape is kept.
ODOMETRY_FLOOR = 1e-2
# iSAM2 relinearizes (the variables whose delta passed the threshold) on every this many updates:
# a loop's linear solution comes at once and relinearization catches up over the next updates,
# instead of iterations in the same update that relinearize every keyframe the loop moved a little
# (most of an update's time on a long map). Unless a loop turned some keyframe more than
# RELINEARIZE_NOW_RAD from where the graph was linearized (a drift corrected: rotation is what makes
# the linear solution wrong; a shift is near linear): then it relinearizes at once, up to
# extra_iterations times.
RELINEARIZE_SKIP = 10
RELINEARIZE_NOW_RAD = 0.01

_KERNELS = {
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "tukey": gtsam.noiseModel.mEstimator.Tukey,
    "geman-mcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
}


def sigmas_to_information(rot_sigma: float, trans_sigma: float) -> np.ndarray:
    """Diagonal (6,6) information from a rotation sigma (rad) and a translation sigma (m)."""
    return np.diag([rot_sigma**-2] * 3 + [trans_sigma**-2] * 3)


def odometry_information(config, T_rel: np.ndarray) -> np.ndarray:
    """The stated odometry noise of a keyframe edge (config: PoseGraphConfig): per axis,
    sigma = floor + rate * distance travelled, as a diagonal (6,6) information."""
    dist = float(np.linalg.norm(np.asarray(T_rel)[:3, 3]))
    trans = config.odom_trans_sigma_m + config.odom_trans_sigma_per_m * dist
    rot = np.radians(config.odom_rot_sigma_deg + config.odom_rot_sigma_deg_per_m * dist)
    return sigmas_to_information(rot, trans)


KISS_ICP_MIN_DISTANCE_M = 0.5  # KISS-ICP's drift model (odometry.kiss_icp_drift_*): a shorter edge counts as this long


def random_walk_information(rot_deg: float | None, trans_m: float | None, min_distance_m: float,
                            T_rel: np.ndarray) -> np.ndarray | None:
    """The noise of a keyframe edge under a drift model: a random walk, per axis sigma = rate *
    sqrt(distance travelled, at least min_distance_m), rot_deg (deg) and trans_m (m) per sqrt(m),
    as a diagonal (6,6) information; None when the model is off (either rate None): the caller then
    takes the fixed model (`odometry_information`)."""
    if rot_deg is None or trans_m is None:
        return None
    root = np.sqrt(max(float(np.linalg.norm(np.asarray(T_rel)[:3, 3])), min_distance_m))
    return sigmas_to_information(np.radians(rot_deg) * root, trans_m * root)


def drift_information(external, T_rel: np.ndarray) -> np.ndarray | None:
    """The drift model of an external odometry without covariances (external:
    ExternalOdometryConfig, its drift_* rates; `random_walk_information`)."""
    return random_walk_information(external.drift_rot_deg_per_sqrt_m, external.drift_trans_m_per_sqrt_m,
                                   external.drift_min_distance_m, T_rel)


def external_edge_information(config, T_rel: np.ndarray) -> tuple[np.ndarray, str]:
    """(information, source) of a keyframe edge of an external odometry that gave no covariance
    (config: SlamConfig): the drift model ("drift") when set, else the fixed model ("model")."""
    info = drift_information(config.odometry.external, T_rel)
    return (odometry_information(config.pose_graph, T_rel), "model") if info is None else (info, "drift")


def own_edge_information(config, T_rel: np.ndarray) -> tuple[np.ndarray, str]:
    """(information, source) of a keyframe edge of our odometry whose steps gave no covariance
    (config: SlamConfig): kiss-icp's drift model (odometry.kiss_icp_drift_*, "drift") when set, the
    odometry is kiss-icp and pose_graph.odometry_covariance is "registration", else (and for a vgicp
    step without one: a failed registration, a skipped scan) the fixed model ("model")."""
    odom = config.odometry
    kiss = odom.kind == "kiss-icp" and config.pose_graph.odometry_covariance == "registration"
    info = None if not kiss else random_walk_information(
        odom.kiss_icp_drift_rot_deg_per_sqrt_m, odom.kiss_icp_drift_trans_m_per_sqrt_m, KISS_ICP_MIN_DISTANCE_M, T_rel)
    return (odometry_information(config.pose_graph, T_rel), "model") if info is None else (info, "drift")


class PoseGraph:
    """Incremental pose graph: add keyframes and factors, `optimize`, read 4x4 estimates.

    dropped_loops: handle -> reason for every loop the graph took out by itself because no solve
    was possible with it (see `optimize`). Such a loop is out of the graph as if `remove_loop` had
    been called (removing it again is a no-op); the caller should mark it rejected."""

    def __init__(self, robust_kernel: str, kernel_width: float, relinearize_threshold: float = 0.01,
                 prior_sigma: float = 1e-6, *, extra_iterations: int, anchor_first: bool = True,
                 relinearize_skip: int = RELINEARIZE_SKIP, loop_every: int = 1):
        """robust_kernel, kernel_width, extra_iterations: PoseGraphConfig's (no defaults here: the
        config holds them). anchor_first: the first keyframe added gets a prior fixing it (False
        when the caller anchors the graph itself with `add_fixed`). relinearize_skip: iSAM2
        relinearizes on every this many updates (see RELINEARIZE_SKIP). loop_every: loop factors
        added (`add_loop`) wait and enter iSAM2 together on the first update after every this many
        keyframes (`optimize`), so the expensive update a loop brings (re-eliminating the Bayes tree
        from the loop's keyframes up, relinearizing what it moved) comes once per that many
        keyframes rather than with each loop; `converge` (and `poses`, `write_g2o`) puts them in at
        once. Until then the gate's marginals and `pose` are the graph's without them."""
        if robust_kernel not in _KERNELS:
            raise ValueError(f"unknown robust kernel {robust_kernel!r}; one of {sorted(_KERNELS)}")
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = relinearize_skip
        self._params = params  # for a rebuild
        self._isam = gtsam.ISAM2(params)
        self._kernel = _KERNELS[robust_kernel].Create(kernel_width)
        self._prior_sigma = prior_sigma
        self._extra_iterations = extra_iterations
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._all_factors = gtsam.NonlinearFactorGraph()  # priors and odometry, for g2o export, GNC and rebuilds
        self._odometry: dict[int, tuple] = {}  # position in _all_factors -> (i, j, Pose3, information)
        self._edges_at: dict[int, list[int]] = {}  # keyframe -> positions in _odometry of its edges
        self._guesses = gtsam.Values()  # every variable's initial estimate, for a rebuild
        self._loops: dict[int, gtsam.BetweenFactorPose3] = {}  # handle -> the loop's Gaussian factor
        self._robust: dict[int, gtsam.BetweenFactorPose3] = {}  # handle -> the loop's factor in iSAM2
        self._loop_scale: dict[int, float] = {}  # handle -> information's largest eigenvalue, every loop
        self._loop_info: dict[int, np.ndarray] = {}  # handle -> the loop's information in the graph
        self._scales: tuple[np.ndarray, float] | None = None  # (D, loop factor) once `calibrate` fitted them
        self._loop_index: dict[int, int] = {}  # handle -> iSAM2 factor index
        self._pending_loops: list[tuple[int, int]] = []  # (handle, position in _new_factors)
        self._held: list[int] = []  # handles of loops added but not yet given to iSAM2 (loop_every)
        self._loop_every = max(1, int(loop_every))
        self._loops_at = 0  # len(self) when held loops last went into iSAM2
        self._remove: list[int] = []  # iSAM2 factor indices to remove on the next update
        self._next_handle = 0
        # No cached Values of every pose: retracting them all after each update cost most of the
        # update time on long maps. Poses are read from iSAM2 per key (`_pose3`); a full estimate is
        # built only where one is needed (`poses`, `write_g2o`, `gnc_weights`).
        self._num_variables = 0  # variables added (pending or in iSAM2)
        self._loops_since_update = 0
        self._anchor_first = anchor_first
        self._floor: float | None = None  # set by a recovery that strengthened the odometry
        self.num_loops = 0
        self.dropped_loops: dict[int, str] = {}

    @classmethod
    def from_config(cls, pg, anchor_first: bool = True) -> PoseGraph:
        """The graph a PoseGraphConfig `pg` describes (kernel, iterations, loop batching)."""
        return cls(pg.robust_kernel, pg.kernel_width, extra_iterations=pg.extra_iterations,
                   anchor_first=anchor_first, loop_every=pg.loop_every_keyframes)

    def __len__(self) -> int:
        return self._num_variables

    def add_keyframe(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """Add a variable with its initial estimate; the first one added gets the prior (fixed)."""
        pose = self._new_variable(key, T_world_keyframe)
        if len(self) == 1 and self._anchor_first:
            self._add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))

    def add_fixed(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """A variable held at T_world_keyframe by a tight prior (a keyframe of a saved map)."""
        pose = self._new_variable(key, T_world_keyframe)
        self._add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))

    def _new_variable(self, key: int, T_world_keyframe: np.ndarray) -> gtsam.Pose3:
        if key in self:
            raise GraphError(f"keyframe {key}: already in the graph")
        pose = gtsam.Pose3(_rigid(T_world_keyframe, f"keyframe {key}: pose"))
        self._new_values.insert(key, pose)
        self._guesses.insert(key, pose)
        self._num_variables += 1
        return pose

    def __contains__(self, key: int) -> bool:
        return self._new_values.exists(key) or self._isam.valueExists(key)

    def add_odometry(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Between-factor from keyframe i to j: T_i_j = inv(T_world_i) @ T_world_j."""
        name = f"odometry {i}->{j}"
        measured = self._measurement(name, i, j, T_i_j)
        information = _information(information, name)
        if self._scales is not None:
            information = self._scales[0] @ information @ self._scales[0]
        if self._floor is not None:
            information = _floored(information, self._floor)
        noise = gtsam.noiseModel.Gaussian.Information(information)
        self._odometry[self._all_factors.size()] = (i, j, measured, information)
        for key in (i, j):
            self._edges_at.setdefault(key, []).append(self._all_factors.size())
        self._add(gtsam.BetweenFactorPose3(i, j, measured, noise))

    def add_loop(self, match: int, query: int, T_match_query: np.ndarray, information: np.ndarray) -> int:
        """Robust loop between-factor: measured pose of `query` in the frame of `match`.
        Returns a handle for `remove_loop`."""
        name = f"loop {query}->{match}"
        measured = self._measurement(name, match, query, T_match_query)
        information = _information(information, name)
        if self._scales is not None:
            information = information / self._scales[1]
        handle, self._next_handle = self._next_handle, self._next_handle + 1
        self._loop_scale[handle] = np.linalg.eigvalsh(information)[-1]
        self._loop_info[handle] = information
        self._loops[handle], self._robust[handle] = self._loop_factors(match, query, measured, information)
        self._held.append(handle)
        self.num_loops += 1
        return handle

    def _loop_factors(self, match: int, query: int, measured: gtsam.Pose3, information: np.ndarray):
        """(Gaussian, robust) between-factors of a loop: iSAM2 takes the robust one; g2o cannot
        store robust models, so the Gaussian one is exported (and GNC's input)."""
        gaussian = gtsam.noiseModel.Gaussian.Information(information)
        return (gtsam.BetweenFactorPose3(match, query, measured, gaussian),
                gtsam.BetweenFactorPose3(match, query, measured, gtsam.noiseModel.Robust.Create(self._kernel, gaussian)))

    def _measurement(self, name: str, a: int, b: int, T_a_b: np.ndarray) -> gtsam.Pose3:
        """The checked relative pose of a between-factor from keyframe a to b."""
        for key in (a, b):
            if key not in self:
                raise GraphError(f"{name}: keyframe {key} is not in the graph")
        if a == b:
            raise GraphError(f"{name}: a factor needs two different keyframes")
        return gtsam.Pose3(_rigid(T_a_b, f"{name}: relative pose"))

    def remove_loop(self, handle: int) -> None:
        """Take a loop factor out of the graph (it is removed on the next `optimize`). A loop the
        graph dropped itself (in `dropped_loops`) is out already: nothing to do."""
        if handle in self.dropped_loops:
            return
        if handle not in self._loops:
            raise KeyError(f"no loop with handle {handle} in the graph")
        if handle in self._held:  # never given to iSAM2
            self._held.remove(handle)
            del self._loops[handle], self._robust[handle], self._loop_info[handle]
            self.num_loops -= 1
            return
        if handle not in self._loop_index:
            self.optimize()  # the factor must be in iSAM2 to have an index
            if handle in self.dropped_loops:
                return
        self._remove.append(self._loop_index.pop(handle))
        del self._loops[handle], self._robust[handle], self._loop_info[handle]
        self._loops_since_update += 1
        self.num_loops -= 1

    def relative_covariance(self, i: int, j: int) -> np.ndarray:
        """(6,6) covariance of T_i_j = inv(T_world_i) @ T_world_j under the current graph (joint
        marginal of i and j, so shared drift cancels), in T_i_j's tangent space, rotation first."""
        C = self._relative_covariance(i, j, f"covariance {i}->{j}")
        if C is None:
            raise GraphError(f"covariance {i}->{j}: GTSAM could not compute the joint marginal")
        return C

    def _relative_covariance(self, i: int, j: int, name: str) -> np.ndarray | None:
        """relative_covariance, or None (with a warning) where GTSAM fails on the marginals."""
        for key in (i, j):
            if key not in self:
                raise GraphError(f"{name}: keyframe {key} is not in the graph")
        self.optimize()
        try:
            joint = self._isam.jointMarginalCovariance([i, j])
        except _GTSAM_ERRORS as error:
            logger.warning("%s: GTSAM could not compute the joint marginal (%s)", name, _message(error))
            return None
        C_ii, C_ij, C_jj = joint.at(i, i), joint.at(i, j), joint.at(j, j)
        T_ij = self._pose3(i).between(self._pose3(j))
        A = -T_ij.inverse().AdjointMap()  # d(T_i_j) / d(T_world_i); identity for T_world_j
        return A @ C_ii @ A.T + A @ C_ij + C_ij.T @ A.T + C_jj

    def loop_chi2(self, match: int, query: int, T_match_query: np.ndarray, covariance: np.ndarray) -> float:
        """Squared Mahalanobis distance of a loop measurement from the graph's current relative
        pose of the two keyframes, under the graph's uncertainty plus the loop's `covariance` (6,6).
        Infinite (the loop fails any gate; a warning says why) where GTSAM cannot give the graph's."""
        name = f"loop {query}->{match}"
        measured = self._measurement(name, match, query, T_match_query)
        covariance = _information(covariance, name, "covariance")
        C = self._relative_covariance(match, query, name)
        if C is None:
            return float("inf")
        S = C + covariance
        predicted = self._pose3(match).between(self._pose3(query))
        e = gtsam.Pose3.Logmap(predicted.between(measured))
        return float(e @ np.linalg.solve(S, e))

    def _neighbours(self, key: int):
        """(keyframe, position in _odometry) of each odometry edge of `key`."""
        for position in self._edges_at.get(key, ()):
            i, j = self._odometry[position][:2]
            yield (j if i == key else i), position

    def around(self, keys, hops: int | None = None, within: set[int] | None = None) -> set[int]:
        """The keyframes at most `hops` odometry edges from any of `keys` (them included; None: any
        number), going only through keyframes `within` (None: all)."""
        seen, frontier, step = set(keys), set(keys), 0
        while frontier and (hops is None or step < hops):
            frontier = {n for k in frontier for n, _ in self._neighbours(k)
                        if n not in seen and (within is None or n in within)}
            seen |= frontier
            step += 1
        return seen

    def gnc_weights(self, loops: list[tuple[int, int, np.ndarray, np.ndarray]], probability: float,
                    keys: set[int] | None = None) -> np.ndarray:
        """Graduated non-convexity (GTSAM's GncLMOptimizer, truncated least squares) over the
        priors and odometry (known inliers) plus `loops` (match, query, T_match_query, information):
        the weight of each loop, 1 for inliers and 0 for outliers. A loop is an inlier if its
        residual fits the chi-square bound at `probability`. Batch over the whole graph, so its cost
        grows with it; with `keys`, over that part of the graph only (`_local_factors`: every loop's
        keyframes must be among them), so its cost grows with the part. GraphError if GTSAM fails on it."""
        self.optimize()
        graph = gtsam.NonlinearFactorGraph()
        if keys is None:
            graph.push_back(self._all_factors)
            values = None
        else:
            factors, values = self._local_factors(set(keys))
            graph.push_back(factors)
        known = list(range(graph.size()))
        for match, query, T, info in loops:
            name = f"loop {query}->{match}"
            noise = gtsam.noiseModel.Gaussian.Information(_information(info, name))
            graph.add(gtsam.BetweenFactorPose3(match, query, self._measurement(name, match, query, T), noise))
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(known)
        try:
            optimizer = gtsam.GncLMOptimizer(graph, self._estimate() if values is None else values, params)
            optimizer.setInlierCostThresholdsAtProbability(probability)
            optimizer.optimize()
            return np.asarray(optimizer.getWeights())[len(known):]
        except _GTSAM_ERRORS as error:
            raise GraphError(f"the group check of {len(loops)} loops failed in GTSAM ({_message(error)}); "
                             "set consistency.group_check to none to run without it") from None

    def _local_factors(self, keys: set[int]) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The part of the graph on `keys`, for the group check, and its current estimate: the
        odometry among them; a prior holding the first stretch (keys joined by that odometry) where
        it is; and for each other stretch a between-factor from the first one at the current
        relative pose, with the graph's covariance of it (the joint marginal, as the gate's), which
        stands for the rest of the graph."""
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k in keys:
            values.insert(k, self._pose3(k))
        edges = {p for k in keys for n, p in self._neighbours(k) if n in keys}
        for position in sorted(edges):
            i, j, measured, information = self._odometry[position]
            factors.add(gtsam.BetweenFactorPose3(i, j, measured, gtsam.noiseModel.Gaussian.Information(information)))
        stretches, left = [], set(keys)
        while left:
            stretch = self.around({min(left)}, within=left)
            left -= stretch
            stretches.append(sorted(stretch))
        anchor = stretches[0][len(stretches[0]) // 2]
        factors.add(gtsam.PriorFactorPose3(anchor, values.atPose3(anchor),
                                           gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))
        for stretch in stretches[1:]:
            other = stretch[len(stretch) // 2]
            C = self._relative_covariance(anchor, other, f"group check {anchor}->{other}")
            if C is None:
                raise GraphError(f"the group check could not tie keyframe {other} to {anchor}: GTSAM failed on "
                                 "the joint marginal")
            C = (C + C.T) / 2 + 1e-12 * np.eye(6)
            factors.add(gtsam.BetweenFactorPose3(anchor, other, values.atPose3(anchor).between(values.atPose3(other)),
                                                 gtsam.noiseModel.Gaussian.Covariance(C)))
        return factors, values

    def _add(self, factor) -> None:
        self._new_factors.add(factor)
        self._all_factors.add(factor)

    def optimize(self) -> list[int]:
        """One iSAM2 update with the new factors (relinearizing on every RELINEARIZE_SKIP-th; `converge`
        for more).

        Where GTSAM fails (e.g. an indeterminate system), the graph is solved afresh (a new iSAM2)
        from its last estimate: if some odometry edges are weak (under ODOMETRY_FLOOR) first with
        them strengthened to that floor (kept from then on; one warning says so), then as it is;
        then the same leaving out the loops added since the last successful update, newest first,
        one more per try. GraphError if nothing solves. A warning for each loop left out.
        Returns the handles of the loops this call left out; every call's are in `dropped_loops`
        (handle -> reason), which the caller reads to mark them rejected (`remove_loop` on one is
        a no-op)."""
        self._release(force=False)
        if self._new_factors.size() == 0 and self._new_values.size() == 0 and not self._remove:
            return []
        new_loops = [handle for handle, _ in self._pending_loops]
        try:
            self._update()
        except _GTSAM_ERRORS as error:
            return self._recover(error, new_loops)
        return []

    def _release(self, force: bool) -> None:
        """The held loops into the next update: if `force` or `loop_every` keyframes have come since
        they last went in."""
        if not self._held or not (force or len(self) - self._loops_at >= self._loop_every):
            return
        for handle in self._held:
            self._pending_loops.append((handle, self._new_factors.size()))
            self._new_factors.add(self._robust[handle])
        self._loops_since_update += len(self._held)
        self._held, self._loops_at = [], len(self)

    def _update(self) -> None:
        result = self._isam.update(self._new_factors, self._new_values, self._remove)
        indices = result.getNewFactorsIndices()
        for handle, position in self._pending_loops:
            if handle in self._loops:
                self._loop_index[handle] = indices[position]
        # Buffers must be cleared after every update or iSAM2 re-adds the same factors.
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._pending_loops, self._remove = [], []
        if self._loops_since_update and self._turned() > RELINEARIZE_NOW_RAD:
            self._relinearize()
        self._loops_since_update = 0

    def _turned(self) -> float:
        """The largest rotation (rad) of a variable's delta from its linearization point."""
        delta = self._isam.getDelta().vector().reshape(-1, 6)  # every variable is a Pose3, rotation first
        return float(np.abs(delta[:, :3]).max(initial=0.0))

    def _relinearize(self) -> None:
        """Up to extra_iterations iSAM2 updates relinearizing every variable past the threshold, until none is."""
        for _ in range(self._extra_iterations):
            if self._isam.update(force_relinearize=True).getVariablesRelinearized() == 0:
                break

    def converge(self) -> None:
        """Relinearize now (`_relinearize`): the estimate `poses` and `write_g2o` give. Between
        relinearizations (every RELINEARIZE_SKIP updates) the estimate is the linear solution around
        the last linearization point. Held loops (loop_every) go in first."""
        self._release(force=True)
        self.optimize()
        try:
            self._relinearize()
        except _GTSAM_ERRORS as error:  # keep the last estimate; the next optimize recovers if need be
            logger.warning("iSAM2 could not relinearize the pose graph (%s)", _message(error))

    def _recover(self, error: Exception, new_loops: list[int]) -> list[int]:
        """After a failed update: solve afresh, strengthening weak odometry and leaving out new
        loops until a solve succeeds (see `optimize`)."""
        why = _message(error)
        logger.warning("iSAM2 failed (%s); solving the pose graph afresh from its last estimate", why)
        values = self._last_estimate()
        new_loops = [h for h in new_loops if h in self._loops]
        self._held = []  # the solve afresh takes every loop, held ones included
        floor = max(self._odometry_floor(), self._floor or 0.0)
        weak = sum(np.linalg.eigvalsh(e[3])[-1] < floor for e in self._odometry.values())
        strengths = [True, False] if weak else [False]  # strengthened first where it is weak
        for strengthen, k in [(s, k) for k in range(len(new_loops) + 1) for s in strengths]:
            odometry = self._floored_factors(floor) if strengthen else self._all_factors
            dropped = new_loops[len(new_loops) - k:]
            loops = [h for h in self._loops if h not in dropped]
            factors = gtsam.NonlinearFactorGraph()
            factors.push_back(odometry)
            for h in loops:
                factors.add(self._robust[h])
            try:
                isam, indices = self._solve(factors, values)
            except _GTSAM_ERRORS:
                continue
            if strengthen:
                self._strengthen(floor, odometry, weak, why)
            for h in dropped:
                self._drop(h, why)
            self._isam = isam
            self._loop_index = {h: indices[odometry.size() + n] for n, h in enumerate(loops)}
            self._new_factors, self._new_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            self._pending_loops, self._remove, self._loops_since_update = [], [], 0
            return dropped
        tried = "afresh" + (", with its odometry strengthened" if weak else "")
        tried += f", without its {len(new_loops)} new loop(s)" if new_loops else ""
        raise GraphError(f"the pose graph cannot be solved ({why}), not even {tried}: it may not be anchored, or "
                         "its odometry information is too weak or ill-conditioned (if the odometry jumped at every "
                         "step, the scan stamps are likely wrong: give the real scan stamps, times.txt)")

    def _odometry_floor(self) -> float:
        """ODOMETRY_FLOOR times the larger of the median odometry edge's and the median loop's
        largest information eigenvalue. Lower medians, and loops: every one added (also those
        removed or dropped since) once there are two, so one overconfident loop does not count."""
        def lower_median(values):
            return np.sort(values)[(len(values) - 1) // 2] if len(values) else 0.0
        edges = lower_median([np.linalg.eigvalsh(e[3])[-1] for e in self._odometry.values()])
        loops = list(self._loop_scale.values()) if len(self._loop_scale) > 1 else []
        return ODOMETRY_FLOOR * max(edges, lower_median(loops))

    def _floored_factors(self, floor: float) -> gtsam.NonlinearFactorGraph:
        """_all_factors with each odometry edge's information strengthened to `floor` (`_floored`)."""
        return self._with_odometry({p: (i, j, T, _floored(info, floor)) for p, (i, j, T, info) in self._odometry.items()})

    def _with_odometry(self, odometry: dict) -> gtsam.NonlinearFactorGraph:
        """_all_factors with the odometry edges made afresh from `odometry` (as `_odometry`: position
        -> (i, j, measured, information)); the priors as they are."""
        graph = gtsam.NonlinearFactorGraph()
        for position in range(self._all_factors.size()):
            if position in odometry:
                i, j, measured, information = odometry[position]
                graph.add(gtsam.BetweenFactorPose3(i, j, measured, gtsam.noiseModel.Gaussian.Information(information)))
            else:
                graph.add(self._all_factors.at(position))
        return graph

    def _strengthen(self, floor: float, odometry: gtsam.NonlinearFactorGraph, weak: int, why: str) -> None:
        """Keep the odometry strengthened to `floor` (`odometry`: _floored_factors(floor)), the
        edges of now and every later one."""
        if self._floor is None:
            logger.warning("%d of %d odometry edges are too weak for GTSAM to solve the pose graph with its loops "
                           "(%s): from now on every edge is strengthened to at least %g of the median edge's or "
                           "loop's information. Edges this weak are usually down-weighted odometry jumps; if "
                           "every step was one, the scan stamps are likely wrong or missing: give the real scan "
                           "stamps (times.txt)", weak, len(self._odometry), why, ODOMETRY_FLOOR)
        self._floor, self._all_factors = floor, odometry
        self._odometry = {p: (i, j, T, _floored(info, floor)) for p, (i, j, T, info) in self._odometry.items()}

    def calibrate(self, min_loops: int, fit):
        """Fit the noise scales of the odometry edges (their rotation blocks) and of the
        loops from the loops in the graph (`slam.noise_fit`: their residuals against the odometry
        chain), then solve afresh with every odometry edge's and loop's covariance scaled so; edges
        and loops added later get the same scales. Loops whose keyframes are not both on one chain
        of odometry edges (a saved map's) do not count. Returns the NoiseScales (`applied` False,
        nothing changed, where the fitted model does not describe the loops, `NoiseScales.misfit`,
        or GTSAM cannot solve the scaled graph, a warning), or None with fewer than min_loops such
        loops. fit: `slam.noise_fit.fit_chain_loops` (passed in: the graph holds no statistics)."""
        self.converge()
        steps, covariances, node, segment = [], [], {}, {}  # node: key -> index on the chain; segment: key -> piece
        for i, j, measured, information in self._odometry.values():
            if not steps or i != last:  # a new piece of chain: an identity step with no noise joins it on
                steps.append(np.eye(4))
                covariances.append(np.zeros((6, 6)))
                node[i], segment[i] = len(steps), len(steps)  # a piece is named by its first node
            steps.append(measured.matrix())
            covariances.append(np.linalg.inv(information))
            node[j], segment[j], last = len(steps), segment[i], j
        loops = [(h, *f.keys()) for h, f in self._loops.items()]
        loops = [(h, m, q) for h, m, q in loops
                 if m in node and q in node and segment[m] == segment[q] and node[m] < node[q]]
        if len(loops) < max(min_loops, 3):
            return None
        pairs = np.array([(node[m], node[q]) for _, m, q in loops])
        measured = np.stack([self._loops[h].measured().matrix() for h, _, _ in loops])
        loop_covariances = np.array([np.linalg.inv(self._loop_info[h]) for h, _, _ in loops])
        scales = fit(np.stack(steps), np.stack(covariances), pairs, measured, loop_covariances)
        why = scales.misfit()
        if why is not None:
            logger.info("the edge noise fitted to %d loops is not used (%s): the graph keeps its stated noise",
                        scales.loops, why)
        scales.applied = why is None and self._rescale(scales)
        return scales

    def _rescale(self, scales) -> bool:
        """Solve afresh with the odometry covariances and the loops' scaled by `scales`; False (the
        graph unchanged, a warning) where GTSAM cannot."""
        D = scales.edge_weights()
        odometry = {p: (i, j, T, D @ info @ D) for p, (i, j, T, info) in self._odometry.items()}
        info = {h: I / scales.loop for h, I in self._loop_info.items()}
        all_factors = self._with_odometry(odometry)
        factors = gtsam.NonlinearFactorGraph()
        factors.push_back(all_factors)
        loops, robust = {}, {}
        for h, factor in self._loops.items():
            loops[h], robust[h] = self._loop_factors(*factor.keys(), factor.measured(), info[h])
            factors.add(robust[h])
        try:
            isam, indices = self._solve(factors, self._last_estimate())
        except _GTSAM_ERRORS as error:
            logger.warning("the pose graph could not be solved with its noise scaled by the loops' fit (%s): "
                           "kept as it was", _message(error))
            return False
        self._isam, self._all_factors, self._odometry = isam, all_factors, odometry
        self._loops, self._robust, self._loop_info = loops, robust, info
        self._loop_index = {h: indices[all_factors.size() + n] for n, h in enumerate(loops)}
        if self._scales is not None:  # fitted before: the new scales are on top of the old
            D, loop = self._scales[0] @ D, self._scales[1] * scales.loop
        else:
            loop = scales.loop
        self._scales = (D, loop)
        return True

    def _drop(self, handle: int, why: str) -> None:
        factor = self._loops.pop(handle)
        del self._robust[handle], self._loop_info[handle]
        self.num_loops -= 1
        match, query = factor.keys()
        self.dropped_loops[handle] = f"the pose graph could not be solved with it ({why})"
        logger.warning("loop %d->%d left out of the pose graph: GTSAM could not solve the graph with it (%s)",
                       query, match, why)

    def _solve(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values):
        """A fresh iSAM2 solved on `factors` from `values` (an update and the extra iterations);
        (isam, new factor indices). A GTSAM exception, or ValueError if the estimate is not finite."""
        isam = gtsam.ISAM2(self._params)
        indices = isam.update(factors, values).getNewFactorsIndices()
        for _ in range(self._extra_iterations):
            isam.update(force_relinearize=True)
        if not np.isfinite(gtsam.utilities.extractPose3(isam.calculateEstimate())).all():
            raise ValueError("non-finite estimate")
        return isam, list(indices)

    def _last_estimate(self) -> gtsam.Values:
        """Every variable's last estimate: iSAM2's linearization point where it is finite (after a
        failed update it is the last solve's), else the initial guess."""
        theta = self._isam.getLinearizationPoint()
        values = gtsam.Values()
        for key in self._guesses.keys():
            pose = theta.atPose3(key) if theta.exists(key) else None
            ok = pose is not None and np.isfinite(pose.matrix()).all()
            values.insert(key, pose if ok else self._guesses.atPose3(key))
        return values

    def _pose3(self, key: int) -> gtsam.Pose3:
        """The current estimate of one variable (the initial guess if not yet in iSAM2)."""
        if self._new_values.exists(key):
            return self._new_values.atPose3(key)
        if not self._isam.valueExists(key):
            raise GraphError(f"keyframe {key} is not in the graph")
        try:
            return self._isam.calculateEstimatePose3(key)
        except _GTSAM_ERRORS as error:  # only after a GraphError left the graph unsolved
            raise GraphError(f"keyframe {key}: no estimate, the pose graph is not solved ({_message(error)})") from None

    def _estimate(self) -> gtsam.Values:
        """iSAM2's estimate of every variable in it."""
        try:
            return self._isam.calculateEstimate()
        except _GTSAM_ERRORS as error:  # only after a GraphError left the graph unsolved
            raise GraphError(f"no estimate, the pose graph is not solved ({_message(error)})") from None

    def pose(self, key: int) -> np.ndarray:
        """Current estimate of T_world_keyframe (the initial guess if not yet optimised)."""
        return self._pose3(key).matrix()

    def poses(self) -> dict[int, np.ndarray]:
        """All current estimates, converged (`converge`), key -> (4,4)."""
        self.converge()
        estimate = self._estimate()
        return {k: estimate.atPose3(k).matrix() for k in estimate.keys()}

    def write_g2o(self, path: Path) -> None:
        """Write factors and current estimates, converged (`converge`), in g2o format (VERTEX_SE3:QUAT / EDGE_SE3:QUAT)."""
        self.converge()
        tmp = Path(str(path) + ".tmp")
        factors = gtsam.NonlinearFactorGraph()
        factors.push_back(self._all_factors)
        for factor in self._loops.values():
            factors.add(factor)
        gtsam.writeG2o(factors, self._estimate(), str(tmp))
        tmp.replace(path)


def _message(error: Exception) -> str:
    """The first paragraph of a GTSAM exception's text, on one line."""
    return " ".join(str(error).strip().split("\n\n")[0].split()) or type(error).__name__


def _rigid(T: np.ndarray, name: str) -> np.ndarray:
    """T as a float (4,4) array; GraphError unless it is a finite rigid transform."""
    problem = geometry.rigid_problem(T)
    if problem is not None:
        raise GraphError(f"{name} {problem}")
    return np.asarray(T, dtype=float)


def _floored(information: np.ndarray, floor: float) -> np.ndarray:
    """information scaled up so that its largest eigenvalue is at least `floor` (shape kept)."""
    top = np.linalg.eigvalsh(information)[-1]
    return information * (floor / top) if top < floor else information


def _information(M: np.ndarray, name: str, what: str = "information") -> np.ndarray:
    """M as a float (6,6) array; GraphError unless it is finite, symmetric and positive definite."""
    M = np.asarray(M, dtype=float)
    if M.shape != (6, 6):
        raise GraphError(f"{name}: {what} has shape {M.shape}, not (6, 6)")
    if not np.isfinite(M).all():
        raise GraphError(f"{name}: {what} is not finite")
    if np.abs(M - M.T).max() > 1e-3 * np.abs(M).max():  # an inverse is symmetric to round-off only
        raise GraphError(f"{name}: {what} is not symmetric")
    try:
        np.linalg.cholesky(M)  # what GTSAM's noise model takes of it (one triangle)
    except np.linalg.LinAlgError:
        w = np.linalg.eigvalsh(M)
        raise GraphError(f"{name}: {what} is not positive definite (eigenvalues {w[0]:.3g} to {w[-1]:.3g})") from None
    return M
