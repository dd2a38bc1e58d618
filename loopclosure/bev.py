"""Bird's-eye-view agreement of two places: a second score for a retrieval candidate.

A place's grid (`bev_grid`) counts its points above the ground in 1 m cells over +-40 m around the
sensor (log(1 + n) per cell; "above the ground": over the 5th percentile of the heights plus 0.4 m).
Two grids agree (`agreement`) by their normalised cross-correlation at the best translation, found
for all shifts up to 16 m at once with an FFT, after the query grid is turned by the descriptor's yaw
estimate; the estimate is tried as it is and turned by 180 deg (the yaw of a polar descriptor is
ambiguous along a straight street: it was more than 90 deg off for 29 % of the true candidates of a
world of the industrial family) and each of those 6 deg either way. Where a polar descriptor
compares columns at a fixed sensor position, this looks for the shift, so a place seen a few metres
to the side still agrees. `PseMatchScanContext.rescore` adds it to its distance.
"""
from __future__ import annotations

import numpy as np
from scipy import fft, ndimage

CELL_M = 1.0
HALF_M = 40.0
ABOVE_GROUND_M = 0.4
MAX_SHIFT_M = 16.0
YAW_OFFSETS_DEG = (0.0, -6.0, 6.0, 180.0, 174.0, 186.0)
SIZE = int(round(2 * HALF_M / CELL_M))  # cells per side


def bev_grid(points: np.ndarray) -> np.ndarray:
    """(SIZE, SIZE) float32 grid of a place's points (N,3) in its sensor frame, indexed [x, y]:
    log(1 + points above the ground) per cell; zeros when there are none."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    grid = np.zeros((SIZE, SIZE), np.float32)
    if not len(p):
        return grid
    x, y, z = np.array(p.T, order="C")  # 1-D columns: masks over (N,3) rows are slow
    above = np.flatnonzero(z > np.percentile(z, 5) + ABOVE_GROUND_M)
    i = np.floor((x[above] + HALF_M) / CELL_M).astype(np.int64)
    j = np.floor((y[above] + HALF_M) / CELL_M).astype(np.int64)
    inside = (i >= 0) & (i < SIZE) & (j >= 0) & (j < SIZE)
    counts = np.bincount(i[inside] * SIZE + j[inside], minlength=SIZE * SIZE)
    return np.log1p(counts.astype(np.float32)).reshape(SIZE, SIZE)


def _turned(grid: np.ndarray, yaw: float) -> np.ndarray:
    """The grid of the same points turned by `yaw` (rad) about the sensor (bilinear)."""
    c, s = np.cos(yaw), np.sin(yaw)
    inverse = np.array([[c, s], [-s, c]])
    centre = (np.array(grid.shape) - 1) / 2.0
    return ndimage.affine_transform(grid, inverse, offset=centre - inverse @ centre, order=1, mode="constant")


def agreement(query: np.ndarray, match: np.ndarray, yaw: float) -> float:
    """Normalised cross-correlation (-1..1) of two `bev_grid`s at the best shift (up to MAX_SHIFT_M
    each way) and the best of the turns YAW_OFFSETS_DEG around `yaw` (rad, the query sensor's heading
    in the match's frame); 0 when either grid is flat."""
    pad = SIZE + int(round(MAX_SHIFT_M / CELL_M))
    m = match - match.mean()
    m_norm = float(np.linalg.norm(m))
    if m_norm == 0:
        return 0.0
    M = np.conj(fft.rfft2(m, s=(pad, pad)))
    best = -1.0
    for offset in YAW_OFFSETS_DEG:
        q = _turned(query, yaw + np.radians(offset))
        q = q - q.mean()
        q_norm = float(np.linalg.norm(q))
        if q_norm == 0:
            continue
        correlation = fft.irfft2(fft.rfft2(q, s=(pad, pad)) * M, s=(pad, pad))
        best = max(best, float(correlation.max()) / (q_norm * m_norm))
    return best if best > -1.0 else 0.0
