"""LiDAR odometry: KISS-ICP through its Python API, behind a small interface."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam import geometry
from slam.config import DataConfig, OdometryConfig
from slam.registry import Registry
from slam.odometry.deskew import to_mid_sweep, wants_deskew


@dataclass
class OdometryResult:
    """T_world_scan: (4,4) pose of the scan's sensor frame in the odometry world frame.

    points: (N,3) the scan in its sensor frame at mid-sweep, deskewed when timestamps were given,
        same order and length as the input (so labels stay aligned), or the rows `kept` of it.
    sigma: KISS-ICP's adaptive correspondence threshold (m), a proxy of registration uncertainty.
    covariance: (6,6) covariance of the step from the previous scan, GTSAM order (rotation rad
        first, then translation m), right perturbation (the scan's body frame): the registration's
        s^2 H^-1 (`verification.registration.registration_covariance`), not yet inflated. None where the
        odometry gives none (KISS-ICP has no Hessian; the first scan; a failed registration).
    """

    T_world_scan: np.ndarray
    points: np.ndarray
    sigma: float
    kept: np.ndarray | None = None  # when `points` is a subset of the scan: their indices in it (for labels)
    covariance: np.ndarray | None = None


def _last_motion(scans: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(last pose, motion over the last step) of primed (points, T_world_scan) scans, for the
    constant-velocity model."""
    last = scans[-1][1].copy()
    return last, (geometry.inv(scans[-2][1]) @ last if len(scans) > 1 else np.eye(4))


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
        self._deskew = data.deskew

    def register(self, points: np.ndarray, timestamps: np.ndarray | None) -> OdometryResult:
        """Register one scan ((N,3) sensor frame, optional (N,) times in [0,1] over the sweep).

        With times, the scan is deskewed with KISS-ICP's constant-velocity model to the middle of
        the sweep (KISS-ICP's own deskew refers to its end), so poses are those of the mid-sweep
        sensor, as KITTI's ground truth is.
        """
        if wants_deskew(points, timestamps, self._deskew):
            points = to_mid_sweep(points, timestamps, self._kiss.last_delta)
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
            kiss.last_pose, kiss.last_delta = _last_motion(scans)


class VgicpOdometry:
    """KISS-ICP's odometry loop with small_gicp's VGICP in place of its point-to-point ICP.

    The steps are those of `KissICP.register_frame`: range crop, constant-velocity prediction
    (and deskew, `to_mid_sweep`), KISS-ICP's adaptive threshold (the `sigma` the local map
    is given), and a local map updated with each registered scan. What differs is the
    registration: VGICP (small_gicp) against a Gaussian voxel map looks up one voxel per source
    point and its Gauss-Newton steps converge in a few iterations, where KISS-ICP's
    point-to-point ICP searches 27 voxels of up to 20 points for every source point, for many
    more iterations. Speed and drift of both: `python -m slam.bench.odometry_kinds` (docs/results.md).

    voxel_size: source downsampling and map voxel (m); map voxels not seen for `map_horizon`
    scans are dropped.
    """

    def __init__(self, data: DataConfig, odometry: OdometryConfig):
        import small_gicp
        from kiss_icp.config.parser import KISSConfig
        from kiss_icp.threshold import AdaptiveThreshold

        config = KISSConfig()
        config.data.max_range = data.max_range
        config.adaptive_threshold.initial_threshold = odometry.initial_threshold
        config.adaptive_threshold.min_motion_th = odometry.min_motion_th
        self._threshold = AdaptiveThreshold(config)
        self._voxel = odometry.voxel_size or data.max_range / 100.0
        self._map = small_gicp.GaussianVoxelMap(self._voxel)
        self._map.set_lru(horizon=odometry.map_horizon, clear_cycle=10)
        self._min_range, self._max_range = data.min_range, data.max_range
        self._threads = max(1, odometry.max_num_threads)
        self._iterations = odometry.vgicp_max_iterations
        self._num_neighbors = odometry.num_neighbors
        self._deskew = data.deskew
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)
        self.rejected = 0  # registrations not taken (`register`'s max_correction)

    def _source(self, points: np.ndarray):
        import small_gicp

        r2 = np.einsum("ij,ij->i", points, points)
        keep = (r2 > self._min_range**2) & (r2 < self._max_range**2)
        cloud, _ = small_gicp.preprocess_points(
            np.ascontiguousarray(points[keep], dtype=np.float64), downsampling_resolution=self._voxel,
            num_neighbors=self._num_neighbors, num_threads=self._threads)
        return cloud

    def register(self, points: np.ndarray, timestamps: np.ndarray | None, guess: np.ndarray | None = None,
                 max_correction: tuple[float, float] | None = None,
                 weak_ratio: float | None = None) -> OdometryResult:
        """As `KissOdometry.register`. guess: the (4,4) pose to start from (default: the
        constant-velocity prediction). max_correction: (m, deg); a registration that moves
        farther than this from the guess is not taken: the scan is placed at the guess.
        weak_ratio: the registration's translation is taken only along the directions it
        constrains well (sigma, from its covariance, under weak_ratio times the best-constrained
        direction's); along the others the scan stays at the guess (`_keep_guess_where_weak`)."""
        import small_gicp

        if guess is not None:
            self.last_delta = geometry.orthonormalize(geometry.inv(self.last_pose) @ guess)
        if wants_deskew(points, timestamps, self._deskew):
            points = to_mid_sweep(points, timestamps, self.last_delta)
        source = self._source(points)
        guess = self.last_pose @ self.last_delta
        covariance = None
        if self._map.size() == 0 or source.size() == 0:  # the first scan, or nothing in range
            new_pose = guess
        else:
            sigma = self._threshold.get_threshold()
            # KISS-ICP's gate (3 sigma), but never under a voxel: points lie up to a voxel from its mean
            gate = max(3.0 * sigma, self._voxel)
            result = small_gicp.align(self._map, source, guess, max_correspondence_distance=gate,
                                      num_threads=self._threads, max_iterations=self._iterations)
            new_pose = geometry.orthonormalize(np.asarray(result.T_target_source))
            moved, turned = geometry.pose_error(guess, new_pose)
            if max_correction is not None and (moved > max_correction[0] or turned > max_correction[1]):
                self.rejected += 1
                new_pose = guess
            else:
                covariance = step_covariance(result, new_pose)
                if weak_ratio is not None and covariance is not None:
                    new_pose = _keep_guess_where_weak(guess, new_pose, covariance, weak_ratio)
                self._threshold.update_model_deviation(geometry.inv(guess) @ new_pose)
        if source.size():
            self._map.insert(source, new_pose)
        self.last_delta = geometry.inv(self.last_pose) @ new_pose
        self.last_pose = new_pose
        return OdometryResult(new_pose.copy(), points, float(self._threshold.get_threshold()), covariance=covariance)

    def prime(self, scans: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """As `KissOdometry.prime`."""
        scans = [(points, geometry.orthonormalize(T)) for points, T in scans]
        for points, T in scans:
            source = self._source(points)
            if source.size():
                self._map.insert(source, T)
        if scans:
            self.last_pose, self.last_delta = _last_motion(scans)


def _keep_guess_where_weak(guess: np.ndarray, T: np.ndarray, covariance: np.ndarray, ratio: float) -> np.ndarray:
    """T with its translation from the guess (in the guess's frame) kept only along the eigen-
    directions of the (6,6) covariance's translation block whose sigma is under ratio times the
    smallest: along a street a sparse scan's registration is weak, and frame-to-map it slides there
    (docs/results.md section 28)."""
    values, vectors = np.linalg.eigh(0.5 * (covariance[3:, 3:] + covariance[3:, 3:].T))
    sigma = np.sqrt(np.maximum(values, 0.0))
    D = geometry.inv(guess) @ T
    t = D[:3, 3].copy()
    for i in np.flatnonzero(sigma > ratio * max(sigma.min(), 1e-12)):
        t -= (t @ vectors[:, i]) * vectors[:, i]
    D[:3, 3] = t
    return geometry.orthonormalize(guess @ D)


def step_covariance(result, T: np.ndarray) -> np.ndarray | None:
    """(6,6) covariance of a frame-to-map registration's pose T (small_gicp result: H, error,
    num_inliers), in the scan's body frame, taken as that of the step from the previous scan (the
    map holds the previous scans where they were registered); None where H is not positive definite."""
    from verification.registration import RESIDUAL_DIMS, RegistrationOutput, registration_covariance

    out = RegistrationOutput(T=T, converged=bool(result.converged), H=np.asarray(result.H),
                             num_inliers=int(result.num_inliers), error=float(result.error),
                             residual_dim=RESIDUAL_DIMS["VGICP"])
    return registration_covariance(out)


ODOMETRY_KINDS: Registry[KissOdometry | VgicpOdometry] = Registry("odometry kind", {
    "kiss-icp": "slam.odometry.kinds:KissOdometry", "vgicp": "slam.odometry.kinds:VgicpOdometry"})


def make_odometry(data: DataConfig, odometry: OdometryConfig) -> KissOdometry | VgicpOdometry:
    """The odometry `odometry.kind` names."""
    return ODOMETRY_KINDS.build(odometry.kind, data=data, odometry=odometry)
