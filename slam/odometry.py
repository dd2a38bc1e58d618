"""LiDAR odometry: KISS-ICP through its Python API, behind a small interface."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.config import DataConfig, OdometryConfig


@dataclass
class OdometryResult:
    """T_world_scan: (4,4) pose of the scan's sensor frame in the odometry world frame.

    points: (N,3) the scan in its sensor frame, deskewed when timestamps were given, same order
        and length as the input (so labels stay aligned).
    sigma: KISS-ICP's adaptive correspondence threshold (m), a proxy of registration uncertainty.
    """

    T_world_scan: np.ndarray
    points: np.ndarray
    sigma: float


class KissOdometry:
    """Frame-to-map odometry with KISS-ICP (voxel map, adaptive threshold, optional deskew)."""

    def __init__(self, data: DataConfig, odometry: OdometryConfig):
        from kiss_icp.config.parser import KISSConfig
        from kiss_icp.kiss_icp import KissICP
        from kiss_icp.preprocess import Preprocessor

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
        # A second preprocessor without range cropping deskews the full scan, order preserved.
        self._deskewer = Preprocessor(np.inf, 0.0, data.deskew, odometry.max_num_threads)
        self._deskew = data.deskew

    def register(self, points: np.ndarray, timestamps: np.ndarray | None) -> OdometryResult:
        """Register one scan ((N,3) sensor frame, optional (N,) times in [0,1])."""
        delta = self._kiss.last_delta
        # An empty array tells KISS-ICP "no per-point times": it then skips deskewing.
        stamps = timestamps if (timestamps is not None and self._deskew) else np.array([])
        self._kiss.register_frame(points, stamps)
        sigma = float(self._kiss.adaptive_threshold.get_threshold())
        deskewed = points if stamps.size == 0 else self._deskewer.preprocess(points, stamps, delta)
        return OdometryResult(self._kiss.last_pose.copy(), deskewed, sigma)
