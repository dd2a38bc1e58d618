"""Two-layer spherical range image of a cloud in its sensor frame: rows = elevation, columns = azimuth.

The range-image convention of pse-slam, defined once in `image_coordinates` (the DOM's free-space
image, slam/local_maps/dom.py, uses it too): row 0 is the top (fov_up), column 0 looks backwards
(azimuth pi) and azimuth decreases to the right, as a spinning Velodyne sweeps. Here elevations
outside the field of view are clipped into the first or last row (a local map holds ground seen
steeply from its other scans), and columns wrap around. Each pixel shows its nearest
and its farthest point (layers 0 and 1, three channels each: range / RANGE_SCALE, sensor-frame
z / Z_SCALE, validity). A single scan has about one point per pixel, so the layers mostly agree; in
a local map the far layer holds what the near one hides (the road behind a parked car), and every
point takes the class of the layer whose range is closer to its own. With the near layer only,
what a nearer surface hides in a multi-scan map (most of a parked car) could never be labelled.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RANGE_SCALE, Z_SCALE = 30.0, 3.0
CHANNELS = 6  # (range, z, valid) for the near layer, then for the far layer


@dataclass(frozen=True)
class RangeImageSpec:
    """height x width pixels over elevations fov_down_deg .. fov_up_deg (degrees)."""

    height: int = 64
    width: int = 1024
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0


@dataclass
class RangeImage:
    """image (6,H,W) float32; pixel (N,) int64 flat pixel of every point; layer (N,) int64 (0 or 1)
    whose class a point takes; winner (2,N) bool: the point a layer shows at its pixel."""

    image: np.ndarray
    pixel: np.ndarray
    layer: np.ndarray
    winner: np.ndarray


def image_coordinates(el: np.ndarray, az: np.ndarray, top: float, rows_per_rad: float,
                      width: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (row, column) of directions (elevation el, azimuth az, rad; float32 in, float32 out)
    in the one convention: rows counted down from elevation `top`, `rows_per_rad` of them per radian;
    column 0 at azimuth pi, `width` columns per turn, azimuth decreasing to the right. Pixel (i, j)
    covers [i, i+1) x [j, j+1); truncation, clipping and wrapping are the caller's."""
    return (top - el) * rows_per_rad, (np.pi - az) * (width / (2 * np.pi))


def project(points: np.ndarray, spec: RangeImageSpec) -> RangeImage:
    """Range image of points (N,3) m in their sensor frame (z up)."""
    pts = np.asarray(points, dtype=np.float32)
    H, W = spec.height, spec.width
    r = np.sqrt(np.einsum("ij,ij->i", pts, pts)) + np.float32(1e-6)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    el = np.arcsin(np.clip(pts[:, 2] / r, -1.0, 1.0))
    up, down = float(np.radians(spec.fov_up_deg)), float(np.radians(spec.fov_down_deg))  # weak scalars: stay float32
    u, v = image_coordinates(el, az, up, H / (up - down), W)
    row = np.clip(u.astype(np.int64), 0, H - 1)
    col = v.astype(np.int64) % W
    pixel = row * W + col
    near, far = np.full(H * W, np.inf, dtype=np.float32), np.zeros(H * W, dtype=np.float32)
    np.minimum.at(near, pixel, r)
    np.maximum.at(far, pixel, r)
    r_near, r_far = near[pixel], far[pixel]
    winner = np.stack([r == r_near, r == r_far])  # ties: one of the equally near points shows
    image, z = np.zeros((CHANNELS, H * W), dtype=np.float32), np.ascontiguousarray(pts[:, 2])
    for layer in (0, 1):
        idx = np.flatnonzero(winner[layer])
        px = pixel[idx]
        image[3 * layer, px] = r[idx] * np.float32(1.0 / RANGE_SCALE)
        image[3 * layer + 1, px] = z[idx] * np.float32(1.0 / Z_SCALE)
        image[3 * layer + 2, px] = 1.0
    layer = (r_far - r < r - r_near).astype(np.int64)
    return RangeImage(image.reshape(CHANNELS, H, W), pixel, layer, winner)


def pixel_labels(ri: RangeImage, attributes: np.ndarray, spec: RangeImageSpec, ignore: int = 255) -> np.ndarray:
    """(2,H,W) uint8 attribute of each layer's point (from attributes (N,)); `ignore` where empty."""
    out = np.full((2, spec.height * spec.width), ignore, dtype=np.uint8)
    for layer in (0, 1):
        w = ri.winner[layer]
        out[layer, ri.pixel[w]] = attributes[w]
    return out.reshape(2, spec.height, spec.width)


def point_classes(ri: RangeImage, classes: np.ndarray) -> np.ndarray:
    """(N,) class of every point from per-layer pixel classes (2,H,W)."""
    return classes.reshape(2, -1)[ri.layer, ri.pixel]
