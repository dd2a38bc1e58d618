"""Perceptual-aliasing worlds: places that look alike, for testing that no wrong loop reaches the map.

All three lay out a StreetGrid, so the town's route planner (route.py) drives them with the same
explore / same-direction / opposite-direction / other-lane revisits:

- repeated: every block the same size, and every block's lots, buildings, yards and street furniture
  (lights, signs, street trees, parked-car slots) drawn from the same random streams, on a terrain
  periodic in the block pitch, so block (i, j) translated by the pitch is block (i+1, j) exactly;
  repeat_jitter is the fraction of lots drawn afresh per block (near repeats). Parked cars still
  come and go per visit (World.car_slots).
- corridor: long narrow blocks (WORLD_PRESETS: 2 x 2 blocks, 150-170 m by CORRIDOR_DEPTH_M), each one
  plain wall box of one height, the grid walled in all round; flat ground, no trees, signs or cars and
  a lamp post every ~pole_spacing_m on one side of each street only: along-track position is nearly
  unobservable away from the junctions.
- car_park: no buildings, fences or trees: a flat asphalt field of parking rows between aisles (the
  grid's streets), cars parked nose-in on a slot lattice (car slots, occupancy changing per visit) and
  light poles on a regular lattice on the row lines.

World frame and labels as world.py.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from slam.simulation.ground import StreetGrid, Terrain, add_ground, street_dist
from slam.simulation.mesh import BUILDING, PARKING, POLE, ROAD, TERRAIN, MeshBuilder
from slam.simulation.town import World, _GridLot, add_margin_trees, furnish_side, lot_spans, street_sides

if TYPE_CHECKING:
    from slam.simulation.params import SimParams

CORRIDOR_DEPTH_M = 30.0  # corridor blocks across the long axis
ROW_DEPTH_M = 6.5  # car park: one parking row, aisle edge to row line
SLOT_WIDTH_M = 2.6  # car park: slot pitch along a row
CAR_PARK_POLE_M = 9.0  # car park: light pole height


def build_aliasing_world(params: SimParams, seed: int) -> World:
    builder = {"repeated": _repeated, "corridor": _corridor, "car_park": _car_park}[params.world]
    return builder(params, seed)


def _grid_lines(spans: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(spans)])


def _periodic_terrain(rng: np.random.Generator, amplitude: float, pitch_x: float, pitch_y: float) -> Terrain:
    """A Terrain like Terrain.random whose three waves all repeat with period (pitch_x, pitch_y)."""
    harmonics = np.array([(1, 0), (0, 1), (1, 1)]) * rng.choice([-1, 1], (3, 2))
    k = 2 * np.pi * harmonics / np.array([pitch_x, pitch_y])
    return Terrain(amplitude * np.array([0.6, 0.3, 0.1]), k, rng.uniform(0, 2 * np.pi, 3))


def _repeated(p: SimParams, seed: int) -> World:

    rng = np.random.default_rng([seed, 0])
    block = rng.uniform(p.block_min_m, p.block_max_m)
    # a whole number of ground cells, so the ground mesh repeats with the blocks too
    pitch = max(round((block + p.road_width_m) / p.ground_cell_m), 1) * p.ground_cell_m
    grid = StreetGrid(np.arange(p.blocks_x + 1) * pitch, np.arange(p.blocks_y + 1) * pitch,
                      p.road_width_m / 2, p.sidewalk_width_m)
    terrain = _periodic_terrain(rng, p.terrain_amplitude_m, pitch, pitch)
    b = MeshBuilder()
    add_ground(b, grid, terrain, p)
    # lot spans once (block-local), lot contents from one stream per lot index, shared by every block
    inset = grid.road_half + grid.sidewalk
    a0, a1, b0, b1 = inset, pitch - inset, inset, pitch - inset
    layout = np.random.default_rng([seed, 5])
    lots = [(side, *span) for side in (0, 1) for span in lot_spans(layout, p, a0, a1)]
    for i in range(p.blocks_x):
        for j in range(p.blocks_y):
            X, Y = grid.xs[i], grid.ys[j]
            differs = np.random.default_rng([seed, 6, i, j]).random(len(lots)) < p.repeat_jitter
            for n, (side, c0, c1) in enumerate(lots):
                lot_rng = np.random.default_rng([seed, 7, i, j, n] if differs[n] else [seed, 8, n])
                _GridLot(b, terrain, p, lot_rng, (X + c0, X + c1), (Y + b0, Y + b1), side, True).fill()
    slots: list = []
    for axis, sgn, o, u, n, length in street_sides(grid):  # one stream per kind of side: same in every block
        furnish_side(b, grid, terrain, p, np.random.default_rng([seed, 9, axis, int(sgn > 0)]), o, u, n, length,
                     slots)
    add_margin_trees(b, grid, terrain, p, np.random.default_rng([seed, 10]))
    return World(grid, terrain, b.build(), np.array(slots, dtype=float).reshape(-1, 6))


def _corridor(p: SimParams, seed: int) -> World:

    rng = np.random.default_rng([seed, 0])
    spans_x = rng.uniform(p.block_min_m, p.block_max_m, p.blocks_x) + p.road_width_m
    spans_y = np.full(p.blocks_y, CORRIDOR_DEPTH_M + p.road_width_m)
    grid = StreetGrid(_grid_lines(spans_x), _grid_lines(spans_y), p.road_width_m / 2, p.sidewalk_width_m)
    terrain = Terrain.random(rng, p.terrain_amplitude_m, p.terrain_wavelength_m)
    b = MeshBuilder()
    add_ground(b, grid, terrain, p)
    height = rng.uniform(p.building_min_height_m, p.building_max_height_m)  # one height for every wall
    inset = grid.road_half + grid.sidewalk

    def wall(x0: float, x1: float, y0: float, y1: float) -> None:
        zs = [float(terrain.height(x, y)) for x in (x0, x1) for y in (y0, y1)]
        size = (x1 - x0, y1 - y0, height + max(zs) - min(zs) + 0.5)
        b.add("box", ((x0 + x1) / 2, (y0 + y1) / 2, min(zs) - 0.5), size, BUILDING)

    for i in range(p.blocks_x):
        for j in range(p.blocks_y):
            wall(grid.xs[i] + inset, grid.xs[i + 1] - inset, grid.ys[j] + inset, grid.ys[j + 1] - inset)
    (x0, x1), (y0, y1), t = (grid.xs[[0, -1]] + [-inset, inset]), (grid.ys[[0, -1]] + [-inset, inset]), 0.3
    for xa, xb, ya, yb in ((x0 - t, x1 + t, y0 - t, y0), (x0 - t, x1 + t, y1, y1 + t),
                           (x0 - t, x0, y0, y1), (x1, x1 + t, y0, y1)):  # the perimeter
        wall(xa, xb, ya, yb)
    slots: list = []
    for _, sgn, o, u, n, length in street_sides(grid):
        if sgn > 0:  # lamp posts on one side of each street only
            furnish_side(b, grid, terrain, p, rng, o, u, n, length, slots)
    add_margin_trees(b, grid, terrain, p, rng)
    return World(grid, terrain, b.build(), np.array(slots, dtype=float).reshape(-1, 6))


def _car_park(p: SimParams, seed: int) -> World:

    rng = np.random.default_rng([seed, 0])
    rh = p.road_width_m / 2
    pitch_x, pitch_y = rng.uniform(p.block_min_m, p.block_max_m) + p.road_width_m, p.road_width_m + 2 * ROW_DEPTH_M
    grid = StreetGrid(np.arange(p.blocks_x + 1) * pitch_x, np.arange(p.blocks_y + 1) * pitch_y, rh, 0.0)
    terrain = Terrain.random(rng, p.terrain_amplitude_m, p.terrain_wavelength_m)
    b = MeshBuilder()
    # the paved area: the aisles, a parking row on both sides of every aisle along x, 1 m past the end aisles
    px = (grid.xs[0] - rh - 1.0, grid.xs[-1] + rh + 1.0)
    py = (grid.ys[0] - pitch_y / 2, grid.ys[-1] + pitch_y / 2)
    _add_flat_ground(b, grid, terrain, p, px, py)
    row = pitch_x - p.road_width_m  # a row's length between cross aisles
    count = int(row // SLOT_WIDTH_M)
    first = rh + (row - count * SLOT_WIDTH_M) / 2 + SLOT_WIDTH_M / 2
    slots = []
    for y in grid.ys:
        for sgn in (-1.0, 1.0):
            for x0 in grid.xs[:-1]:
                for k in range(count):
                    length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95)
                    yaw = sgn * np.pi / 2 + np.pi * (rng.random() < 0.3) + rng.normal(0, 0.03)  # mostly nose in
                    x, yy = x0 + first + k * SLOT_WIDTH_M + rng.normal(0, 0.08), y + sgn * (rh + 0.6 + length / 2)
                    slots.append((x, yy, float(terrain.height(x, yy)), yaw, length, width))
    # light poles: on every row line (between back-to-back rows, and the outer edges), evenly along each row
    n_poles = max(round(row / p.pole_spacing_m), 1)
    for y in grid.ys[0] - pitch_y / 2 + pitch_y * np.arange(p.blocks_y + 2):
        for x0 in grid.xs[:-1]:
            for k in range(n_poles):
                x = x0 + rh + (k + 0.5) * row / n_poles
                z = float(terrain.height(x, y))
                b.add("cylinder", (x, y, z), (0.15, 0.15, CAR_PARK_POLE_M), POLE)
                b.add("box", (x, y, z + CAR_PARK_POLE_M - 0.2), (0.15, 2.4, 0.15), POLE)  # lamps on both sides
    add_margin_trees(b, grid, terrain, p, rng)
    return World(grid, terrain, b.build(), np.array(slots, dtype=float).reshape(-1, 6))


def _add_flat_ground(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, p: SimParams,
                     px: tuple[float, float], py: tuple[float, float]) -> None:
    """Curb-less ground out to margin_m: road (aisles) and parking inside the paved rectangle px x py,
    terrain outside."""
    m, cell = p.margin_m, p.ground_cell_m

    def breaks(lo: float, hi: float, streets: np.ndarray, paved: tuple[float, float]) -> np.ndarray:
        v = np.concatenate([np.arange(lo, hi + cell / 2, cell), streets - grid.road_half, streets + grid.road_half,
                            paved])
        v = np.unique(np.round(v, 2))
        return v[(v >= lo) & (v <= hi)]

    xs = breaks(grid.xs[0] - m, grid.xs[-1] + m, grid.xs, px)
    ys = breaks(grid.ys[0] - m, grid.ys[-1] + m, grid.ys, py)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = terrain.height(X, Y)
    ny = len(ys)
    a = (np.arange(len(xs) - 1)[:, None] * ny + np.arange(ny - 1)[None, :]).ravel()
    f = np.concatenate([np.column_stack([a, a + ny, a + ny + 1]), np.column_stack([a, a + ny + 1, a + 1])])
    cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
    inside = ((cx > px[0]) & (cx < px[1]))[:, None] & ((cy > py[0]) & (cy < py[1]))[None, :]
    aisle = np.minimum(street_dist(cx, grid.xs)[:, None], street_dist(cy, grid.ys)[None, :]) < grid.road_half
    lab = np.where(inside, np.where(aisle, ROAD, PARKING), TERRAIN).ravel()
    b.add_raw(np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]), f, np.tile(lab, 2))


def revisit_pairs(poses: np.ndarray, min_gap: int = 300, radius_m: float = 3.0) -> tuple[int, int]:
    """(same-direction, opposite-direction) pairs of scans at least min_gap apart whose positions in
    poses (N,4,4) lie within radius_m: relative yaw under 90 degrees counts as same, over as opposite."""
    from scipy.spatial import cKDTree

    xy = poses[:, :2, 3]
    pairs = np.array(sorted(cKDTree(xy).query_pairs(radius_m)), dtype=np.int64).reshape(-1, 2)
    pairs = pairs[np.abs(pairs[:, 0] - pairs[:, 1]) >= min_gap]
    heading = poses[:, :2, 0]
    same = np.einsum("ij,ij->i", heading[pairs[:, 0]], heading[pairs[:, 1]]) > 0
    return int(same.sum()), int((~same).sum())
