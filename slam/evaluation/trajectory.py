"""Trajectory metrics: pure maths on (N,4,4) pose arrays, no file I/O.

Trajectory metrics are built on evo (ATE, RPE); the KITTI devkit's segment error is reimplemented
here in numpy. All poses are T_world_sensor in metres; gt and est must be in the same sensor frame
(e.g. both the KITTI left camera) and index-associated (row i of gt matches row i of est).
"""
from __future__ import annotations

import copy
import logging
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
from evo.core import metrics
from evo.core.geometry import GeometryException
from evo.core.trajectory import PosePath3D

from slam import geometry
from slam.errors import SlamError

logger = logging.getLogger(__name__)

__all__ = ["ErrorStats", "TrajectoryError", "KittiError", "ate", "rpe", "kitti_relative_error",
           "evaluate_trajectories", "PROTOCOL"]

KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
PROTOCOL = (
    "ATE: RMSE of translation after SE(3) Umeyama alignment of est to gt (no scale), sensor frame, m; "
    "RPE: RMSE over consecutive frame pairs (delta 1 frame) of the relative-pose error, translation m "
    "and rotation deg; RPE 100 m: same over consecutive ~100 m gt-path segments; "
    "KITTI: devkit protocol, segments of 100..800 m of gt path starting every 10 frames, "
    "mean translational error in % and rotational error in deg/100 m; "
    "before = odometry, after = optimised, each aligned to gt the same way."
)


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of one error series (unit: 'm' or 'deg')."""

    rmse: float
    mean: float
    median: float
    max: float
    count: int
    unit: str

    @classmethod
    def of(cls, errors: np.ndarray, unit: str) -> "ErrorStats":
        e = np.asarray(errors, dtype=float)
        return cls(float(np.sqrt(np.mean(e**2))), float(np.mean(e)), float(np.median(e)),
                   float(np.max(e)), int(e.size), unit)


@dataclass(frozen=True)
class TrajectoryError:
    """Translational (m) and rotational (deg) error statistics of one metric, with its protocol."""

    trans: ErrorStats
    rot: ErrorStats
    protocol: str


@dataclass(frozen=True)
class KittiError:
    """KITTI devkit relative error averaged over all segments, plus the per-length breakdown."""

    t_err_pct: float
    r_err_deg_per_100m: float
    n_segments: int
    per_length: dict[float, tuple[float, float]]  # length m -> (t_err %, r_err deg/100 m)


def _check(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = np.asarray(gt, dtype=float), np.asarray(est, dtype=float)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or est.shape != gt.shape:
        raise SlamError(f"need two (N,4,4) pose arrays of equal length, got {gt.shape} and {est.shape}")
    if len(gt) < 2:
        raise SlamError(f"need at least 2 poses, got {len(gt)}")
    if not (np.isfinite(gt).all() and np.isfinite(est).all()):
        raise SlamError("poses contain NaN or inf")
    return _orthonormalise(gt), _orthonormalise(est)


def _orthonormalise(poses: np.ndarray) -> np.ndarray:
    """Copy with each rotation projected onto SO(3): text files round R, and evo rejects that."""
    out = geometry.orthonormalize(poses)
    deviation = np.abs(out[:, :3, :3] - poses[:, :3, :3]).max()
    if deviation > 1e-3:
        logger.warning("rotations deviate from SO(3) by up to %.3g; projected", deviation)
    return out


def _path(poses: np.ndarray) -> PosePath3D:
    return PosePath3D(poses_se3=list(poses))


def ate(gt: np.ndarray, est: np.ndarray) -> TrajectoryError:
    """Absolute trajectory error of est (N,4,4) against gt (N,4,4) after SE(3) alignment, no scale.

    trans: position error in m; rot: orientation error in deg (after the same alignment).
    Neither input is modified (evo aligns in place, so a copy is aligned).
    """
    gt, est = _check(gt, est)
    ref, aligned = _path(gt), copy.deepcopy(_path(est))
    protocol = "SE(3)-aligned (no scale) absolute pose error"
    try:
        aligned.align(ref, correct_scale=False)
    except GeometryException:  # collinear positions leave the roll about the line undetermined
        logger.warning("degenerate (collinear) trajectory: ATE aligns the first poses instead of Umeyama")
        aligned = copy.deepcopy(_path(est))
        aligned.align_origin(ref)
        protocol = "first-pose-aligned absolute pose error (collinear trajectory, Umeyama degenerate)"
    out = []
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        ape = metrics.APE(relation)
        ape.process_data((ref, aligned))
        out.append(ape.error)
    return TrajectoryError(ErrorStats.of(out[0], "m"), ErrorStats.of(out[1], "deg"), protocol)


def rpe(gt: np.ndarray, est: np.ndarray, delta: float = 1,
        unit: Literal["frames", "metres"] = "frames") -> TrajectoryError:
    """Relative pose error over pairs delta frames (or delta metres of gt path) apart.

    Consecutive, non-overlapping pairs chosen on gt, as evo's `rpe`. trans in m, rot in deg.
    Invariant to a global transform of est, so no alignment is needed. Raises SlamError when the
    trajectory is too short for one pair.
    """
    gt, est = _check(gt, est)
    evo_unit = {"frames": metrics.Unit.frames, "metres": metrics.Unit.meters}[unit]
    ref, traj = _path(gt), _path(est)
    out = []
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        m = metrics.RPE(relation, delta=delta, delta_unit=evo_unit, pairs_from_reference=True)
        try:
            m.process_data((ref, traj))
        except Exception as exc:  # evo's FilterException: no pair of that length
            raise SlamError(f"RPE with delta {delta} {unit}: {exc}") from exc
        out.append(m.error)
    return TrajectoryError(ErrorStats.of(out[0], "m"), ErrorStats.of(out[1], "deg"),
                           f"RPE, consecutive pairs, delta {delta:g} {unit}")


def _rotation_angles(R: np.ndarray) -> np.ndarray:
    """Angles in rad of a (K,3,3) stack of rotations (devkit formula)."""
    return np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))


def kitti_relative_error(gt: np.ndarray, est: np.ndarray, step: int = 10,
                         lengths: Sequence[float] = KITTI_LENGTHS_M) -> KittiError | None:
    """KITTI odometry devkit error: segments of each length (m of gt path) starting every `step` frames.

    A segment ends at the first frame whose gt path distance exceeds the start's by the length.
    t_err = |translation of inv(dEst) @ dGt| / length, r_err = angle / length, averaged over all
    segments; returned as % and deg/100 m. None when no segment fits (gt path < 100 m).
    """
    gt, est = _check(gt, est)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    firsts = np.arange(0, len(gt), step)
    t_all, r_all, per_length = [], [], {}
    for length in lengths:
        lasts = np.searchsorted(dist, dist[firsts] + length, side="right")
        ok = lasts < len(gt)
        if not ok.any():
            continue
        f, last = firsts[ok], lasts[ok]
        d_gt = geometry.inv(gt[f]) @ gt[last]
        d_est = geometry.inv(est[f]) @ est[last]
        err = geometry.inv(d_est) @ d_gt
        t_err = np.linalg.norm(err[:, :3, 3], axis=1) / length
        r_err = _rotation_angles(err[:, :3, :3]) / length
        t_all.append(t_err)
        r_all.append(r_err)
        per_length[float(length)] = (float(100 * t_err.mean()), float(np.degrees(r_err.mean()) * 100))
    if not t_all:
        return None
    t, r = np.concatenate(t_all), np.concatenate(r_all)
    return KittiError(float(100 * t.mean()), float(np.degrees(r.mean()) * 100), int(t.size), per_length)


def _trajectory_metrics(gt: np.ndarray, est: np.ndarray) -> dict:
    a, r = ate(gt, est), rpe(gt, est)
    out = {"ate_rmse_m": a.trans.rmse, "ate_mean_m": a.trans.mean, "ate_median_m": a.trans.median,
           "ate_max_m": a.trans.max, "ate_rot_rmse_deg": a.rot.rmse,
           "rpe_trans_m": r.trans.rmse, "rpe_rot_deg": r.rot.rmse,
           "rpe_100m_trans_m": None, "rpe_100m_rot_deg": None}
    try:
        r100 = rpe(gt, est, delta=100.0, unit="metres")
        out["rpe_100m_trans_m"], out["rpe_100m_rot_deg"] = r100.trans.rmse, r100.rot.rmse
    except SlamError:
        logger.info("trajectory shorter than 100 m: no RPE over 100 m")
    k = kitti_relative_error(gt, est)
    out["kitti_t_err_pct"] = None if k is None else k.t_err_pct
    out["kitti_r_err_deg_per_100m"] = None if k is None else k.r_err_deg_per_100m
    out["kitti_segments"] = 0 if k is None else k.n_segments
    return out


def evaluate_trajectories(gt: np.ndarray, est: np.ndarray, *, odometry: np.ndarray | None = None) -> dict:
    """JSON-ready metrics of est ("after") and, when given, odometry ("before") against gt.

    All three are (N,4,4) T_world_sensor, index-associated, same frame. Values are floats or None
    where a metric does not apply (e.g. KITTI error on a path shorter than 100 m).
    """
    gt, est = _check(gt, est)
    path_len = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    result = {"protocol": PROTOCOL, "n_poses": int(len(gt)), "gt_path_length_m": path_len,
              "after": _trajectory_metrics(gt, est), "before": None}
    if odometry is not None:
        result["before"] = _trajectory_metrics(*_check(gt, odometry))
    return result
