"""The town's ground: street grid, terrain height field and the road/curb/sidewalk/terrain mesh.

World frame: metres, z up, streets axis-aligned; street centrelines at x = grid.xs[i] and y = grid.ys[j].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from slam.simulation.mesh import ROAD, SIDEWALK, TERRAIN, MeshBuilder

if TYPE_CHECKING:
    from slam.simulation.params import SimParams


@dataclass
class Terrain:
    """Gentle height field h(x, y) = sum_k a_k sin(k_k . (x, y) + phi_k), metres."""

    amplitudes: np.ndarray  # (K,) m
    wavevectors: np.ndarray  # (K,2) rad/m
    phases: np.ndarray  # (K,) rad

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float, wavelength: float) -> Terrain:
        scales = np.array([1.0, 0.6, 0.35])
        ang = rng.uniform(0, 2 * np.pi, 3)
        k = (2 * np.pi / (wavelength * scales))[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
        return cls(amplitude * np.array([0.6, 0.3, 0.1]), k, rng.uniform(0, 2 * np.pi, 3))

    def _arg(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.multiply.outer(x, self.wavevectors[:, 0]) + np.multiply.outer(y, self.wavevectors[:, 1]) + self.phases

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.sin(self._arg(np.asarray(x), np.asarray(y))) @ self.amplitudes

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy), dimensionless."""
        c = np.cos(self._arg(np.asarray(x), np.asarray(y))) * self.amplitudes
        return c @ self.wavevectors[:, 0], c @ self.wavevectors[:, 1]


@dataclass
class StreetGrid:
    """Street centrelines xs (nx,), ys (ny,) in metres; road half-width and sidewalk width in metres."""

    xs: np.ndarray
    ys: np.ndarray
    road_half: float
    sidewalk: float

    def node(self, i: int, j: int) -> np.ndarray:
        return np.array([self.xs[i], self.ys[j]])



def town_layout(p: SimParams, rng: np.random.Generator) -> tuple[StreetGrid, Terrain]:
    """The street grid (blocks of block_min_m..block_max_m plus a road each way) and terrain of a town
    or another world family, drawn from rng."""
    spans_x = rng.uniform(p.block_min_m, p.block_max_m, p.blocks_x) + p.road_width_m
    spans_y = rng.uniform(p.block_min_m, p.block_max_m, p.blocks_y) + p.road_width_m
    grid = StreetGrid(np.concatenate([[0.0], np.cumsum(spans_x)]), np.concatenate([[0.0], np.cumsum(spans_y)]),
                      p.road_width_m / 2, p.sidewalk_width_m)
    return grid, Terrain.random(rng, p.terrain_amplitude_m, p.terrain_wavelength_m)


def street_dist(v: np.ndarray, streets: np.ndarray) -> np.ndarray:
    """Distance (m) from coordinates v (any shape) to the nearest street centreline in `streets`."""
    return np.abs(np.subtract.outer(v, streets)).min(-1)


def _breaks(lo: float, hi: float, cell: float, streets: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Sorted grid coordinates: a regular spacing plus every road/curb/sidewalk edge, so no cell straddles one."""
    b = np.concatenate([np.arange(lo, hi + cell / 2, cell)] + [c + np.concatenate([edges, -edges]) for c in streets])
    b = np.unique(np.round(b, 2))
    return b[(b >= lo) & (b <= hi)]


def add_ground(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, p: SimParams) -> None:
    """Height-field ground: road, a curb step up to the sidewalk, terrain beyond; extends margin_m past the town."""
    curb = grid.road_half + 0.05
    edges = np.array([grid.road_half, curb, grid.road_half + grid.sidewalk])
    m = p.margin_m
    xs = _breaks(grid.xs[0] - m, grid.xs[-1] + m, p.ground_cell_m, grid.xs, edges)
    ys = _breaks(grid.ys[0] - m, grid.ys[-1] + m, p.ground_cell_m, grid.ys, edges)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    raised = (street_dist(X, grid.xs) >= curb - 1e-6) & (street_dist(Y, grid.ys) >= curb - 1e-6)
    Z = terrain.height(X, Y) + p.curb_height_m * raised
    ny = len(ys)
    a = (np.arange(len(xs) - 1)[:, None] * ny + np.arange(ny - 1)[None, :]).ravel()
    f = np.concatenate([np.column_stack([a, a + ny, a + ny + 1]), np.column_stack([a, a + ny + 1, a + 1])])
    d = np.minimum(street_dist((xs[:-1] + xs[1:]) / 2, grid.xs)[:, None],
                   street_dist((ys[:-1] + ys[1:]) / 2, grid.ys)[None, :]).ravel()
    lab = np.where(d < grid.road_half, ROAD, np.where(d < grid.road_half + grid.sidewalk, SIDEWALK, TERRAIN))
    b.add_raw(np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]), f, np.tile(lab, 2))

