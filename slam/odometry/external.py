"""External odometry matched to a dataset's scans: a KITTI or TUM pose file, or a bag topic.

Matching is by index (pose i is scan i) or by timestamp: each scan stamp gets the SE(3)
interpolation of the two odometry samples around it (rotation along the geodesic, translation
linear). Odometry that goes backwards in time raises DataError; a step faster than the speed
limits is reported as an OdometryJump (and logged), never raised, so the caller can down-weight it.

Covariances follow GTSAM's Pose3: tangent order rotation (rad) first, then translation (m), and
right perturbation, T_true = T Exp(xi), so a covariance is the body frame's (as a BetweenFactor's
noise). A pose's covariance (a bag's, absolute) becomes the covariance of the step T_a^-1 T_b
from the previous valid scan a to each scan b (`relative_covariance`), which the pipeline
compounds along a keyframe edge (`compound_covariance`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from slam import geometry
from slam.datasets.poses_io import pose_line_numbers, read_poses
from slam.odometry.covariance import (  # noqa: F401  (part of this module's interface)
    _PSD_TOL, COV_FLOOR, adjoint, body_covariance, compound_covariance, relative_covariance, transport_covariance)
from slam.errors import ConfigError, DataError

log = logging.getLogger(__name__)

MATCHES = ("auto", "index", "timestamp")
DEFAULT_DT_S = 0.1  # scan period assumed for jump checks when no stamps are known (10 Hz LiDAR)
_STAMP_TOL_S = 1e-6  # a scan this close to an odometry sample takes it as is


@dataclass
class OdometryJump:
    """One implausible step, from the previous valid scan to `scan`."""

    scan: int  # index of the scan the jump arrives at
    translation_m: float
    rotation_deg: float
    dt_s: float | None  # from the stamps; None when the 0.1 s default was assumed
    reason: str


@dataclass
class ExternalOdometry:
    """Per-scan odometry poses T_odom_sensor (the LiDAR sensor frame in the odometry's world frame).

    poses: (N,4,4) float64, one per scan of the dataset; NaN where `valid` is False.
    valid: (N,) bool; False where no odometry covers the scan (outside its time span, or between
        samples more than max_gap_s apart).
    covariances: (N,6,6) covariances of the step from the previous valid scan to each scan (GTSAM
        order and right perturbation, see the module; zeros at the first valid scan, NaN where
        not valid), or None (pose files carry none, or the poses' covariances were unusable).
    jumps: steps between consecutive valid scans faster than the limits, in scan order.
    source: the file, or "bag:topic", for messages. association: "index" or "timestamp".
    extrinsic: the T_base_lidar applied to a bag's poses (None for pose files).
    """

    poses: np.ndarray
    valid: np.ndarray
    covariances: np.ndarray | None
    jumps: list[OdometryJump]
    source: str
    association: str
    extrinsic: np.ndarray | None = None


Convert = Callable[[np.ndarray], np.ndarray]


def load_odometry(path: str | Path, num_scans: int, scan_stamps: np.ndarray | None, *, match: str = "auto",
                  to_sensor: Convert | None = None, max_gap_s: float = 0.5, max_speed_mps: float = 40.0,
                  max_rot_deg_per_s: float = 180.0) -> ExternalOdometry:
    """Poses of a KITTI (12 columns) or TUM (t x y z qx qy qz qw) file, one per scan.

    scan_stamps: (num_scans,) scan times in s, or None. match: "index", "timestamp", or "auto"
    (timestamp when the file and the scans both have stamps and their spans overlap, else index).
    to_sensor: maps the file's (M,4,4) poses into the sensor frame (e.g. dataset.from_gt_frame),
    applied before interpolation; identity by default. Poses stay in the odometry's world frame.
    Raises DataError for a count mismatch by index, stamps that do not increase, or no overlap.
    """
    path = Path(path)
    scan_stamps = _scan_stamps(scan_stamps, num_scans)
    poses, stamps = read_poses(path)
    mode = _choose_match(path, match, len(poses), num_scans, stamps, scan_stamps)
    _check_forward(path, stamps, strict=mode == "timestamp")
    poses = _convert(to_sensor, poses)
    limits = (max_speed_mps, max_rot_deg_per_s)
    if mode == "index":
        times = scan_stamps if scan_stamps is not None else stamps
        return _result(str(path), poses, np.ones(num_scans, bool), None, times, limits, "index")
    return match_by_time(path, None, stamps, poses, None, scan_stamps, max_gap_s, limits)


def load_bag_odometry(bag_path: str | Path, topic: str, num_scans: int, scan_stamps: np.ndarray | None,
                      child_frame: str | None = None, *, to_sensor: Convert | None = None,
                      extrinsic: np.ndarray | None = None, cloud_topic: str | None = None,
                      max_gap_s: float = 0.5, max_speed_mps: float = 40.0,
                      max_rot_deg_per_s: float = 180.0) -> ExternalOdometry:
    """Poses of a bag's odometry topic (see rosbag.read_bag_odometry) matched by timestamp to the
    scans (RosbagDataset.stamps()), moved to the LiDAR: T_world_lidar = T_world_base @ T_base_lidar.

    extrinsic: T_base_lidar (4,4) (`odometry.external.extrinsic`); default the bag's /tf_static
    chain from the odometry's child frame to the clouds' frame_id (cloud_topic's, default the only
    PointCloud2 topic), the identity when they are one frame, else the identity with one warning.
    Covariances, when every message has one: the ROS pose covariance (header frame) turned to the
    body (`body_covariance`), moved to the LiDAR with Ad(T_base_lidar^-1), interpolated, then made
    the step covariances of ExternalOdometry (`step_covariances`); to_sensor does not change them.
    Raises DataError without scan times, for an unknown topic or child frame, stamps that do not
    increase, or no overlap with the scans."""
    from slam.datasets.rosbag import read_bag_odometry

    bag_path = Path(bag_path)
    scan_stamps = _scan_stamps(scan_stamps, num_scans)
    if scan_stamps is None:
        raise DataError(bag_path, f"topic {topic}: matching bag odometry needs scan times; the dataset has none")
    odo = read_bag_odometry(bag_path, topic, child_frame)
    T_base_lidar = bag_extrinsic(bag_path, odo.child_frame, extrinsic, cloud_topic)
    poses = _convert(to_sensor, odo.poses @ T_base_lidar)
    covs = None
    if odo.covariances is not None:
        covs = transport_covariance(body_covariance(odo.covariances, odo.poses), geometry.inv(T_base_lidar))
    limits = (max_speed_mps, max_rot_deg_per_s)
    out = match_by_time(bag_path, topic, odo.stamps, poses, covs, scan_stamps, max_gap_s, limits)
    out.extrinsic = T_base_lidar
    return out


def bag_extrinsic(bag_path: Path, body_frame: str | None, extrinsic: np.ndarray | None = None,
                  cloud_topic: str | None = None) -> np.ndarray:
    """T_base_lidar (4,4): `extrinsic` when given, else the /tf_static chain from body_frame (the
    odometry's child frame) to the LiDAR's frame (rosbag.read_static_tf), the identity when they
    are the same frame; the identity with one warning when nothing joins them."""
    from slam.datasets.rosbag import read_static_tf, tf_chain

    if extrinsic is not None:
        T = np.asarray(extrinsic, dtype=float)
        problem = geometry.rigid_problem(T)
        if problem:
            raise ConfigError(f"odometry extrinsic T_base_lidar {problem}")
        log.info("%s: odometry moved to the LiDAR with the extrinsic given (t = %s m)", bag_path, np.round(T[:3, 3], 3))
        return geometry.orthonormalize(T)
    lidar, edges = read_static_tf(bag_path, cloud_topic)
    chain = None if body_frame is None or lidar is None else tf_chain(edges, body_frame, lidar)
    if chain is not None:
        if len(chain[1]) > 1:
            log.info("%s: odometry moved to the LiDAR by /tf_static %s", bag_path, " -> ".join(chain[1]))
        return chain[0]
    why = ("the odometry's messages name no child frame" if body_frame is None else
           "the LiDAR's frame is unknown (several PointCloud2 topics; give the cloud topic)" if lidar is None else
           f"no /tf_static chain from {body_frame!r} to the LiDAR's {lidar!r}")
    log.warning("%s: %s and no odometry.external.extrinsic: the odometry is taken as the LiDAR's pose", bag_path, why)
    return np.eye(4)


def match_by_time(path: Path, topic: str | None, stamps: np.ndarray, poses: np.ndarray, covs: np.ndarray | None,
                  scan_stamps: np.ndarray, max_gap_s: float, limits: tuple[float, float]) -> ExternalOdometry:
    """Interpolate strictly increasing odometry samples, stamps (M,) s and poses (M,4,4) (covs
    (M,6,6) body-frame pose covariances, GTSAM order, or None) of a file or a bag topic, at the scan
    stamps; limits: (m/s, deg/s) for jumps. The result's covariances are step covariances."""
    source = str(path) if topic is None else f"{path}:{topic}"
    prefix = "" if topic is None else f"topic {topic}: "
    if not _overlaps(stamps, scan_stamps):
        raise DataError(path, prefix + f"odometry stamps {_span(stamps)} do not overlap the scan times "
                        f"{_span(scan_stamps)} (relative vs absolute times?)")
    if len(stamps) < 2:
        raise DataError(path, prefix + "matching by timestamp needs at least two odometry poses")
    idx, alpha, valid = _bracket(stamps, scan_stamps, max_gap_s)
    if not valid.any():
        raise DataError(path, prefix + f"the odometry covers none of the {len(scan_stamps)} scans (odometry "
                        f"{_span(stamps)}, scans {_span(scan_stamps)}, gaps over {max_gap_s:g} s count as none)")
    if not valid.all():
        log.warning("%s: %d of %d scans have no odometry (outside %s or in a gap > %g s)",
                    source, (~valid).sum(), len(valid), _span(stamps), max_gap_s)
    out = geometry.blend(poses[idx], poses[idx + 1], alpha)
    out[~valid] = np.nan
    problem = None if covs is None else covariance_problem(covs)
    if problem:
        log.warning("%s: ignoring the odometry's covariances (%s); keyframe edges get the pose_graph noise model",
                    source, problem)
    cov = None
    if covs is not None and not problem:
        cov = (1 - alpha)[:, None, None] * covs[idx] + alpha[:, None, None] * covs[idx + 1]
        cov = step_covariances(out, valid, cov)
    return _result(source, out, valid, cov, scan_stamps, limits, "timestamp")


# --- Covariances: GTSAM order (rotation rad, then translation m), right perturbation T Exp(xi) ---

def covariance_problem(covs: np.ndarray) -> str | None:
    """Why a stack of (6,6) pose covariances cannot be used, in words (the first bad one), or None."""
    for k, C in enumerate(np.asarray(covs, dtype=float)):
        scale = np.abs(C).max() if np.isfinite(C).all() else np.nan
        problem = ("is not finite" if not np.isfinite(scale) else "is all zeros (unknown)" if scale == 0 else
                   "is not symmetric" if np.abs(C - C.T).max() > 1e-6 * scale else
                   "is not positive semi-definite" if np.linalg.eigvalsh(C).min() < -_PSD_TOL * scale else None)
        if problem:
            return f"pose {k + 1}'s covariance {problem}"
    return None


def step_covariances(poses: np.ndarray, valid: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """(N,6,6) covariances of the step from the previous valid scan to each valid scan
    (`relative_covariance`; zeros at the first, NaN where not valid) from (N,6,6) body-frame pose
    covariances of the scans (usable ones: see covariance_problem)."""
    scans = np.flatnonzero(valid)
    out = np.full(covs.shape, np.nan)
    out[scans[0]] = 0.0
    a, b = scans[:-1], scans[1:]
    if len(b):
        out[b] = relative_covariance(poses[a], covs[a], poses[b], covs[b])
    return out


def _bracket(stamps: np.ndarray, query: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query: index i of the sample pair (i, i+1) around it, alpha in [0, 1], and validity."""
    idx = np.clip(np.searchsorted(stamps, query, side="right") - 1, 0, len(stamps) - 2)
    t0, t1 = stamps[idx], stamps[idx + 1]
    alpha = np.clip((query - t0) / (t1 - t0), 0.0, 1.0)
    inside = (query >= stamps[0] - _STAMP_TOL_S) & (query <= stamps[-1] + _STAMP_TOL_S)
    on_sample = np.minimum(np.abs(query - t0), np.abs(query - t1)) <= _STAMP_TOL_S
    return idx, alpha, inside & ((t1 - t0 <= max_gap_s) | on_sample)


def detect_jumps(poses: np.ndarray, valid: np.ndarray, times: np.ndarray | None, source: str,
                 max_speed_mps: float, max_rot_deg_per_s: float) -> list[OdometryJump]:
    """Steps between consecutive valid scans faster than the limits; dt from `times` (s) or 0.1 s a scan."""
    jumps = []
    scans = np.flatnonzero(valid)
    for a, b in zip(scans[:-1], scans[1:]):
        trans, rot = geometry.pose_error(poses[a], poses[b])
        dt = None if times is None else float(times[b] - times[a])
        span = DEFAULT_DT_S * (b - a) if dt is None else dt
        reasons = [_too_fast("step", trans, "m", span, max_speed_mps),
                   _too_fast("turn", rot, "deg", span, max_rot_deg_per_s)]
        reasons = [r for r in reasons if r]
        if reasons:
            jumps.append(OdometryJump(int(b), trans, rot, dt, ", ".join(reasons)))
            log.warning("%s: odometry jump at scan %d: %s", source, b, jumps[-1].reason)
    return jumps


def _too_fast(kind: str, amount: float, unit: str, dt: float, limit: float) -> str:
    """A reason like "step of 12.3 m in 0.1 s (123 m/s > 40 m/s)", or "" within the limit."""
    rate = amount / dt if dt > 0 else (np.inf if amount > 1e-9 else 0.0)
    if rate <= limit:
        return ""
    return f"{kind} of {amount:.3g} {unit} in {dt:.3g} s ({rate:.3g} {unit}/s > {limit:g} {unit}/s)"


def _result(source: str, poses: np.ndarray, valid: np.ndarray, cov: np.ndarray | None,
            times: np.ndarray | None, limits: tuple[float, float], association: str) -> ExternalOdometry:
    jumps = detect_jumps(poses, valid, times, source, *limits)
    return ExternalOdometry(poses, valid, cov, jumps, source, association)


def _choose_match(path: Path, match: str, n_poses: int, num_scans: int, stamps: np.ndarray | None,
                  scan_stamps: np.ndarray | None) -> str:
    if match not in MATCHES:
        raise ConfigError(f"odometry match must be one of {', '.join(MATCHES)}, got {match!r}")
    if match == "timestamp":
        if stamps is None:
            raise DataError(path, "matching by timestamp needs a TUM file (t x y z qx qy qz qw); "
                            "this one has no stamps")
        if scan_stamps is None:
            raise DataError(path, "matching by timestamp needs scan times; the dataset has none")
        return "timestamp"
    both = stamps is not None and scan_stamps is not None
    if match == "auto" and both and _overlaps(stamps, scan_stamps):
        return "timestamp"
    if n_poses != num_scans:
        raise DataError(path, f"{n_poses} poses for {num_scans} scans: matching by index needs one pose "
                        f"per scan{_why_not_time(stamps, scan_stamps)}")
    if both:
        log.warning("%s: stamps %s do not overlap the scan times %s; matching by index",
                    path, _span(stamps), _span(scan_stamps))
    return "index"


def _why_not_time(stamps: np.ndarray | None, scan_stamps: np.ndarray | None) -> str:
    if stamps is None:
        return "; give a TUM file (t x y z qx qy qz qw) to match by timestamp"
    if scan_stamps is None:
        return "; the dataset has no scan times, so the file's stamps cannot be matched either"
    return (f"; the file's stamps {_span(stamps)} do not overlap the scan times {_span(scan_stamps)}, "
            "so they cannot be matched by timestamp (relative vs absolute times?)")


def _check_forward(path: Path, stamps: np.ndarray | None, strict: bool) -> None:
    """DataError naming the line of the first stamp that goes back (or repeats, when strict)."""
    if stamps is None:
        return
    step = np.diff(stamps)
    bad = np.flatnonzero(step <= 0 if strict else step < 0)
    if bad.size:
        k = bad[0] + 1  # 0-based pose number of the offending stamp
        line = pose_line_numbers(path)[k]
        what = "not after" if strict else "before"
        raise DataError(path, f"line {line} (pose {k + 1}): stamp {stamps[k]:.9f} s is {what} the previous "
                        f"one ({stamps[k - 1]:.9f} s); odometry must move forward in time")


def _scan_stamps(scan_stamps: np.ndarray | None, num_scans: int) -> np.ndarray | None:
    if scan_stamps is None:
        return None
    scan_stamps = np.asarray(scan_stamps, dtype=np.float64).reshape(-1)
    if len(scan_stamps) != num_scans:
        raise ValueError(f"{len(scan_stamps)} scan stamps for {num_scans} scans")
    return scan_stamps


def _convert(to_sensor: Convert | None, poses: np.ndarray) -> np.ndarray:
    out = np.asarray(poses if to_sensor is None else to_sensor(poses), dtype=np.float64)
    if out.shape != poses.shape:
        raise ValueError(f"to_sensor returned shape {out.shape} for poses of shape {poses.shape}")
    return out


def _overlaps(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a.min() <= b.max() and b.min() <= a.max())


def _span(t: np.ndarray) -> str:
    return f"[{t.min():.3f}, {t.max():.3f}] s"
