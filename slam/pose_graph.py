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


class PoseGraph:
    """Incremental pose graph: add keyframes and factors, `optimize`, read 4x4 estimates."""

    def __init__(self, robust_kernel: str = "cauchy", kernel_width: float = 1.0,
                 relinearize_threshold: float = 0.01, prior_sigma: float = 1e-6,
                 extra_iterations: int = 3, anchor_first: bool = True):
        """anchor_first: the first keyframe added gets a prior fixing it (False when the caller
        anchors the graph itself with `add_fixed`)."""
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
        self._all_factors = gtsam.NonlinearFactorGraph()  # kept for g2o export
        self._estimate = gtsam.Values()
        self._loops_since_update = 0
        self._anchor_first = anchor_first
        self.num_loops = 0

    def __len__(self) -> int:
        return self._estimate.size() + self._new_values.size()

    def add_keyframe(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """Add a variable with its initial estimate; the first one added gets the prior (fixed)."""
        pose = gtsam.Pose3(np.asarray(T_world_keyframe, dtype=float))
        self._new_values.insert(key, pose)
        if len(self) == 1 and self._anchor_first:
            self._add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))

    def add_fixed(self, key: int, T_world_keyframe: np.ndarray) -> None:
        """A variable held at T_world_keyframe by a tight prior (a keyframe of a saved map)."""
        pose = gtsam.Pose3(np.asarray(T_world_keyframe, dtype=float))
        self._new_values.insert(key, pose)
        self._add(gtsam.PriorFactorPose3(key, pose, gtsam.noiseModel.Isotropic.Sigma(6, self._prior_sigma)))

    def __contains__(self, key: int) -> bool:
        return self._estimate.exists(key) or self._new_values.exists(key)

    def add_odometry(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Between-factor from keyframe i to j: T_i_j = inv(T_world_i) @ T_world_j."""
        noise = gtsam.noiseModel.Gaussian.Information(np.asarray(information, dtype=float))
        self._add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(np.asarray(T_i_j, dtype=float)), noise))

    def add_loop(self, match: int, query: int, T_match_query: np.ndarray, information: np.ndarray) -> None:
        """Robust loop between-factor: measured pose of `query` in the frame of `match`."""
        gaussian = gtsam.noiseModel.Gaussian.Information(np.asarray(information, dtype=float))
        noise = gtsam.noiseModel.Robust.Create(self._kernel, gaussian)
        measured = gtsam.Pose3(np.asarray(T_match_query, dtype=float))
        self._new_factors.add(gtsam.BetweenFactorPose3(match, query, measured, noise))
        # g2o cannot store robust models: export the Gaussian part.
        self._all_factors.add(gtsam.BetweenFactorPose3(match, query, measured, gaussian))
        self._loops_since_update += 1
        self.num_loops += 1

    def _add(self, factor) -> None:
        self._new_factors.add(factor)
        self._all_factors.add(factor)

    def optimize(self) -> None:
        """One iSAM2 update with the new factors (more iterations after a loop closure)."""
        if self._new_factors.size() == 0 and self._new_values.size() == 0:
            return
        self._isam.update(self._new_factors, self._new_values)
        # Buffers must be cleared after every update or iSAM2 re-adds the same factors.
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        if self._loops_since_update:
            for _ in range(self._extra_iterations):
                self._isam.update()
            self._loops_since_update = 0
        self._estimate = self._isam.calculateEstimate()

    def pose(self, key: int) -> np.ndarray:
        """Current estimate of T_world_keyframe (the initial guess if not yet optimised)."""
        if self._estimate.exists(key):
            return self._estimate.atPose3(key).matrix()
        return self._new_values.atPose3(key).matrix()

    def poses(self) -> dict[int, np.ndarray]:
        """All current estimates, key -> (4,4)."""
        self.optimize()
        return {k: self._estimate.atPose3(k).matrix() for k in self._estimate.keys()}

    def write_g2o(self, path: Path) -> None:
        """Write factors and current estimates in g2o format (VERTEX_SE3:QUAT / EDGE_SE3:QUAT)."""
        self.optimize()
        tmp = Path(str(path) + ".tmp")
        gtsam.writeG2o(self._all_factors, self._estimate, str(tmp))
        tmp.replace(path)
