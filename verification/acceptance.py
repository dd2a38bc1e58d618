"""Acceptance test of an aligned pair of local maps: fitness, inlier RMSE and voxel overlap."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)


@dataclass
class AcceptanceMetrics:
    """Quality of an alignment; see `Acceptance`.

    fitness: fraction of source points with a target neighbour within the inlier distance.
    rmse: RMS distance of those inliers, metres (inf when there are none).
    overlap: fraction of the aligned source's occupied voxels also occupied by the target, [0, 1].
    structure_fitness: fitness of the non-horizontal points (walls, poles) against the target's,
        nan when normals were not given. Ground matches anywhere, so a wrong loop can reach a
        fitness of 0.5-0.6 on ground alone; its structure fitness stays near 0.1.
    num_structure: min of the source and target structure point counts.
    """

    fitness: float
    rmse: float
    overlap: float
    num_source: int
    num_target: int
    structure_fitness: float = float("nan")
    num_structure: int = 0


@dataclass
class TargetIndex:
    """A target cloud prepared once for metrics against several aligned sources.

    tree: a scipy cKDTree of `points`, or a small_gicp KdTree of them (the one registration built).
    """

    points: np.ndarray
    tree: object | None
    voxels: np.ndarray
    structure_tree: cKDTree | None = None
    num_structure: int = 0
    has_normals: bool = False


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(K,) unique int64 keys of the voxels (edge `voxel` metres) occupied by (N,3) points."""
    ijk = np.floor(np.asarray(points) / voxel).astype(np.int64) + (1 << 20)  # 21 bits each, as small_gicp
    return np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2])


class Acceptance:
    """Thresholds on the metrics of an alignment.

    inlier_distance: metres, a source point is an inlier if its nearest target point is closer.
    overlap_voxel: metres, voxel edge of the overlap measure.
    min_fitness, max_rmse (metres), min_overlap: the gates.
    structure_max_normal_z: points whose unit normal has |n_z| below this count as structure.
    min_structure_fitness: gate on structure_fitness (skipped when no normals are given).
    min_points: each cloud needs at least this many points (and structure points) to be judged.
    num_threads: KD-tree query workers.
    """

    def __init__(
        self,
        *,
        inlier_distance: float,
        overlap_voxel: float,
        min_fitness: float,
        max_rmse: float,
        min_overlap: float,
        structure_max_normal_z: float,
        min_structure_fitness: float,
        min_points: int,
        num_threads: int,
    ):
        self.inlier_distance = inlier_distance
        self.overlap_voxel = overlap_voxel
        self.min_fitness = min_fitness
        self.max_rmse = max_rmse
        self.min_overlap = min_overlap
        self.structure_max_normal_z = structure_max_normal_z
        self.min_structure_fitness = min_structure_fitness
        self.min_points = min_points
        self.num_threads = num_threads

    def _structure(self, normals: np.ndarray) -> np.ndarray:
        return np.abs(np.asarray(normals)[:, 2]) < self.structure_max_normal_z

    def index_target(self, points: np.ndarray, normals: np.ndarray | None = None, tree=None) -> TargetIndex:
        """Prepare (M,3) target points (and their (M,3) unit normals, target frame) for `metrics`.

        tree: a small_gicp KdTree already built on exactly these points (reused, not rebuilt:
        its search is multi-threaded, where cKDTree's here is not)."""
        points = np.asarray(points)
        if tree is None and len(points):
            tree = cKDTree(points)
        index = TargetIndex(points, tree, voxel_keys(points, self.overlap_voxel))
        if normals is not None:
            structure = points[self._structure(normals)]
            index.num_structure, index.has_normals = len(structure), True
            index.structure_tree = cKDTree(structure) if len(structure) else None
        return index

    def _fraction_near(self, tree, points: np.ndarray) -> tuple[float, np.ndarray]:
        """Inlier fraction of (N,3) points against a tree, and each point's distance (inf beyond
        the inlier distance)."""
        if tree is None or len(points) == 0:
            return 0.0, np.full(len(points), np.inf)
        if isinstance(tree, cKDTree):
            dist, _ = tree.query(points, k=1, distance_upper_bound=self.inlier_distance, workers=self.num_threads)
        else:  # small_gicp.KdTree
            _, sq = tree.batch_nearest_neighbor_search(np.ascontiguousarray(points, dtype=np.float64),
                                                       num_threads=self.num_threads)
            sq = np.asarray(sq)
            dist = np.where(sq <= self.inlier_distance ** 2, np.sqrt(sq), np.inf)
        return float(np.isfinite(dist).mean()), dist

    def metrics(self, source_aligned: np.ndarray, target: TargetIndex | np.ndarray,
                source_normals: np.ndarray | None = None) -> AcceptanceMetrics:
        """Metrics of (N,3) source points already moved into the target frame.

        target: a `TargetIndex` (or plain (M,3) points); source_normals: (N,3) unit normals rotated
        into the target frame, enabling the structure metric.
        """
        if not isinstance(target, TargetIndex):
            target = self.index_target(target)
        n, m = len(source_aligned), len(target.points)
        if n == 0 or m == 0:
            return AcceptanceMetrics(0.0, float("inf"), 0.0, n, m)
        fitness, dist = self._fraction_near(target.tree, source_aligned)
        inliers = np.isfinite(dist)
        rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else float("inf")
        sv = voxel_keys(source_aligned, self.overlap_voxel)
        overlap = float(np.isin(sv, target.voxels, assume_unique=True).mean())
        out = AcceptanceMetrics(fitness, rmse, overlap, n, m)
        if source_normals is not None and target.has_normals:
            structure = np.asarray(source_aligned)[self._structure(source_normals)]
            out.structure_fitness, _ = self._fraction_near(target.structure_tree, structure)
            out.num_structure = min(len(structure), target.num_structure)
        return out

    def check(self, metrics: AcceptanceMetrics) -> tuple[bool, str]:
        """(accepted, reason): "accepted", or the first gate that failed with its numbers."""
        if min(metrics.num_source, metrics.num_target) < self.min_points:
            return False, f"too few points ({metrics.num_source}, {metrics.num_target} < {self.min_points})"
        if metrics.fitness < self.min_fitness:
            return False, f"fitness {metrics.fitness:.2f} < {self.min_fitness:g}"
        if metrics.rmse > self.max_rmse:
            return False, f"rmse {metrics.rmse:.3f} > {self.max_rmse:g}"
        if metrics.overlap < self.min_overlap:
            return False, f"overlap {metrics.overlap:.2f} < {self.min_overlap:g}"
        if not np.isnan(metrics.structure_fitness):
            if metrics.num_structure < self.min_points:
                return False, f"too few structure points ({metrics.num_structure} < {self.min_points})"
            if metrics.structure_fitness < self.min_structure_fitness:
                return False, f"structure fitness {metrics.structure_fitness:.2f} < {self.min_structure_fitness:g}"
        return True, "accepted"
