"""A square xy grid centred on the sensor, shared by the ground surface and the object clustering."""
from __future__ import annotations

import numpy as np


class Grid:
    """cell: edge (m); size: cells per side, so the grid spans +-size*cell/2 m. Points outside fall
    into the border cells."""

    def __init__(self, cell: float, size: int):
        self.cell, self.size = float(cell), int(size)
        self.radius = self.size * self.cell / 2

    @classmethod
    def covering(cls, points: np.ndarray, cell: float, max_radius: float, step: float = 8.0) -> Grid:
        """The smallest grid (radius a multiple of `step` m, at most max_radius) around points (N,>=2)."""
        extent = float(np.abs(points[:, :2]).max()) if len(points) else step
        radius = min(max_radius, step * np.ceil(max(extent, 1e-3) / step))
        return cls(cell, int(np.ceil(2 * radius / cell)))

    def ij(self, points: np.ndarray) -> np.ndarray:
        """(N,2) int32 column, row of points (N,>=2), clipped to the grid."""
        ij = ((points[:, :2] + np.float32(self.radius)) * np.float32(1.0 / self.cell)).astype(np.int32)
        return np.clip(ij, 0, self.size - 1, out=ij)

    def flat(self, ij: np.ndarray) -> np.ndarray:
        """(N,) int64 row-major index of cells ij (N,2)."""
        return ij[:, 1].astype(np.int64) * self.size + ij[:, 0]

    def coarser(self, factor: int) -> Grid:
        """The grid of `factor` x `factor` blocks of this one (block index = ij // factor)."""
        return Grid(self.cell * factor, -(-self.size // factor))

    def centres(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) metres of the centres of cells with flat indices (K,)."""
        y, x = np.divmod(flat, self.size)
        return (x + 0.5) * self.cell - self.radius, (y + 0.5) * self.cell - self.radius
