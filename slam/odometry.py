"""LiDAR odometry: KISS-ICP through its Python API, behind a small interface."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam import geometry
from slam.config import DataConfig, OdometryConfig


@dataclass
class OdometryResult:
    """T_world_scan: (4,4) pose of the scan's sensor frame in the odometry world frame.

    points: (N,3) the scan in its sensor frame at mid-sweep, deskewed when timestamps were given,
        same order and length as the input (so labels stay aligned).
    sigma: KISS-ICP's adaptive correspondence threshold (m), a proxy of registration uncertainty.
    """

    T_world_scan: np.ndarray
    points: np.ndarray
    sigma: float


class Deskewer:
    """Motion compensation of a sweep to its middle with KISS-ICP's constant-velocity model."""

    def __init__(self, num_threads: int = 0):
        from kiss_icp.preprocess import Preprocessor

        # No range cropping: the full scan is deskewed, order preserved (labels stay aligned).
        self._pre = Preprocessor(np.inf, 0.0, True, num_threads)

    def to_mid_sweep(self, points: np.ndarray, timestamps: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """(N,3) points with sweep times (N,) in [0,1], moved as if all were taken at mid-sweep.
        delta: (4,4) sensor motion over one sweep (previous pose^-1 @ this pose). Times that do
        not vary (all one value) say nothing about the sweep: the points are returned as given
        (KISS-ICP would normalise them to NaN and abort)."""
        if len(timestamps) == 0 or not np.ptp(timestamps) > 0:
            return points
        delta = geometry.orthonormalize(delta)  # Sophus rejects drifted rotations
        at_end = self._pre.preprocess(points, timestamps, delta)  # KISS-ICP deskews to the sweep's end
        half = geometry.interpolate_poses(np.eye(4), delta, np.array([0.5]))[0]
        return geometry.transform_points(half, at_end)


class KissOdometry:
    """Frame-to-map odometry with KISS-ICP (voxel map, adaptive threshold, optional deskew)."""

    def __init__(self, data: DataConfig, odometry: OdometryConfig):
        from kiss_icp.config.parser import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig()
        config.data.max_range = data.max_range
        config.data.min_range = data.min_range
        config.data.deskew = data.deskew
        config.mapping.voxel_size = odometry.voxel_size or data.max_range / 100.0
        config.mapping.max_points_per_voxel = odometry.max_points_per_voxel
        config.adaptive_threshold.initial_threshold = odometry.initial_threshold
        config.adaptive_threshold.min_motion_th = odometry.min_motion_th
        config.registration.max_num_iterations = odometry.max_num_iterations
        config.registration.convergence_criterion = odometry.convergence_criterion
        config.registration.max_num_threads = odometry.max_num_threads
        self._kiss = KissICP(config)
        self._deskewer = Deskewer(odometry.max_num_threads)
        self._deskew = data.deskew

    def register(self, points: np.ndarray, timestamps: np.ndarray | None) -> OdometryResult:
        """Register one scan ((N,3) sensor frame, optional (N,) times in [0,1] over the sweep).

        With times, the scan is deskewed with KISS-ICP's constant-velocity model to the middle of
        the sweep (KISS-ICP's own deskew refers to its end), so poses are those of the mid-sweep
        sensor, as KITTI's ground truth is.
        """
        if timestamps is not None and self._deskew and len(timestamps) == len(points):
            points = self._deskewer.to_mid_sweep(points, timestamps, self._kiss.last_delta)
        # An empty array tells KISS-ICP "no per-point times": the scan is already deskewed.
        self._kiss.register_frame(points, np.array([]))
        sigma = float(self._kiss.adaptive_threshold.get_threshold())
        return OdometryResult(self._kiss.last_pose.copy(), points, sigma)


    def prime(self, scans: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Continue from known poses (a resumed run): the local map gets each (points (N,3)
        deskewed sensor frame, T_world_scan (4,4)) as if KISS-ICP had registered them there, and
        the constant-velocity model the motion between the last two."""
        kiss = self._kiss
        scans = [(points, geometry.orthonormalize(T)) for points, T in scans]  # Sophus aborts on drift
        for points, T in scans:
            frame = kiss.preprocessor.preprocess(points, np.array([]), np.eye(4))
            _, downsampled = kiss.voxelize(frame)
            kiss.local_map.update(downsampled, T)
        if scans:
            kiss.last_pose = scans[-1][1].copy()
            kiss.last_delta = geometry.inv(scans[-2][1]) @ scans[-1][1] if len(scans) > 1 else np.eye(4)


def azimuth_timestamps(points: np.ndarray) -> np.ndarray:
    """(N,) sweep times in [0,1] of a spinning LiDAR from each point's azimuth.

    For a head turning clockwise seen from above whose sweep starts and ends behind the sensor
    (Velodyne HDL-64E in KITTI): t = (pi - atan2(y, x)) / 2pi, so t = 0.5 straight ahead.
    """
    return (np.pi - np.arctan2(points[:, 1], points[:, 0])) / (2.0 * np.pi)
