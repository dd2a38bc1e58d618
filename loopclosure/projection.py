"""Semantic spherical projection: one equiangular n x n grid per static attribute, two channels.

Grid (the equiangular grid of torch-harmonics, poles included): row j is colatitude
theta_j = pi * j / (n - 1), column i is azimuth phi_i = 2 * pi * i / n counter-clockwise from +x of
the sensor frame. A point goes to its nearest node. With `zoom` z > 1 the elevation of a point is
stretched by z before projection (colatitude pi/2 + z * (theta - pi/2), clipped to the poles): a
spinning LiDAR sees only a band of elevations, which z = 1 (the plain sphere) spreads over a few
rows; azimuth is untouched, so a yaw turn still rolls the grid. Channels per cell:
- proximity: 1 - r / max_range of the closest point (r the distance to the sensor), 0 when empty,
  so that near things are large and empty cells read as "far";
- incidence: sin of the angle between the ray and the surface normal there (1 grazing, 0 facing),
  0 when empty or when the normal is undefined.
Normals come from the grid itself: the cross product of the closest points of the neighbouring
cells (range-image neighbours), central differences where both neighbours exist, else one-sided.
A yaw turn of the sensor by 2*pi*k/n rolls every grid by k columns.
"""
from __future__ import annotations

import numpy as np

from loopclosure.semantics.attributes import STATIC_ATTRIBUTES

PROXIMITY, INCIDENCE = 0, 1


def point_azimuth(points: np.ndarray) -> np.ndarray:
    """(N,) float64 azimuth of (N,3) points, radians in [0, 2 pi) counter-clockwise from +x: what
    the projection and Scan Context both bin by (pse-match-sc computes it once for the two)."""
    p = np.asarray(points, dtype=np.float64)
    return np.mod(np.arctan2(np.ascontiguousarray(p[:, 1]), np.ascontiguousarray(p[:, 0])), 2 * np.pi)


def grid_indices(points: np.ndarray, n: int, zoom: float = 1.0,
                 azimuth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, ranges) of (N,3) points on the n x n grid; azimuth: the points'
    `point_azimuth`, computed here when None."""
    r = np.sqrt(np.einsum("ij,ij->i", points, points))
    safe = np.maximum(r, 1e-9)
    theta = np.arccos(np.clip(points[:, 2] / safe, -1.0, 1.0))
    theta = np.clip(np.pi / 2 + zoom * (theta - np.pi / 2), 0.0, np.pi)
    phi = point_azimuth(points) if azimuth is None else azimuth
    rows = np.rint(theta / np.pi * (n - 1)).astype(np.int64)
    cols = np.rint(phi / (2 * np.pi) * n).astype(np.int64) % n
    return rows, cols, r


def _closest_per_cell(points: np.ndarray, group: np.ndarray, groups: int, n: int, max_range: float,
                      zoom: float, azimuth: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(groups, n*n) range of the closest point per cell (inf when empty) and (groups, n*n, 3) that
    point, for points (N,3) in groups (N,) 0..groups-1 (others ignored); one pass for all groups."""
    rows, cols, r = grid_indices(points, n, zoom, azimuth)
    keep = (r < max_range) & (r > 0) & (group >= 0) & (group < groups)
    kept = np.flatnonzero(keep)  # (indexing 1-D arrays: a boolean mask over (N,3) rows is slow)
    cell = group[kept].astype(np.int64) * (n * n) + rows[kept] * n + cols[kept]
    r = r[kept]
    best = np.full(groups * n * n, np.inf)
    xyz = np.full((groups * n * n, 3), np.nan)
    if len(cell):
        np.minimum.at(best, cell, r)
        first = np.flatnonzero(r == best[cell])  # ties: any of them (the same range)
        xyz[cell[first]] = points[kept[first]]
    return best.reshape(groups, n * n), xyz.reshape(groups, n * n, 3)


def _incidence(xyz: np.ndarray) -> np.ndarray:
    """(..., n, n) sin(ray, normal) from the closest points (..., n, n, 3) (NaN where empty), each
    leading index a grid of its own; 0 where undefined."""
    occupied = np.isfinite(xyz[..., 0])

    def diff(axis: int) -> np.ndarray:  # axis -3: rows (colatitude), -2: columns (azimuth)
        fwd = np.roll(xyz, -1, axis=axis)
        bwd = np.roll(xyz, 1, axis=axis)
        if axis == -3:  # no wrap over the poles
            fwd[..., -1, :, :], bwd[..., 0, :, :] = np.nan, np.nan
        d = fwd - bwd
        d = np.where(np.isfinite(d), d, fwd - xyz)
        return np.where(np.isfinite(d), d, xyz - bwd)

    normal = np.cross(diff(-2), diff(-3))
    norm = np.linalg.norm(normal, axis=-1)
    rng = np.linalg.norm(xyz, axis=-1)
    good = occupied & np.isfinite(norm) & (norm > 1e-12) & (rng > 0)
    out = np.zeros(occupied.shape)
    if good.any():
        cos = np.abs(np.einsum("ij,ij->i", normal[good], xyz[good])) / (norm[good] * rng[good])
        out[good] = np.sqrt(np.clip(1.0 - cos**2, 0.0, 1.0))
    return out


def spherical_projection(points: np.ndarray, attributes: np.ndarray, n: int = 60, max_range: float = 50.0,
                         zoom: float = 1.0, classes: tuple[int, ...] = STATIC_ATTRIBUTES,
                         azimuth: np.ndarray | None = None) -> np.ndarray:
    """(len(classes), 2, n, n) float32 grids of (N,3) sensor-frame points with (N,) attributes;
    azimuth: see `grid_indices`."""
    points = np.asarray(points, dtype=np.float64)
    attributes = np.asarray(attributes)
    if len(points) != len(attributes):
        raise ValueError(f"{len(attributes)} attributes for {len(points)} points")
    out = np.zeros((len(classes), 2, n, n), dtype=np.float32)
    lut = np.full(256, -1, dtype=np.int64)
    lut[list(classes)] = np.arange(len(classes))
    best, xyz = _closest_per_cell(points, lut[attributes.astype(np.uint8)], len(classes), n, max_range, zoom,
                                 azimuth)
    for k in range(len(classes)):
        occupied = np.isfinite(best[k])
        out[k, PROXIMITY].flat[occupied] = 1.0 - best[k][occupied] / max_range
    out[:, INCIDENCE] = _incidence(xyz.reshape(len(classes), n, n, 3))  # every class at once
    return out
