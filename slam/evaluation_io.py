"""Pose files for `pse-slam evaluate`: read and write KITTI / TUM trajectories, associate, evaluate.

KITTI: 12 numbers a line, the row-major 3x4 [R|t] of T_world_sensor. TUM: `timestamp x y z qx qy qz
qw` (seconds, metres, unit quaternion scalar last). The format is detected by the column count.
Blank lines and lines starting with '#' are skipped.
"""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np
from evo.core.sync import matching_time_indices
from scipy.spatial.transform import Rotation

from slam import geometry
from slam.errors import DataError
from slam.evaluation import evaluate_trajectories

logger = logging.getLogger(__name__)

__all__ = ["read_poses", "associate", "evaluate_files", "write_kitti", "write_tum"]

KITTI_COLUMNS, TUM_COLUMNS = 12, 8


def _parse_rows(path: Path) -> np.ndarray:
    """(N,C) float rows of a whitespace-separated file; DataError naming the line on bad content."""
    if not path.is_file():
        raise DataError(path, "file not found")
    rows: list[list[float]] = []
    ncols = None
    with path.open() as f:
        for lineno, line in enumerate(f, start=1):
            fields = line.replace(",", " ").split()
            if not fields or fields[0].startswith("#"):
                continue
            if ncols is None:
                if len(fields) not in (KITTI_COLUMNS, TUM_COLUMNS):
                    raise DataError(path, f"line {lineno}: {len(fields)} columns, expected "
                                          f"{KITTI_COLUMNS} (KITTI) or {TUM_COLUMNS} (TUM)")
                ncols = len(fields)
            elif len(fields) != ncols:
                raise DataError(path, f"line {lineno}: {len(fields)} columns, expected {ncols} "
                                      "like the first pose line")
            try:
                values = [float(x) for x in fields]
            except ValueError:
                raise DataError(path, f"line {lineno}: non-numeric value in {line.strip()!r}") from None
            if not np.all(np.isfinite(values)):
                raise DataError(path, f"line {lineno}: NaN or inf value")
            rows.append(values)
    if not rows:
        raise DataError(path, "no poses (empty file)")
    return np.asarray(rows, dtype=float)


def read_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Poses (N,4,4) T_world_sensor and timestamps (N,) in s (None for KITTI) from a pose file."""
    path = Path(path)
    rows = _parse_rows(path)
    if rows.shape[1] == KITTI_COLUMNS:
        logger.debug("%s: %d KITTI poses", path, len(rows))
        return geometry.from_kitti_rows(rows), None
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    bad = np.flatnonzero(norms < 1e-6)
    if bad.size:
        raise DataError(path, f"pose {bad[0] + 1}: zero quaternion")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8] / norms[:, None]).as_matrix()
    logger.debug("%s: %d TUM poses", path, len(rows))
    return poses, rows[:, 0].copy()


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


def _atomic_write(path: Path, rows: np.ndarray, fmt: str) -> None:
    """Write rows to path through a temporary file in the same folder, then os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            np.savetxt(f, rows, fmt=fmt)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    """Write (N,4,4) poses as KITTI rows (12 numbers a line)."""
    _atomic_write(Path(path), geometry.to_kitti_rows(np.asarray(poses, dtype=float)), "%.9e")


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write (N,) timestamps in s and (N,4,4) poses as TUM lines `t x y z qx qy qz qw`."""
    poses = np.asarray(poses, dtype=float)
    stamps = np.asarray(stamps, dtype=float).reshape(-1)
    if len(stamps) != len(poses):
        raise DataError(path, f"{len(stamps)} timestamps for {len(poses)} poses")
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # scalar last
    rows = np.column_stack([stamps, poses[:, :3, 3], quat])
    _atomic_write(Path(path), rows, "%.9f")
