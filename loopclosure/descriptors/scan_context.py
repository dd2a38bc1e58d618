"""Scan Context (Kim & Kim, IROS 2018): a polar max-height image of a place.

The matrix has `num_rings` rows (range bins out to `max_range`) and `num_sectors` columns (azimuth
bins, sector j covers [j, j+1) * 2*pi/num_sectors counter-clockwise from +x of the keyframe sensor
frame). A cell holds the maximum of z + lidar_height over its points (0 for empty cells).

`describe` output:
- key: the ring key (mean of each row), invariant to yaw; used for nearest-neighbour retrieval.
- vector: ring key followed by the magnitudes of the first `num_harmonics` non-constant DFT
  harmonics of every ring, divided by num_sectors. A yaw turn circularly shifts each row, which only
  changes DFT phases, so `vector` rows stay comparable by Euclidean distance whatever the heading.
- extra: the (num_rings, num_sectors) float32 matrix, for `distance`.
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

    @property
    def sector_width(self) -> float:
        """Azimuth width of one sector, radians."""
        return 2.0 * np.pi / self.num_sectors

    def matrix(self, points: np.ndarray) -> np.ndarray:
        """(num_rings, num_sectors) float32 max-height image of (N,3) points in the sensor frame."""
        pts = np.asarray(points, dtype=np.float64)
        rng = np.hypot(pts[:, 0], pts[:, 1])
        keep = (rng < self.max_range) & np.isfinite(rng) & np.isfinite(pts[:, 2])
        out = np.zeros(self.num_rings * self.num_sectors, dtype=np.float64)
        if int(keep.sum()) < self.min_points:
            logger.debug("scan-context: %d points in range < %d, empty description", keep.sum(), self.min_points)
            return out.reshape(self.num_rings, self.num_sectors).astype(np.float32)
        pts, rng = pts[keep], rng[keep]
        ring = np.minimum((rng / self.max_range * self.num_rings).astype(np.int64), self.num_rings - 1)
        azimuth = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2.0 * np.pi)
        sector = np.minimum((azimuth / self.sector_width).astype(np.int64), self.num_sectors - 1)
        height = np.maximum(pts[:, 2] + self.lidar_height, 0.0)  # below-ground returns read as empty
        np.maximum.at(out, ring * self.num_sectors + sector, height)
        return out.reshape(self.num_rings, self.num_sectors).astype(np.float32)

    def describe(self, local_map: LocalMap) -> Description:
        """Description of a local map given in the keyframe's sensor frame (see module docstring)."""
        sc = self.matrix(local_map.points)
        ring_key = sc.mean(axis=1)
        harmonics = np.abs(np.fft.rfft(sc, axis=1))[:, 1 : 1 + self.num_harmonics] / self.num_sectors
        vector = np.concatenate([ring_key, harmonics.ravel()]).astype(np.float32)
        return Description(vector=vector, key=ring_key.astype(np.float32), extra=sc)

    def column_distances(self, query: np.ndarray, match: np.ndarray) -> np.ndarray:
        """(num_sectors,) mean column cosine distance between match and the query rolled by k columns.

        Entry k compares match[:, j] with query[:, j - k]; only columns non-empty in both count.
        A pair with no such column gets distance 1.
        """
        S = self.num_sectors
        idx = (np.arange(S)[None, :] - np.arange(S)[:, None]) % S  # idx[k, j] = j - k
        rolled = query[:, idx]  # (R, S shifts, S columns)
        dots = np.einsum("rkj,rj->kj", rolled, match)
        norm_q = np.linalg.norm(query, axis=0)[idx]  # (S shifts, S columns)
        norm_m = np.linalg.norm(match, axis=0)[None, :]
        valid = (norm_q > 0) & (norm_m > 0)
        cos = np.where(valid, dots / np.where(valid, norm_q * norm_m, 1.0), 0.0)
        count = valid.sum(axis=1)
        return np.where(count > 0, 1.0 - cos.sum(axis=1) / np.maximum(count, 1), 1.0)

    def distance(self, query: Description, match: Description) -> tuple[float, float]:
        """(distance in [0, 2], yaw) with yaw the heading of the query sensor in the match sensor frame.

        A point at azimuth a in the match frame appears at a - yaw in the query frame, so query
        column j - k lines up with match column j for k = yaw / sector_width. yaw is in radians,
        wrapped to (-pi, pi], resolution one sector width.
        """
        d = self.column_distances(np.asarray(query.extra), np.asarray(match.extra))
        k = int(np.argmin(d))
        yaw = float(np.angle(np.exp(1j * k * self.sector_width)))
        return float(d[k]), yaw
