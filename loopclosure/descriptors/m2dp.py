"""M2DP (He, Wang & Zhang, IROS 2016): multiview 2D projections of a place, compressed by SVD.

The cloud is centred on its mean and turned into its PCA frame (x, y = first and second principal
axes), then projected onto num_azimuths x num_elevations planes. The plane normals have azimuth in
linspace(-pi/2, pi/2, num_azimuths) and elevation in linspace(0, pi/2, num_elevations), as in the
authors' reference code. Each projection is binned into a polar grid of num_rings x num_sectors: ring
k covers radii [(k/l)^2, ((k+1)/l)^2) * r_max (r_max: the farthest point from the centroid), sector
j covers angles -pi + [j, j+1) * 2*pi/t from the plane's x-axis (the projected PCA x-axis). The counts
form a (planes, rings*sectors) matrix A, row = plane (azimuth-major), column = ring * t + sector; the
descriptor is [u1, v1], its first left and right singular vectors.

Departures from the reference code, each to make the result a function of the geometry alone:
- PCA axis signs are fixed (third moment along x and y positive, z = x cross y); the reference
  keeps whatever sign its PCA returns.
- The in-plane axes are unit vectors (the reference leaves the projected x-axis unnormalised), and
  the projected PCA y-axis stands in where the normal is the x-axis.
- The sign of [u1, v1] is chosen so its sum is positive (A >= 0, so u1, v1 share one sign).
A yaw turn of the sensor (indeed any rigid motion) leaves the PCA-frame cloud unchanged, unless two
principal variances are nearly equal, where the axes are ill-defined: the method's known weak spot.

`describe` output: vector = key = [u1, v1] / sqrt(2) as (planes + rings*sectors,) float32, unit
norm (all zeros for an empty map); extra None.
"""
from __future__ import annotations

import logging

import numpy as np

from loopclosure.types import Description
from loopclosure.types import LocalMap

logger = logging.getLogger(__name__)

_BLOCK_POINTS = 1024  # points binned per pass


def pca_frame(centred: np.ndarray) -> np.ndarray:
    """(3,3) right-handed rotation whose columns are the principal axes of (N,3) centred points.

    Columns by decreasing variance; x and y point where the third moment is positive.
    """
    _, vecs = np.linalg.eigh(centred.T @ centred)
    axes = vecs[:, ::-1]
    proj = centred @ axes[:, :2]
    skew = np.einsum("ij,ij,ij->j", proj, proj, proj)  # third moments; ** 3 is a slow pow()
    axes[:, :2] *= np.where(skew < 0, -1.0, 1.0)
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return axes


class M2dp:
    """M2DP descriptor; distance is the Euclidean distance between vectors.

    num_azimuths, num_elevations: projection planes (p, q in the paper). num_rings, num_sectors: the
    polar grid on each plane (l, t). min_points: fewer finite points give an all-zero description.
    """

    name = "m2dp"

    def __init__(
        self,
        num_azimuths: int = 4,
        num_elevations: int = 16,
        num_rings: int = 8,
        num_sectors: int = 16,
        min_points: int = 100,
    ):
        if min(num_azimuths, num_elevations, num_rings, num_sectors) < 1 or min_points < 3:
            from slam.errors import ConfigError

            raise ConfigError(f"m2dp: bad sizes azimuths={num_azimuths} elevations={num_elevations} "
                              f"rings={num_rings} sectors={num_sectors} min_points={min_points}")
        self.num_rings = num_rings
        self.num_sectors = num_sectors
        self.min_points = min_points
        px, py = self.plane_axes(num_azimuths, num_elevations)
        self.plane_x, self.plane_y = px.astype(np.float32), py.astype(np.float32)
        self._plane_offsets = np.arange(self.num_planes, dtype=np.int32) * (num_rings * num_sectors)

    @property
    def num_planes(self) -> int:
        return self.plane_x.shape[1]

    @property
    def size(self) -> int:
        """Length of `vector`."""
        return self.num_planes + self.num_rings * self.num_sectors

    @staticmethod
    def plane_axes(num_azimuths: int, num_elevations: int) -> tuple[np.ndarray, np.ndarray]:
        """(3, planes) unit in-plane x and y axes, azimuth-major order, in the PCA frame."""
        az, el = np.meshgrid(np.linspace(-np.pi / 2, np.pi / 2, num_azimuths),
                             np.linspace(0.0, np.pi / 2, num_elevations), indexing="ij")
        az, el = az.ravel(), el.ravel()
        normal = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        px = np.eye(3)[:, :1] - normal[0] * normal  # x-axis minus its normal component
        py_fallback = np.eye(3)[:, 1:2] - normal[1] * normal
        norm = np.linalg.norm(px, axis=0)
        px = np.where(norm > 1e-6, px, py_fallback)
        px /= np.linalg.norm(px, axis=0)
        py = np.cross(normal, px, axis=0)
        return px, py

    def signature_matrix(self, points: np.ndarray) -> np.ndarray | None:
        """(planes, rings*sectors) point counts of (N,3) points, or None if too few are finite."""
        pts = np.asarray(points, dtype=np.float64)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) < self.min_points:
            logger.debug("m2dp: %d finite points < %d, empty description", len(pts), self.min_points)
            return None
        centred = pts - pts.mean(axis=0)
        local = centred @ pca_frame(centred)
        max_r2 = float(np.max(np.einsum("ij,ij->i", local, local)))
        if max_r2 <= 0.0:
            return None
        local = (local / np.sqrt(max_r2)).astype(np.float32)  # radii in [0, 1]
        # one matrix product each: many small BLAS calls stall when a BLAS thread shares a busy core
        x, y = local @ self.plane_x, local @ self.plane_y
        # blocks of points keep the (block, planes) temporaries in cache, where one pass would not
        counts = np.zeros(self.num_planes * self.num_rings * self.num_sectors, dtype=np.int64)
        for start in range(0, len(local), _BLOCK_POINTS):
            block = slice(start, start + _BLOCK_POINTS)
            counts += self._count_block(x[block], y[block])
        return counts.reshape(self.num_planes, -1).astype(np.float64)

    def _count_block(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat (planes*rings*sectors,) counts of (B, planes) in-plane coordinates, radius <= 1.

        Overwrites x and y.
        """
        sector = np.arctan2(y, x)
        sector += np.float32(np.pi)
        sector *= np.float32(self.num_sectors / (2 * np.pi))
        np.minimum(sector, self.num_sectors - 1, out=sector)
        # quadratic ring radii: ring = floor(l * sqrt(r)) = floor(l * (r^2)^(1/4)), r in [0, 1]
        ring = x
        ring *= x
        y *= y
        ring += y
        np.sqrt(ring, out=ring)
        np.sqrt(ring, out=ring)
        ring *= self.num_rings
        np.minimum(ring, self.num_rings - 1, out=ring)
        cell = ring.astype(np.int32)  # truncation is floor: both are >= 0
        cell *= self.num_sectors
        cell += sector.astype(np.int32)
        cell += self._plane_offsets
        return np.bincount(cell.ravel(), minlength=self.num_planes * self.num_rings * self.num_sectors)

    def describe(self, local_map: LocalMap) -> Description:
        """Description of a local map, (N,3) points in metres in any frame (see module docstring)."""
        A = self.signature_matrix(local_map.points)
        if A is None:
            vector = np.zeros(self.size, dtype=np.float32)
            return Description(vector=vector, key=vector, extra=None)
        u, _, vt = np.linalg.svd(A, full_matrices=False)
        des = np.concatenate([u[:, 0], vt[0]])
        des *= 1.0 if des.sum() >= 0 else -1.0
        vector = (des / np.linalg.norm(des)).astype(np.float32)
        return Description(vector=vector, key=vector, extra=None)

    def distance(self, query: Description, match: Description) -> tuple[float, None]:
        """(Euclidean distance in [0, 2] between vectors, None: M2DP estimates no yaw).

        An empty description is at the maximum distance, 2, from anything (as in scan-context).
        """
        q, m = np.asarray(query.vector, np.float64), np.asarray(match.vector, np.float64)
        if not q.any() or not m.any():
            return 2.0, None
        return float(np.linalg.norm(q - m)), None
