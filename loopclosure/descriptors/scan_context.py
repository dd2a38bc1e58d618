"""Scan Context (Kim & Kim, IROS 2018): a polar max-height image of a place.

The matrix has `num_rings` rows (range bins out to `max_range`) and `num_sectors` columns (azimuth
bins, sector j covers [j, j+1) * 2*pi/num_sectors counter-clockwise from +x of the keyframe sensor
frame). A cell holds the maximum of z + lidar_height over its points (0 for empty cells).

`describe` output:
- key: the ring key (mean of each row), invariant to yaw; used for nearest-neighbour retrieval.
- vector: ring key followed by the magnitudes of the first `num_harmonics` non-constant DFT
  harmonics of every ring, divided by num_sectors. A yaw turn circularly shifts each row, which only
  changes DFT phases, so `vector` rows stay comparable by Euclidean distance whatever the heading.
- extra: the (num_rings, num_sectors) float32 matrix, for `distance`; with `shifts_m` or
  `lateral_m`, a stack (num_matrices, num_rings, num_sectors): the matrix, then the same place
  drawn around virtual origins +-s m along the sensor's x axis (the vehicle's heading) for each s
  of shifts_m, then +-s m across it (y) for each s of lateral_m (`origins_m`).

Shifts (off by default, so "scan-context" is the published descriptor): a polar image changes
with the sensor's position, so a place passed a few metres further along the road compares
poorly (the place benchmark's misses are its 8 m shifts). `distance` compares the query's own
matrix with each of the match's and keeps the best, the augmentation Scan Context++ (Kim et al.,
T-RO 2021) made across the road; a revisit runs along the road, the axis a vehicle's sensor
faces. `shift_cost` raises each virtual origin's distance by that much per metre of its shift,
so that a match seen from its own origin wins over a neighbour seen from a shifted one unless the
shift buys clearly more (`distance(own=True)` leaves the shifts out; the SLAM loop closer ranks
its dense keyframes that way, slam/loop_closer.py). `lateral_m` adds origins across the heading:
a revisit in the other direction drives the other lane, a lane's width to the side, and the polar
image's near rings change with that as much as with a shift along the road. The virtual matrices
are drawn from a 0.5 m max-height grid of the points (fast, and within a cell of the exact bins).
"""
from __future__ import annotations

import logging

import numpy as np

from loopclosure.types import Description
from loopclosure.types import LocalMap

logger = logging.getLogger(__name__)


class ScanContext:
    """Scan Context descriptor with yaw-searching column-cosine distance.

    num_rings, num_sectors: matrix size. max_range: metres, points beyond it are dropped.
    lidar_height: metres added to z so ground-level cells are positive (KITTI HDL-64: 1.73).
    min_points: fewer in-range points than this give an all-zero (empty) description.
    num_harmonics: DFT harmonics per ring kept in `vector`.
    """

    name = "scan-context"
    default_max_distance = 0.5  # column-shift cosine distance (0..1); measured on the synthetic worlds

    def __init__(
        self,
        num_rings: int = 20,
        num_sectors: int = 60,
        max_range: float = 80.0,
        lidar_height: float = 1.73,
        min_points: int = 100,
        num_harmonics: int = 5,
        shifts_m: tuple[float, ...] = (),
        shift_cost: float = 0.0,
        lateral_m: tuple[float, ...] = (),
    ):
        if num_rings < 1 or num_sectors < 2 or max_range <= 0:
            from slam.errors import ConfigError

            raise ConfigError(f"scan-context: bad sizes rings={num_rings} sectors={num_sectors} range={max_range}")
        self.num_rings = num_rings
        self.num_sectors = num_sectors
        self.max_range = max_range
        self.lidar_height = lidar_height
        self.min_points = min_points
        self.num_harmonics = min(num_harmonics, num_sectors // 2)
        self.shifts_m = tuple(float(v) for v in shifts_m)
        self.lateral_m = tuple(float(v) for v in lateral_m)
        self.shift_cost = float(shift_cost)
        self._tables: np.ndarray | None = None  # see _shift_tables
        for name, values in (("shifts_m", self.shifts_m), ("lateral_m", self.lateral_m)):
            if any(not 0 < v < max_range for v in values):
                from slam.errors import ConfigError

                raise ConfigError(f"scan-context: {name} must lie in (0, max_range), got {list(values)}")

    @property
    def origins_m(self) -> np.ndarray:
        """(num_matrices, 2) x, y of each matrix's origin in the sensor frame: (0, 0), then (+s, 0),
        (-s, 0) per shift along the heading, then (0, +s), (0, -s) per lateral one."""
        along = [(v, 0.0) for s in self.shifts_m for v in (s, -s)]
        across = [(0.0, v) for s in self.lateral_m for v in (s, -s)]
        return np.array([(0.0, 0.0), *along, *across])

    @property
    def num_matrices(self) -> int:
        """Matrices per description: the sensor's own and one per virtual origin."""
        return 1 + 2 * (len(self.shifts_m) + len(self.lateral_m))

    @property
    def sector_width(self) -> float:
        """Azimuth width of one sector, radians."""
        return 2.0 * np.pi / self.num_sectors

    def matrix(self, points: np.ndarray) -> np.ndarray:
        """(num_rings, num_sectors) float32 max-height image of (N,3) points in the sensor frame."""
        return self._matrix(_columns(points))

    def _matrix(self, xyz: tuple[np.ndarray, np.ndarray, np.ndarray], azimuth: np.ndarray | None = None) -> np.ndarray:
        """`matrix` of the points' columns xyz (`_columns`); azimuth (N,): theirs (`point_azimuth`), or None."""
        x, y, z = xyz
        rng = np.hypot(x, y)
        keep = (rng < self.max_range) & np.isfinite(rng) & np.isfinite(z)
        out = np.zeros(self.num_rings * self.num_sectors, dtype=np.float64)
        if int(keep.sum()) < self.min_points:
            logger.debug("scan-context: %d points in range < %d, empty description", keep.sum(), self.min_points)
            return out.reshape(self.num_rings, self.num_sectors).astype(np.float32)
        keep = np.flatnonzero(keep)
        azimuth = np.mod(np.arctan2(y[keep], x[keep]), 2.0 * np.pi) if azimuth is None else azimuth[keep]
        height = np.maximum(z[keep] + self.lidar_height, 0.0)  # below-ground returns read as empty
        np.maximum.at(out, self._cells(rng[keep], azimuth), height)
        return out.reshape(self.num_rings, self.num_sectors).astype(np.float32)

    def _cells(self, rng: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
        """(K,) ring * num_sectors + sector of points at horizontal range rng (K,) from the origin,
        each under max_range, and azimuth (K,), radians in [0, 2 pi)."""
        ring = np.minimum((rng / self.max_range * self.num_rings).astype(np.int64), self.num_rings - 1)
        sector = np.minimum((azimuth / self.sector_width).astype(np.int64), self.num_sectors - 1)
        return ring * self.num_sectors + sector

    _GRID_CELL_M = 0.5  # the max-height grid the virtual origins' matrices are drawn from

    @property
    def _reach(self) -> float:
        """Half the side (m) of the max-height grid: max_range beyond the farthest origin."""
        return self.max_range + float(np.abs(self.origins_m).max())

    def _shift_tables(self) -> np.ndarray:
        """(num_matrices - 1, side * side) int32: the ring * num_sectors + sector of each cell centre
        of the max-height grid seen from each virtual origin (`origins_m[1:]`), -1 out of range.
        The grid is fixed by the parameters, so this is computed once (a few MB)."""
        if self._tables is None:
            cell, reach = self._GRID_CELL_M, self._reach
            side = int(np.ceil(2 * reach / cell))
            i, j = np.divmod(np.arange(side * side), side)
            x, y = (i + 0.5) * cell - reach, (j + 0.5) * cell - reach
            tables = np.full((self.num_matrices - 1, side * side), -1, dtype=np.int32)
            for k, (dx, dy) in enumerate(self.origins_m[1:]):
                rng = np.hypot(x - dx, y - dy)
                inside = np.flatnonzero(rng < self.max_range)
                azimuth = np.mod(np.arctan2(y[inside] - dy, x[inside] - dx), 2.0 * np.pi)
                tables[k, inside] = self._cells(rng[inside], azimuth)
            self._tables = tables
        return self._tables

    def shifted_matrices(self, points: np.ndarray) -> np.ndarray:
        """(num_matrices - 1, num_rings, num_sectors) float32: the max-height image around each
        virtual origin (`origins_m[1:]`), drawn from the points' 0.5 m max-height grid (cell
        centres binned like points, through `_shift_tables`)."""
        return self._shifted_matrices(_columns(points))

    def _shifted_matrices(self, xyz: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
        """`shifted_matrices` of the points' columns xyz (`_columns`)."""
        cell, reach = self._GRID_CELL_M, self._reach
        x, y, z = xyz
        keep = np.isfinite(z) & (np.abs(x) < reach) & (np.abs(y) < reach)  # NaN compares False
        out = np.zeros((self.num_matrices - 1, self.num_rings * self.num_sectors), dtype=np.float64)
        if int(np.count_nonzero(keep)) < self.min_points:
            return out.reshape(-1, self.num_rings, self.num_sectors).astype(np.float32)
        side = int(np.ceil(2 * reach / cell))
        i = np.minimum(((x[keep] + reach) / cell).astype(np.int64), side - 1)
        j = np.minimum(((y[keep] + reach) / cell).astype(np.int64), side - 1)
        grid = np.zeros(side * side)
        np.maximum.at(grid, i * side + j, np.maximum(z[keep] + self.lidar_height, 0.0))
        full = np.flatnonzero(grid)
        height = grid[full]
        for k, table in enumerate(self._shift_tables()[:, full]):
            inside = table >= 0
            np.maximum.at(out[k], table[inside], height[inside])
        return out.reshape(-1, self.num_rings, self.num_sectors).astype(np.float32)

    def describe(self, local_map: LocalMap, azimuth: np.ndarray | None = None) -> Description:
        """Description of a local map given in the keyframe's sensor frame (see module docstring);
        azimuth: its points' `projection.point_azimuth`, when the caller has it."""
        xyz = _columns(local_map.points)
        sc = self._matrix(xyz, azimuth)
        ring_key = sc.mean(axis=1)
        harmonics = np.abs(np.fft.rfft(sc, axis=1))[:, 1 : 1 + self.num_harmonics] / self.num_sectors
        vector = np.concatenate([ring_key, harmonics.ravel()]).astype(np.float32)
        extra = sc
        if self.num_matrices > 1:
            extra = np.concatenate([sc[None], self._shifted_matrices(xyz)])
        return Description(vector=vector, key=ring_key.astype(np.float32), extra=extra)

    def column_distances(self, query: np.ndarray, match: np.ndarray) -> np.ndarray:
        """(num_sectors,) mean column cosine distance between match and the query rolled by k columns.

        Entry k compares match[:, j] with query[:, j - k]; only columns non-empty in both count.
        A pair with no such column gets distance 1. match may be a stack (M, R, S): then (M,
        num_sectors), one row per matrix of the stack.
        """
        S = self.num_sectors
        stack = np.asarray(match)
        matches = stack[None] if stack.ndim == 2 else stack
        idx = (np.arange(S)[None, :] - np.arange(S)[:, None]) % S  # idx[k, j] = j - k
        rolled = query[:, idx]  # (R, S shifts, S columns)
        dots = np.einsum("rkj,mrj->mkj", rolled, matches)
        norm_q = np.linalg.norm(query, axis=0)[idx][None]  # (1, S shifts, S columns)
        norm_m = np.linalg.norm(matches, axis=1)[:, None, :]  # (M, 1, S columns)
        valid = (norm_q > 0) & (norm_m > 0)
        cos = np.where(valid, dots / np.where(valid, norm_q * norm_m, 1.0), 0.0)
        count = valid.sum(axis=2)
        d = np.where(count > 0, 1.0 - cos.sum(axis=2) / np.maximum(count, 1), 1.0)
        return d[0] if stack.ndim == 2 else d

    def _origin_distances(self, query: Description, match: Description, own: bool = False) -> tuple[np.ndarray, float]:
        """((num_sectors,) column distances of the query's own matrix against the match's best
        origin, each virtual one at shift_cost per metre from the sensor (own: the match's own
        origin only); that origin's x along the match's heading, m: 0 for its own and for one
        across the heading). A stack saved with fewer origins (no lateral ones, an older session)
        holds the first of `origins_m`, in their order."""
        q, m = np.asarray(query.extra), np.asarray(match.extra)
        d = self.column_distances(q if q.ndim == 2 else q[0], m if m.ndim == 2 or not own else m[0])
        if d.ndim == 1:
            return d, 0.0
        origins = self.origins_m[:len(d)] if len(d) <= self.num_matrices else np.zeros((len(d), 2))
        d = d + self.shift_cost * np.hypot(origins[:, 0], origins[:, 1])[:, None]
        best = int(np.argmin(d.min(axis=1)))
        return d[best], float(origins[best, 0])

    def distance(self, query: Description, match: Description, own: bool = False) -> tuple[float, float]:
        """(distance in [0, 2], yaw) with yaw the heading of the query sensor in the match sensor frame.

        A point at azimuth a in the match frame appears at a - yaw in the query frame, so query
        column j - k lines up with match column j for k = yaw / sector_width. yaw is in radians,
        wrapped to (-pi, pi], resolution one sector width. own: against the match's own origin
        only, not its virtual ones (see `shifts_m`, `lateral_m`).
        """
        return self.distance_along(query, match, own)[:2]

    def distance_along(self, query: Description, match: Description, own: bool = False) -> tuple[float, float, float]:
        """(distance, yaw) as `distance` gives them, and where along the match's heading (x of its
        sensor frame, m) the query looks best from: the x of the origin the distance took, 0 for
        the match's own and for one across the heading (`origins_m`). One comparison for all three
        (the SLAM loop closer needs the origin); own as in `distance` (the origin is then 0)."""
        d, offset = self._origin_distances(query, match, own)
        k = int(np.argmin(d))
        return float(d[k]), float(np.angle(np.exp(1j * k * self.sector_width))), offset


def _columns(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z (N,) float64 of (N,3) points, each contiguous (ufuncs on strided columns are slower)."""
    x, y, z = np.array(np.asarray(points, dtype=np.float64).T, order="C")
    return x, y, z
