"""`pse-slam evaluate`: pair two pose files (by timestamp for TUM, else by index) and score them.

Pose files are read and written by `slam.datasets.poses_io` (re-exported here).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from evo.core.sync import matching_time_indices

from slam.datasets.poses_io import read_poses, write_kitti, write_tum
from slam.errors import DataError
from slam.evaluation.trajectory import evaluate_trajectories

logger = logging.getLogger(__name__)

__all__ = ["read_poses", "associate", "evaluate_files", "write_kitti", "write_tum"]


def associate(gt_stamps: np.ndarray, est_stamps: np.ndarray,
              max_diff: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_gt, i_est) of nearest timestamps within max_diff s (evo's sync matching)."""
    i_gt, i_est = matching_time_indices(np.asarray(gt_stamps, float), np.asarray(est_stamps, float),
                                        max_diff=max_diff)
    return np.asarray(i_gt, dtype=int), np.asarray(i_est, dtype=int)


def _pair(gt_path: Path, est_path: Path, max_diff: float) -> tuple[np.ndarray, np.ndarray, str]:
    gt, gt_t = read_poses(gt_path)
    est, est_t = read_poses(est_path)
    if gt_t is not None and est_t is not None:
        i_gt, i_est = associate(gt_t, est_t, max_diff)
        if len(i_gt) < 2:
            raise DataError(est_path, f"only {len(i_gt)} timestamps match {gt_path} within {max_diff} s")
        logger.info("associated %d of %d / %d poses by timestamp", len(i_gt), len(gt), len(est))
        return gt[i_gt], est[i_est], f"by timestamp (max diff {max_diff} s)"
    if len(gt) != len(est):
        raise DataError(est_path, f"{len(est)} poses but ground truth {gt_path} has {len(gt)}; "
                                  "index-associated files need equal lengths")
    return gt, est, "by index"


def evaluate_files(gt_path: str | Path, est_path: str | Path, *, odometry_path: str | Path | None = None,
                   max_diff: float = 0.02) -> dict:
    """Metrics dict (see evaluation.evaluate_trajectories) of est_path (and odometry_path) vs gt_path.

    Two TUM files are associated by timestamp; otherwise poses are paired by index, which needs
    equal lengths. All files must be in the same sensor frame.
    """
    gt_path, est_path = Path(gt_path), Path(est_path)
    gt, est, how = _pair(gt_path, est_path, max_diff)
    odometry = None
    if odometry_path is not None:
        gt_o, odometry, _ = _pair(gt_path, Path(odometry_path), max_diff)
        if gt_o.shape != gt.shape or not np.allclose(gt_o, gt):
            raise DataError(odometry_path, f"does not associate to the same ground-truth poses as {est_path}")
    result = evaluate_trajectories(gt, est, odometry=odometry)
    result.update({"gt_file": str(gt_path), "est_file": str(est_path), "association": how,
                   "n_associated": int(len(gt)),
                   "odometry_file": None if odometry_path is None else str(odometry_path)})
    return result
