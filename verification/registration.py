"""ICP registration of two local maps with small_gicp.

small_gicp linearises with a right perturbation T * exp([omega, v]) (rotation first: its factors'
Jacobians are [R skew(p), -R]), which is GTSAM's Pose3 tangent order and retraction, so the 6x6
Hessian it returns is already an information matrix in GTSAM order, up to scale: small_gicp's
GICP weights are unit-free (each point's covariance is normalised to eigenvalues 1e-3, 1, 1), so
the estimate's covariance in metres and radians is s^2 H^-1, s^2 the residual variance in those
weights (see `RegistrationOutput.error`, `registration_covariance`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from slam.geometry import transform_points

logger = logging.getLogger(__name__)

REGISTRATION_TYPES = ("ICP", "PLANE_ICP", "GICP")
# Residual components one correspondence carries into the estimate: point-to-point a 3-vector,
# point-to-plane the distance along the normal; GICP's too, as small_gicp normalises each point's
# covariance to eigenvalues (1e-3, 1, 1): the normal distance weighs 1000 times either in-plane one.
# VGICP's likewise (its voxels average those normalised covariances; the odometry's registration).
RESIDUAL_DIMS = {"ICP": 3, "PLANE_ICP": 1, "GICP": 1, "VGICP": 1}


@dataclass
class RegistrationOutput:
    """Result of aligning source (query) onto target (match).

    T: (4,4) pose of the source frame in the target frame (T_target_source = T_match_query).
    converged: small_gicp's convergence flag of the final stage.
    H: (6,6) Gauss-Newton Hessian at T, rotation first then translation (GTSAM order), unscaled.
    num_inliers: correspondences within the final max correspondence distance.
    error: final sum of squared (Mahalanobis for GICP) residuals / 2, with the weights H was built
        with (so 2 error / (residual_dim num_inliers - 6) is the residual variance in those units).
    residual_dim: components of one correspondence's residual in the final stage (RESIDUAL_DIMS).
    """

    T: np.ndarray
    converged: bool
    H: np.ndarray
    num_inliers: int
    error: float
    residual_dim: int = 3


@dataclass
class PreparedCloud:
    """A downsampled cloud with covariances and KD-tree, ready for small_gicp."""

    cloud: object
    tree: object
    coarse: PreparedCloud | None = None  # the same map downsampled for the coarse stages, made when first needed
    index: object | None = None  # its acceptance.TargetIndex as a match map, made when first needed

    @property
    def points(self) -> np.ndarray:
        """(N,3) downsampled points, metres."""
        return np.asarray(self.cloud.points())[:, :3]

    @property
    def normals(self) -> np.ndarray:
        """(N,3) unit normals of the downsampled points, in the cloud's frame."""
        return np.asarray(self.cloud.normals())[:, :3]

    def __len__(self) -> int:
        return int(self.cloud.size())


class Registration:
    """Coarse-to-fine ICP with small_gicp.

    voxel_size: downsampling resolution, metres.
    max_correspondence_distance: final-stage correspondence gate, metres.
    coarse_correspondence_distances: gates of earlier stages, metres, largest first (() for one
        stage); a wider gate first lets guesses a few metres or one descriptor sector off converge.
    registration_type: "GICP", "PLANE_ICP" or "ICP" for the final stage (its Hessian is returned).
    coarse_registration_type: the same for the coarse stages; point-to-plane has the wider basin
        (all of 30 synthetic 1-2 m / 8-20 deg offsets converge, against 18 for GICP).
    coarse_voxel_size: the coarse stages align the maps downsampled to this (m), a few times
        fewer points than `voxel_size`'s (their gates are metres wide); None: the same clouds.
    num_neighbors: neighbours for covariance / normal estimation.
    max_iterations: per stage. num_threads: small_gicp threads.
    coarse_min_inlier_fraction: skip a guess from which fewer source points than this fraction lie
        within the first stage's gate of the target (the maps do not overlap there: ICP could only
        fail, slowly); the output then has converged False and no inliers.
    fine_first_fraction: `fine_ready` is true when at least this fraction of the source lies
        within the final gate of the target at the guess (0: never); the verifier then tries the
        final stage alone first, for a guess carried over from an accepted loop (see
        `initial_guess.chain_guess`): that guess is centimetres off, the coarse stages add nothing.
    """

    def __init__(
        self,
        *,
        voxel_size: float,
        max_correspondence_distance: float,
        coarse_correspondence_distances: tuple[float, ...],
        registration_type: str,
        coarse_registration_type: str,
        coarse_voxel_size: float | None,
        num_threads: int,
        coarse_min_inlier_fraction: float,
        fine_first_fraction: float,
        num_neighbors: int = 20,
        max_iterations: int = 30,
    ):
        for kind in (registration_type, coarse_registration_type):
            if kind not in REGISTRATION_TYPES:
                from slam.errors import ConfigError

                raise ConfigError(f"registration type {kind!r} not in {REGISTRATION_TYPES}")
        self.voxel_size = voxel_size
        self.max_correspondence_distance = max_correspondence_distance
        self.coarse_correspondence_distances = tuple(coarse_correspondence_distances)
        self.registration_type = registration_type
        self.coarse_registration_type = coarse_registration_type
        self.coarse_voxel_size = coarse_voxel_size
        self.num_neighbors = num_neighbors
        self.max_iterations = max_iterations
        self.num_threads = num_threads
        self.coarse_min_inlier_fraction = coarse_min_inlier_fraction
        self.fine_first_fraction = fine_first_fraction

    def prepare(self, points: np.ndarray, voxel_size: float | None = None) -> PreparedCloud:
        """Downsample (N,3) points (metres) to `voxel_size` (default the GICP input's) and
        estimate covariances; build the KD-tree."""
        import small_gicp

        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64)[:, :3])
        cloud, tree = small_gicp.preprocess_points(
            pts, downsampling_resolution=voxel_size or self.voxel_size, num_neighbors=self.num_neighbors,
            num_threads=self.num_threads,
        )
        return PreparedCloud(cloud=cloud, tree=tree)

    def coarse(self, prepared: PreparedCloud) -> PreparedCloud:
        """The cloud the coarse stages use: `prepared` downsampled to coarse_voxel_size (kept on it)."""
        if self.coarse_voxel_size is None or self.coarse_voxel_size <= self.voxel_size:
            return prepared
        if prepared.coarse is None:
            prepared.coarse = self.prepare(prepared.points, self.coarse_voxel_size)
        return prepared.coarse

    def fine_ready(self, source: PreparedCloud, target: PreparedCloud, T: np.ndarray) -> bool:
        """Whether the guess T already puts `fine_first_fraction` of the source within the final gate."""
        return (self.fine_first_fraction > 0 and bool(self.coarse_correspondence_distances)
                and self.near_fraction(source, target, T, gate=self.max_correspondence_distance)
                >= self.fine_first_fraction)

    def align_prepared(self, source: PreparedCloud, target: PreparedCloud, T_init: np.ndarray,
                       coarse: bool = True, max_iterations: int | None = None) -> RegistrationOutput:
        """Align a prepared source onto a prepared target from T_init (T_target_source guess);
        coarse=False runs the final stage alone; max_iterations per stage (None: the configured)."""
        import small_gicp

        T = np.asarray(T_init, dtype=np.float64)
        near = self.near_fraction(source, target, T)
        if near < self.coarse_min_inlier_fraction:
            logger.debug("registration: %.0f%% of the source within %.1f m of the target, no overlap", 100 * near,
                         self.first_gate)
            return RegistrationOutput(T=T.copy(), converged=False, H=np.zeros((6, 6)), num_inliers=0, error=float("inf"),
                                      residual_dim=RESIDUAL_DIMS[self.registration_type])
        result = None
        gates = self.coarse_correspondence_distances if coarse else ()
        clouds = (self.coarse(source), self.coarse(target)) if gates else None
        stages = [(gate, self.coarse_registration_type, clouds) for gate in gates]
        for gate, kind, (src, tgt) in (*stages, (self.max_correspondence_distance, self.registration_type,
                                                 (source, target))):
            result = small_gicp.align(
                tgt.cloud, src.cloud, tgt.tree, init_T_target_source=T,
                registration_type=kind, max_correspondence_distance=gate,
                num_threads=self.num_threads, max_iterations=max_iterations or self.max_iterations,
            )
            T = np.asarray(result.T_target_source)
        logger.debug("registration: %d inliers, error %.3g, converged %s", result.num_inliers, result.error, result.converged)
        return RegistrationOutput(
            T=T.copy(), converged=bool(result.converged), H=np.asarray(result.H).copy(),
            num_inliers=int(result.num_inliers), error=float(result.error),
            residual_dim=RESIDUAL_DIMS[self.registration_type],
        )

    @property
    def first_gate(self) -> float:
        """Correspondence gate (m) of the first stage."""
        return (self.coarse_correspondence_distances or (self.max_correspondence_distance,))[0]

    def near_fraction(self, source: PreparedCloud, target: PreparedCloud, T: np.ndarray, samples: int = 2000,
                      gate: float | None = None) -> float:
        """Fraction of (a strided subset of) source points within `gate` (default: the first
        stage's) of the target at T."""
        pts = source.points[:: max(1, len(source) // samples)]
        if len(pts) == 0 or len(target) == 0:
            return 0.0
        _, sq = target.tree.batch_nearest_neighbor_search(transform_points(T, pts), num_threads=self.num_threads)
        return float(np.mean(np.asarray(sq) <= (gate or self.first_gate) ** 2))

    def align(self, source_points: np.ndarray, target_points: np.ndarray, T_init: np.ndarray) -> RegistrationOutput:
        """Pose of the source (query) cloud in the target (match) frame; (N,3) and (M,3) points in metres."""
        return self.align_prepared(self.prepare(source_points), self.prepare(target_points), T_init)


def registration_covariance(out: RegistrationOutput) -> np.ndarray | None:
    """(6,6) covariance of a registration's pose, rotation (rad) first then translation (m), were
    its residuals independent: s^2 H^-1, with s^2 = 2 error / (residual_dim num_inliers - 6) the
    variance of one residual component in the weights the Hessian H was built with (least squares'
    unbiased estimate). Metric whatever the weights' scale: scaling them scales s^2 and H alike.
    None where H is not positive definite (or not finite) or there are too few inliers."""
    H = 0.5 * (np.asarray(out.H, dtype=float) + np.asarray(out.H, dtype=float).T)
    dof = out.residual_dim * out.num_inliers - 6
    if dof <= 0 or not np.isfinite(out.error) or not np.isfinite(H).all():
        return None
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return None
    L_inv = np.linalg.inv(L)
    return (2.0 * out.error / dof) * (L_inv.T @ L_inv)
