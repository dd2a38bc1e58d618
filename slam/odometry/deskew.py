"""Motion compensation of sweeps (deskew): per-point sweep times, from the reader or from azimuth,
and the constant-velocity move of every point to mid-sweep. The one place that decides whether a
sweep is deskewed (`wants_deskew`), for our odometry and for external poses alike."""
from __future__ import annotations

import numpy as np

from slam import geometry


def wants_deskew(points: np.ndarray, timestamps: np.ndarray | None, enabled: bool) -> bool:
    """Whether a sweep gets motion-compensated: `data.deskew` is on and it has one time per point."""
    return timestamps is not None and enabled and len(timestamps) == len(points)


def resolve_azimuth_times(config, dataset) -> bool:
    """Whether frames without per-point times get azimuth times: the SlamConfig's
    `data.azimuth_timestamps`, always / never, or auto = what the reader declares (`azimuth_times`)."""
    mode = config.data.azimuth_timestamps
    return mode == "always" or (mode == "auto" and bool(getattr(dataset, "azimuth_times", False)))


def sweep_times(frame, azimuth_times: bool) -> np.ndarray | None:
    """A reader's Frame's per-point sweep times, else with `azimuth_times` times derived from azimuth."""
    if frame.timestamps is None and azimuth_times:
        return azimuth_timestamps(frame.points)
    return frame.timestamps


def azimuth_timestamps(points: np.ndarray) -> np.ndarray:
    """(N,) sweep times in [0,1] of a spinning LiDAR from each point's azimuth.

    For a head turning clockwise seen from above whose sweep starts and ends behind the sensor
    (Velodyne HDL-64E in KITTI): t = (pi - atan2(y, x)) / 2pi, so t = 0.5 straight ahead.
    """
    return (np.pi - np.arctan2(points[:, 1], points[:, 0])) / (2.0 * np.pi)


def to_mid_sweep(points: np.ndarray, timestamps: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Motion compensation of a sweep to its middle with KISS-ICP's constant-velocity model:
    (N,3) points with sweep times (N,) in [0,1], moved as if all were taken at mid-sweep.
    delta: (4,4) sensor motion over one sweep (previous pose^-1 @ this pose). Times that do
    not vary (all one value) say nothing about the sweep: the points are returned as given.

    KISS-ICP's `Preprocessor` moves every point by exp((t - 1) log(delta)) (times normalised to
    [0, 1]), one Sophus exponential per point; the same map in closed form over numpy columns
    (`geometry.exp_points`: one vectorised pass, not an exponential per point) and agrees
    with it to 1e-9 m (tests/test_odometry.py::test_deskew_is_kiss_icps)."""
    if len(timestamps) == 0 or not np.ptp(timestamps) > 0:
        return points
    t = np.asarray(timestamps, dtype=np.float64).ravel()
    t = (t - t.min()) / np.ptp(t)
    delta = geometry.orthonormalize(delta)
    omega, v = geometry.se3_log(delta)
    half = geometry.interpolate_poses(np.eye(4), delta, np.array([0.5]))[0]
    # to the sweep's end as KISS-ICP, then half the motion back to mid-sweep
    return geometry.exp_points(np.asarray(points, dtype=np.float64), t - 1.0, omega, v, then=half)
