"""What stands on the ground: buildings and yards on the lots, street furniture, trees and parked-car slots."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator, Protocol

import numpy as np

from slam.simulation.ground import StreetGrid, Terrain, street_dist
from slam.simulation.mesh import BUILDING, CAR, FENCE, POLE, SIGN, TRUNK, VEGETATION, Mesh, MeshBuilder, car_mesh

if TYPE_CHECKING:
    from slam.simulation.params import SimParams


class HeightField(Protocol):
    """Ground height z (m) at world (x, y) (m): the town's Terrain, or the ground of a world along a trajectory."""

    def height(self, x, y): ...


def add_tree(b: MeshBuilder, terrain: HeightField, rng: np.random.Generator, x: float, y: float) -> None:
    """A trunk (71) with an ellipsoid crown (70) whose base sits on the terrain at (x, y)."""
    z = float(terrain.height(x, y))
    trunk, r = rng.uniform(1.8, 3.5), rng.uniform(0.12, 0.3)
    rad = rng.uniform(1.3, 3.2)
    rz = rad * rng.uniform(0.8, 1.4)
    b.add("cylinder", (x, y, z - 0.2), (r, r, trunk + 0.2 + 0.5 * rz), TRUNK)
    crown = (x + rng.normal(0, 0.2), y + rng.normal(0, 0.2), z + trunk + 0.8 * rz)
    b.add("sphere", crown, (rad * rng.uniform(0.85, 1.15), rad * rng.uniform(0.85, 1.15), rz), VEGETATION)


def add_buildings(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, p: SimParams,
                   rng: np.random.Generator, lot: Callable[..., Lot] | None = None) -> None:
    """Two rows of lots per block, one facing each long side; each lot a building or a yard (the
    town's _GridLot, or `lot`, called with _GridLot's arguments, for another world family's)."""
    make = lot or _GridLot
    inset = grid.road_half + grid.sidewalk
    for i in range(len(grid.xs) - 1):
        for j in range(len(grid.ys) - 1):
            x0, x1, y0, y1 = grid.xs[i] + inset, grid.xs[i + 1] - inset, grid.ys[j] + inset, grid.ys[j + 1] - inset
            along_x = (x1 - x0) >= (y1 - y0)
            a0, a1, b0, b1 = (x0, x1, y0, y1) if along_x else (y0, y1, x0, x1)
            for side in (0, 1):
                for span in lot_spans(rng, p, a0, a1):
                    make(b, terrain, p, rng, span, (b0, b1), side, along_x).fill()


def lot_spans(rng: np.random.Generator, p: SimParams, a0: float, a1: float) -> Iterator[tuple[float, float]]:
    """A row of lots along [a0, a1] (m): (start, end) of each, lot_min_m to lot_max_m wide, the last one
    widened to the end when less than 6 m would be left. Drawn lazily: the caller may draw from rng
    between lots (the town fills each before the next is drawn)."""
    cut = a0
    while a1 - cut > 6.0:
        w = rng.uniform(p.lot_min_m, p.lot_max_m)
        w = a1 - cut if a1 - cut - w < 6.0 else w
        yield cut, cut + w
        cut += w


class Lot:
    """One lot: `a` runs along the street over [a0, a1], `d` is depth from the front line (0) to `half`
    (metres). A subclass places it in the world with xy (lot -> world coordinates) and put (a box)."""

    def __init__(self, b: MeshBuilder, terrain: HeightField, p: SimParams, rng: np.random.Generator,
                 a_span: tuple[float, float], half: float):
        self.b, self.terrain, self.p, self.rng = b, terrain, p, rng
        self.a0, self.a1 = a_span
        self.half = half

    def xy(self, a: float, d: float) -> tuple[float, float]:
        raise NotImplementedError

    def put(self, a: float, d: float, z: float, sa: float, sd: float, h: float, label: int) -> None:
        """Box centred at (a, d) with extent sa along the street, sd in depth, height h from z."""
        raise NotImplementedError

    def fill(self) -> None:
        if self.rng.random() < self.p.building_probability and self.half > 7.0:
            self.building()
        else:
            self.yard()

    def building(self) -> None:
        rng, width = self.rng, self.a1 - self.a0
        setback = rng.uniform(0.3, 4.0)
        depth = (self.half - setback - 0.5) * rng.uniform(0.45, 1.0)
        g0, g1 = rng.uniform(0, min(3.0, width / 4), 2)
        w, ac = width - g0 - g1, self.a0 + g0 + (width - g0 - g1) / 2
        h = np.exp(rng.uniform(np.log(self.p.building_min_height_m), np.log(self.p.building_max_height_m)))
        corners = [self.xy(a, d) for a in (ac - w / 2, ac + w / 2) for d in (setback, setback + depth)]
        zs = [float(self.terrain.height(x, y)) for x, y in corners]
        zb, hb = min(zs) - 0.5, h + max(zs) - min(zs) + 0.5
        self.put(ac, setback + depth / 2, zb, w, depth, hb, BUILDING)
        if rng.random() < 0.35 and w > 8 and depth > 8:  # set-back upper storeys
            ins, side_in = rng.uniform(1.5, 4.0), rng.uniform(0.5, 3.0)
            self.put(ac, setback + ins + (depth - ins) / 2, zb + hb, w - 2 * side_in, depth - ins,
                     rng.uniform(3.0, 8.0), BUILDING)
        if rng.random() < 0.3 and setback > 1.5:  # porch or bay window
            pr = rng.uniform(0.8, min(2.0, setback - 0.3))
            self.put(ac + rng.uniform(-0.3, 0.3) * w, setback - pr / 2, zb, rng.uniform(0.2, 0.5) * w, pr,
                     rng.uniform(3.0, min(hb, 8.0)), BUILDING)
        elif rng.random() < 0.3 and setback > 1.1:  # balconies, one slab per floor
            floor = rng.uniform(2.8, 3.5)
            for k in range(1, min(int(h / floor), 8)):
                self.put(ac, setback - 0.5, zb + 0.5 + k * floor, 0.6 * w, 1.0, 0.15, BUILDING)

    def yard(self) -> None:
        rng, width = self.rng, self.a1 - self.a0
        ac, z = (self.a0 + self.a1) / 2, float(self.terrain.height(*self.xy((self.a0 + self.a1) / 2, 1.0)))
        for _ in range(rng.integers(0, 4)):
            add_tree(self.b, self.terrain, rng, *self.xy(rng.uniform(self.a0 + 1, self.a1 - 1),
                                                         rng.uniform(2.0, max(self.half - 2.0, 2.5))))
        r = rng.random()
        if r < 0.6:
            self.put(ac, rng.uniform(0.2, 0.8), z - 0.2, width - 0.4, 0.05, rng.uniform(1.0, 2.0), FENCE)
        elif r < 0.8:
            self.put(ac, 0.8, z - 0.2, width - 0.6, 0.8, rng.uniform(0.9, 1.6), VEGETATION)  # hedge
        if rng.random() < 0.5:
            self.put(self.a0 + 0.1, self.half / 2, z - 0.2, 0.05, self.half - 1.0, rng.uniform(1.0, 2.0), FENCE)


class _GridLot(Lot):
    """A lot of the town: streets axis-aligned, depth up to half the block."""

    def __init__(self, b: MeshBuilder, terrain: Terrain, p: SimParams, rng: np.random.Generator,
                 a_span: tuple[float, float], b_span: tuple[float, float], side: int, along_x: bool):
        super().__init__(b, terrain, p, rng, a_span, (b_span[1] - b_span[0]) / 2)
        self.along_x = along_x
        self.front, self.sign = (b_span[0], 1.0) if side == 0 else (b_span[1], -1.0)

    def xy(self, a: float, d: float) -> tuple[float, float]:
        bb = self.front + self.sign * d
        return (a, bb) if self.along_x else (bb, a)

    def put(self, a: float, d: float, z: float, sa: float, sd: float, h: float, label: int) -> None:
        size = (sa, sd, h) if self.along_x else (sd, sa, h)
        self.b.add("box", (*self.xy(a, d), z), size, label)


def add_street_light(b: MeshBuilder, rng: np.random.Generator, base: tuple[float, float, float],
                     arm_xy: tuple[float, float], arm_yaw: float) -> None:
    """A lamp post (80) standing at base (x, y, ground z) with its arm (80) over arm_xy, turned by arm_yaw (rad)."""
    h = rng.uniform(6.0, 9.0)
    b.add("cylinder", base, (0.12, 0.12, h), POLE)
    b.add("box", (*arm_xy, base[2] + h - 0.2), (1.6, 0.15, 0.15), POLE, arm_yaw)


def add_sign(b: MeshBuilder, rng: np.random.Generator, base: tuple[float, float, float], yaw: float) -> None:
    """A sign post (80) at base (x, y, ground z) with its plate (81) facing along yaw (rad)."""
    x, y, z = base
    b.add("cylinder", (x, y, z), (0.04, 0.04, 2.8), POLE)
    b.add("box", (x, y, z + 2.1), (0.04, rng.uniform(0.5, 0.9), 0.7), SIGN, yaw)


def draw_parked_car(rng: np.random.Generator, heading: float) -> tuple[float, float, float]:
    """(length m, width m, yaw rad) of a car parked along a street of `heading` (rad): either way round, a
    little askew."""
    length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95)
    return length, width, heading + np.pi * (rng.random() < 0.5) + rng.normal(0, 0.03)


def street_sides(grid: StreetGrid):
    """(axis, side, origin on the centreline, unit direction, outward unit normal, length) of every
    sidewalk segment: axis 0 for streets along y, 1 along x; side -1 or +1 of the centreline."""
    inset = grid.road_half + grid.sidewalk
    for axis, (along, across) in enumerate(((grid.ys, grid.xs), (grid.xs, grid.ys))):
        u = np.array([0.0, 1.0]) if axis == 0 else np.array([1.0, 0.0])
        for c in across:
            for lo, hi in zip(along[:-1], along[1:]):
                o = np.array([c, lo + inset]) if axis == 0 else np.array([lo + inset, c])
                for sgn in (-1.0, 1.0):
                    yield axis, sgn, o, u, sgn * u[::-1], hi - lo - 2 * inset


# Where sidewalk furniture stands, m from the road's edge (outward): street lights (their arm reaching
# back over the road to LIGHT_ARM_M), signs, street trees (this fraction of the sidewalk's width) and
# parked cars' centres (on the road).
LIGHT_M, LIGHT_ARM_M, SIGN_M, TREE_SIDEWALK_FRACTION, PARKED_CAR_M = 0.4, -0.4, 0.3, 0.65, -1.1


def furnish_sidewalk(rng: np.random.Generator, p: SimParams, length: float, heading: float,
                     light: Callable[[float], None], sign: Callable[[float], None], tree: Callable[[float], None],
                     car: Callable[[float, float, float, float], None]) -> None:
    """The street furniture of one sidewalk `length` m long, the town's rules (every world's): calls
    light(a), sign(a) and tree(a) for one at a m along it, and car(a, length, width, yaw) for a parked
    car from a (m) on, its yaw drawn about `heading` (rad). The callbacks place them (and may draw from
    rng); the draws of the rules come between them in one fixed order."""
    a = rng.uniform(2.0, p.pole_spacing_m)
    while a < length - 2.0:
        light(a)
        a += p.pole_spacing_m * rng.uniform(0.7, 1.3)
    for a in (1.0, length - 1.0):
        if rng.random() < p.sign_probability:
            sign(a)
    if rng.random() < p.street_tree_probability:
        a = rng.uniform(3.0, 8.0)
        while a < length - 3.0:
            tree(a)
            a += rng.uniform(7.0, 14.0)
    if rng.random() < p.parking_side_probability:
        a = rng.uniform(6.0, 10.0)
        while a < length - 6.0:
            car_len, car_w, yaw = draw_parked_car(rng, heading)
            car(a, car_len, car_w, yaw)
            a += car_len + rng.uniform(0.8, 2.5)


def furnish_side(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, p: SimParams, rng: np.random.Generator,
                 o: np.ndarray, u: np.ndarray, n: np.ndarray, length: float, slots: list) -> None:
    """Street lights, signs, street trees and parked-car slots (appended to slots) along one sidewalk segment."""
    rh = grid.road_half

    def at(a: float, lat: float) -> tuple[float, float, float]:
        x, y = o + a * u + lat * n
        return x, y, float(terrain.height(x, y))

    def light(a: float) -> None:
        add_street_light(b, rng, at(a, rh + LIGHT_M), at(a, rh + LIGHT_ARM_M)[:2], np.arctan2(n[1], n[0]))

    def sign(a: float) -> None:
        add_sign(b, rng, at(a, rh + SIGN_M), np.arctan2(u[1], u[0]))

    def tree(a: float) -> None:
        add_tree(b, terrain, rng, *at(a, rh + TREE_SIDEWALK_FRACTION * grid.sidewalk)[:2])

    def car(a: float, car_len: float, car_w: float, yaw: float) -> None:
        slots.append((*at(a + car_len / 2, rh + PARKED_CAR_M), yaw, car_len, car_w))

    furnish_sidewalk(rng, p, length, np.arctan2(u[1], u[0]), light, sign, tree, car)


def add_street_furniture(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, p: SimParams,
                          rng: np.random.Generator) -> np.ndarray:
    """Street lights, signs, street trees along every sidewalk and trees in the margin; returns car slots (S,6)."""
    slots: list = []
    for _, _, o, u, n, length in street_sides(grid):
        furnish_side(b, grid, terrain, p, rng, o, u, n, length, slots)
    add_margin_trees(b, grid, terrain, p, rng)
    return np.array(slots, dtype=float).reshape(-1, 6)


def add_margin_trees(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, p: SimParams,
                      rng: np.random.Generator) -> None:
    """Scattered trees in the open land around the town, off the roads."""
    m, keep_off = p.margin_m, grid.road_half + grid.sidewalk + 1.0
    for _ in range(p.margin_trees):
        x = rng.uniform(grid.xs[0] - m, grid.xs[-1] + m)
        y = rng.uniform(grid.ys[0] - m, grid.ys[-1] + m)
        inside = grid.xs[0] < x < grid.xs[-1] and grid.ys[0] < y < grid.ys[-1]
        if not inside and min(street_dist(x, grid.xs), street_dist(y, grid.ys)) > keep_off:
            add_tree(b, terrain, rng, x, y)


@dataclass
class World:
    """The static town mesh plus parked-car slots (S,6): x, y, z, yaw, length, width (m, rad)."""

    grid: StreetGrid
    terrain: Terrain
    static: Mesh
    car_slots: np.ndarray

    def cars(self, present: np.ndarray) -> Mesh:
        """Mesh of the slots where present (S,) bool is set; instance id = slot index + 1."""
        k = np.flatnonzero(present)
        return car_mesh(self.car_slots[k], CAR, k + 1)
