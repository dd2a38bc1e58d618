"""Pose graph on GTSAM iSAM2. The only module of pse-slam that imports gtsam.

Variables are keyframe poses T_world_keyframe (4x4, sensor frame). Factors:
a prior on the first keyframe (or on the fixed keyframes of a saved map), odometry between-factors with a Gaussian noise model, and loop
between-factors behind a robust kernel. Information matrices are 6x6 in GTSAM's Pose3 tangent
order: rotation (rad) first, then translation (m).
"""
from __future__ import annotations

import logging
from pathlib import Path

import gtsam
import numpy as np

logger = logging.getLogger(__name__)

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


class PoseGraph:
    """Incremental pose graph: add keyframes and factors, `optimize`, read 4x4 estimates."""

    def __init__(self, robust_kernel: str, kernel_width: float, relinearize_threshold: float = 0.01,
                 prior_sigma: float = 1e-6, *, extra_iterations: int, anchor_first: bool = True):
        """robust_kernel, kernel_width, extra_iterations: PoseGraphConfig's (no defaults here: the
        config holds them). anchor_first: the first keyframe added gets a prior fixing it (False
        when the caller anchors the graph itself with `add_fixed`)."""
        if robust_kernel not in _KERNELS:
            raise ValueError(f"unknown robust kernel {robust_kernel!r}; one of {sorted(_KERNELS)}")
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._kernel = _KERNELS[robust_kernel].Create(kernel_width)
        self._prior_sigma = prior_sigma
        self._extra_iterations = extra_iterations
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._all_factors = gtsam.NonlinearFactorGraph()  # priors and odometry, for g2o export and GNC
        self._loops: dict[int, gtsam.BetweenFactorPose3] = {}  # handle -> the loop's Gaussian factor
        self._loop_index: dict[int, int] = {}  # handle -> iSAM2 factor index
        self._pending_loops: list[tuple[int, int]] = []  # (handle, position in _new_factors)
        self._remove: list[int] = []  # iSAM2 factor indices to remove on the next update
        self._next_handle = 0
        # No cached Values of every pose: retracting them all after each update cost most of the
        # update time on long maps. Poses are read from iSAM2 per key (`_pose3`); a full estimate is
        # built only where one is needed (`poses`, `write_g2o`, `gnc_weights`).
        self._num_variables = 0  # variables added (pending or in iSAM2)
        self._loops_since_update = 0
        self._anchor_first = anchor_first
        self.num_loops = 0

    def __len__(self) -> int:
        return self._num_variables

    def add_keyframe(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """Add a variable with its initial estimate; the first one added gets the prior (fixed)."""
        pose = gtsam.Pose3(np.asarray(T_world_keyframe, dtype=float))
        self._new_values.insert(key, pose)
        self._num_variables += 1
        if len(self) == 1 and self._anchor_first:
            self._add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))

    def add_fixed(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """A variable held at T_world_keyframe by a tight prior (a keyframe of a saved map)."""
        pose = gtsam.Pose3(np.asarray(T_world_keyframe, dtype=float))
        self._new_values.insert(key, pose)
        self._num_variables += 1
        self._add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))

    def __contains__(self, key: int) -> bool:
        return self._new_values.exists(key) or self._isam.valueExists(key)

    def add_odometry(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Between-factor from keyframe i to j: T_i_j = inv(T_world_i) @ T_world_j."""
        noise = gtsam.noiseModel.Gaussian.Information(np.asarray(information, dtype=float))
        self._add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(np.asarray(T_i_j, dtype=float)), noise))

    def add_loop(self, match: int, query: int, T_match_query: np.ndarray, information: np.ndarray) -> int:
        """Robust loop between-factor: measured pose of `query` in the frame of `match`.
        Returns a handle for `remove_loop`."""
        gaussian = gtsam.noiseModel.Gaussian.Information(np.asarray(information, dtype=float))
        noise = gtsam.noiseModel.Robust.Create(self._kernel, gaussian)
        measured = gtsam.Pose3(np.asarray(T_match_query, dtype=float))
        handle, self._next_handle = self._next_handle, self._next_handle + 1
        self._pending_loops.append((handle, self._new_factors.size()))
        self._new_factors.add(gtsam.BetweenFactorPose3(match, query, measured, noise))
        # g2o cannot store robust models: export the Gaussian part.
        self._loops[handle] = gtsam.BetweenFactorPose3(match, query, measured, gaussian)
        self._loops_since_update += 1
        self.num_loops += 1
        return handle

    def remove_loop(self, handle: int) -> None:
        """Take a loop factor out of the graph (it is removed on the next `optimize`)."""
        if handle not in self._loops:
            raise KeyError(f"no loop with handle {handle} in the graph")
        if handle not in self._loop_index:
            self.optimize()  # the factor must be in iSAM2 to have an index
        self._remove.append(self._loop_index.pop(handle))
        del self._loops[handle]
        self._loops_since_update += 1
        self.num_loops -= 1

    def relative_covariance(self, i: int, j: int) -> np.ndarray:
        """(6,6) covariance of T_i_j = inv(T_world_i) @ T_world_j under the current graph (joint
        marginal of i and j, so shared drift cancels), in T_i_j's tangent space, rotation first."""
        self.optimize()
        joint = self._isam.jointMarginalCovariance([i, j])
        C_ii, C_ij, C_jj = joint.at(i, i), joint.at(i, j), joint.at(j, j)
        T_ij = self._pose3(i).between(self._pose3(j))
        A = -T_ij.inverse().AdjointMap()  # d(T_i_j) / d(T_world_i); identity for T_world_j
        return A @ C_ii @ A.T + A @ C_ij + C_ij.T @ A.T + C_jj

    def loop_chi2(self, match: int, query: int, T_match_query: np.ndarray, covariance: np.ndarray) -> float:
        """Squared Mahalanobis distance of a loop measurement from the graph's current relative
        pose of the two keyframes, under the graph's uncertainty plus the loop's `covariance` (6,6)."""
        S = self.relative_covariance(match, query) + np.asarray(covariance, dtype=float)
        predicted = self._pose3(match).between(self._pose3(query))
        e = gtsam.Pose3.Logmap(predicted.between(gtsam.Pose3(np.asarray(T_match_query, dtype=float))))
        return float(e @ np.linalg.solve(S, e))

    def gnc_weights(self, loops: list[tuple[int, int, np.ndarray, np.ndarray]], probability: float) -> np.ndarray:
        """Graduated non-convexity (GTSAM's GncLMOptimizer, truncated least squares) over the
        priors and odometry (known inliers) plus `loops` (match, query, T_match_query, information):
        the weight of each loop, 1 for inliers and 0 for outliers. A loop is an inlier if its
        residual fits the chi-square bound at `probability`. Batch, so its cost grows with the graph."""
        self.optimize()
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(self._all_factors)
        known = list(range(graph.size()))
        for match, query, T, info in loops:
            noise = gtsam.noiseModel.Gaussian.Information(np.asarray(info, dtype=float))
            graph.add(gtsam.BetweenFactorPose3(match, query, gtsam.Pose3(np.asarray(T, dtype=float)), noise))
        params = gtsam.GncLMParams()
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(known)
        optimizer = gtsam.GncLMOptimizer(graph, self._isam.calculateEstimate(), params)
        optimizer.setInlierCostThresholdsAtProbability(probability)
        optimizer.optimize()
        return np.asarray(optimizer.getWeights())[len(known):]

    def _add(self, factor) -> None:
        self._new_factors.add(factor)
        self._all_factors.add(factor)

    def optimize(self) -> None:
        """One iSAM2 update with the new factors (more iterations after a loop closure)."""
        if self._new_factors.size() == 0 and self._new_values.size() == 0 and not self._remove:
            return
        result = self._isam.update(self._new_factors, self._new_values, self._remove)
        indices = result.getNewFactorsIndices()
        for handle, position in self._pending_loops:
            if handle in self._loops:
                self._loop_index[handle] = indices[position]
        # Buffers must be cleared after every update or iSAM2 re-adds the same factors.
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._pending_loops, self._remove = [], []
        if self._loops_since_update:
            for _ in range(self._extra_iterations):
                self._isam.update()
            self._loops_since_update = 0

    def _pose3(self, key: int) -> gtsam.Pose3:
        """The current estimate of one variable (the initial guess if not yet in iSAM2)."""
        if self._new_values.exists(key):
            return self._new_values.atPose3(key)
        return self._isam.calculateEstimatePose3(key)

    def pose(self, key: int) -> np.ndarray:
        """Current estimate of T_world_keyframe (the initial guess if not yet optimised)."""
        return self._pose3(key).matrix()

    def poses(self) -> dict[int, np.ndarray]:
        """All current estimates, key -> (4,4)."""
        self.optimize()
        estimate = self._isam.calculateEstimate()
        return {k: estimate.atPose3(k).matrix() for k in estimate.keys()}

    def write_g2o(self, path: Path) -> None:
        """Write factors and current estimates in g2o format (VERTEX_SE3:QUAT / EDGE_SE3:QUAT)."""
        self.optimize()
        tmp = Path(str(path) + ".tmp")
        factors = gtsam.NonlinearFactorGraph()
        factors.push_back(self._all_factors)
        for factor in self._loops.values():
            factors.add(factor)
        gtsam.writeG2o(factors, self._isam.calculateEstimate(), str(tmp))
        tmp.replace(path)
