"""World families other than the town: a vegetated suburb and an industrial estate.

Both lay out a StreetGrid, so the town's route planner (route.py) drives them with the same explore /
revisit pattern, but what stands along the streets is built by other rules, so that a descriptor
trained on one family can be measured on another:

- suburb: narrow streets, detached low houses set far back behind front gardens, stepped roofs,
  garages, hedges and low fences on most lot fronts and fences between lots, many garden trees and
  bushes (vegetation dominates the view), hilly ground, few parked cars.
- industrial: wide arterial roads, long warehouses with loading docks and roof plant, silos and
  tanks, container stacks in yards, tall fences along the lot fronts with gate gaps, power-line
  poles, few trees, long vehicles (trucks, vans) parked along the kerb.

Every seed also draws its own style (setbacks, heights, densities) from wide ranges, so one family
is not one look. World frame and labels as world.py; the presets are in params.WORLD_PRESETS.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from slam.simulation.ground import StreetGrid, Terrain, add_ground, town_layout
from slam.simulation.mesh import BUILDING, FENCE, OTHER_STRUCTURE, POLE, VEGETATION, MeshBuilder
from slam.simulation.town import World, _GridLot, add_buildings, add_margin_trees, add_tree, furnish_side, street_sides

if TYPE_CHECKING:
    from slam.simulation.params import SimParams


def build_family_world(params: SimParams, seed: int) -> World:
    """The suburb or industrial world of `seed` (params.world)."""
    rng = np.random.default_rng([seed, 0])
    grid, terrain = town_layout(params, rng)
    lot = {"suburb": _SuburbLot, "industrial": _IndustrialLot}[params.world]
    style = lot.draw_style(np.random.default_rng([seed, 11]))
    b = MeshBuilder()
    add_ground(b, grid, terrain, params)
    add_buildings(b, grid, terrain, params, rng, lambda *args: lot(*args, style))
    slots: list = []
    for _, _, o, u, n, length in street_sides(grid):
        furnish_side(b, grid, terrain, params, rng, o, u, n, length, slots)
    if params.world == "industrial":
        _add_power_line(b, grid, terrain, rng)
        _lengthen_vehicles(slots, rng, style["truck_share"])
    add_margin_trees(b, grid, terrain, params, rng)
    return World(grid, terrain, b.build(), np.array(slots, dtype=float).reshape(-1, 6))


class _FamilyLot(_GridLot):
    """A _GridLot with a per-world style dict (drawn once per seed by draw_style)."""

    def __init__(self, b, terrain, p, rng, a_span, b_span, side, along_x, style: dict):
        super().__init__(b, terrain, p, rng, a_span, b_span, side, along_x)
        self.style = style

    @staticmethod
    def draw_style(rng: np.random.Generator) -> dict:
        raise NotImplementedError

    def ground_z(self, a: float, d: float) -> float:
        return float(self.terrain.height(*self.xy(a, d)))

    def block(self, a: float, d: float, sa: float, sd: float, h: float, label: int) -> None:
        """A box standing on the terrain at (a, d), sunk 0.3 m so that slopes leave no gap."""
        self.put(a, d, self.ground_z(a, d) - 0.3, sa, sd, h + 0.3, label)


class _SuburbLot(_FamilyLot):
    @staticmethod
    def draw_style(rng: np.random.Generator) -> dict:
        return {"setback": (rng.uniform(3.0, 6.0), rng.uniform(7.0, 13.0)), "hedge": rng.uniform(0.25, 0.6),
                "front_fence": rng.uniform(0.1, 0.35), "side_fence": rng.uniform(0.4, 0.9),
                "trees": rng.uniform(1.0, 4.0), "bushes": rng.uniform(1.0, 5.0), "storeys": rng.uniform(1.0, 2.2),
                "park": rng.uniform(0.05, 0.2)}

    def fill(self) -> None:
        rng, s = self.rng, self.style
        width = self.a1 - self.a0
        if rng.random() < s["park"] or width < 9.0 or self.half < 12.0:
            self.park()
        else:
            self.house()
        self.garden()

    def house(self) -> None:
        rng, s, width = self.rng, self.style, self.a1 - self.a0
        setback = rng.uniform(*s["setback"])
        w = min(width - 3.0, rng.uniform(8.0, 15.0))
        depth = min(self.half - setback - 2.0, rng.uniform(8.0, 13.0))
        if depth < 5.0:
            return self.park()
        ac = self.a0 + 1.5 + w / 2 + rng.uniform(0, max(width - 3.0 - w, 0.0))
        h = 2.8 * max(1.0, rng.normal(s["storeys"], 0.4))
        z = min(self.ground_z(ac + sa * w / 2, setback + sd * depth) for sa in (-1, 1) for sd in (0, 1)) - 0.3
        self.put(ac, setback + depth / 2, z, w, depth, h + 0.3, BUILDING)
        # a stepped (hip-roof-like) top: shrinking slabs
        for k in range(1, int(rng.integers(2, 5))):
            shrink = 1.0 - 0.22 * k
            self.put(ac, setback + depth / 2, z + h + 0.3 + 0.5 * (k - 1), w * shrink, depth * shrink, 0.5, BUILDING)
        if rng.random() < 0.5:  # a garage or shed beside the house
            gw = rng.uniform(3.0, 6.0)
            ga = ac + (w / 2 + gw / 2 + 0.3) * (1 if rng.random() < 0.5 else -1)
            if self.a0 + gw / 2 < ga < self.a1 - gw / 2:
                self.block(ga, setback + rng.uniform(0.0, 3.0) + 3.0, gw, 6.0, rng.uniform(2.4, 3.2), BUILDING)

    def park(self) -> None:
        rng = self.rng
        for _ in range(int(rng.integers(2, 7))):
            add_tree(self.b, self.terrain, rng, *self.xy(rng.uniform(self.a0 + 1, self.a1 - 1),
                                                         rng.uniform(2.0, max(self.half - 2.0, 2.5))))

    def garden(self) -> None:
        rng, s, width = self.rng, self.style, self.a1 - self.a0
        ac = (self.a0 + self.a1) / 2
        r = rng.random()
        if r < s["hedge"]:
            self.block(ac, rng.uniform(0.4, 1.0), width - rng.uniform(0.3, 3.5), rng.uniform(0.6, 1.3),
                       rng.uniform(0.8, 2.2), VEGETATION)
        elif r < s["hedge"] + s["front_fence"]:
            self.block(ac, 0.3, width - 3.0, 0.05, rng.uniform(0.8, 1.3), FENCE)
        if rng.random() < s["side_fence"]:
            self.block(self.a0 + 0.1, self.half / 2 + 1.0, 0.05, self.half - 2.0, rng.uniform(1.2, 1.9), FENCE)
        for _ in range(rng.poisson(s["trees"])):
            add_tree(self.b, self.terrain, rng, *self.xy(rng.uniform(self.a0 + 1, self.a1 - 1),
                                                         rng.uniform(1.5, max(self.half - 1.5, 2.0))))
        for _ in range(rng.poisson(s["bushes"])):  # bushes: low round crowns on the ground
            a, d = rng.uniform(self.a0 + 0.5, self.a1 - 0.5), rng.uniform(1.0, max(self.half - 1.0, 1.5))
            rad = rng.uniform(0.4, 1.3)
            x, y = self.xy(a, d)
            self.b.add("sphere", (x, y, self.ground_z(a, d) + 0.6 * rad), (rad, rad * rng.uniform(0.7, 1.3),
                                                                             0.8 * rad), VEGETATION)


class _IndustrialLot(_FamilyLot):
    @staticmethod
    def draw_style(rng: np.random.Generator) -> dict:
        return {"setback": (rng.uniform(2.0, 8.0), rng.uniform(10.0, 25.0)), "fence": rng.uniform(0.4, 0.9),
                "yard": rng.uniform(0.2, 0.45), "tanks": rng.uniform(0.1, 0.4), "containers": rng.uniform(0.3, 0.8),
                "truck_share": rng.uniform(0.3, 0.7)}

    def fill(self) -> None:
        rng, s = self.rng, self.style
        if rng.random() < s["yard"] or self.half < 15.0:
            self.yard_lot()
        else:
            self.warehouse()
        if rng.random() < s["fence"]:
            self.front_fence()

    def warehouse(self) -> None:
        rng, s, width = self.rng, self.style, self.a1 - self.a0
        setback = rng.uniform(*s["setback"])
        depth = (self.half - setback - 1.0) * rng.uniform(0.6, 1.0)
        if depth < 10.0:
            return self.yard_lot()
        g = rng.uniform(1.0, min(6.0, width / 5))
        w, ac = width - 2 * g, (self.a0 + self.a1) / 2
        h = rng.uniform(6.0, 16.0)
        z = min(self.ground_z(ac + sa * w / 2, setback + sd * depth) for sa in (-1, 1) for sd in (0, 1)) - 0.5
        self.put(ac, setback + depth / 2, z, w, depth, h + 0.5, BUILDING)
        for _ in range(int(rng.integers(0, 4))):  # loading docks on the front
            self.put(ac + rng.uniform(-0.4, 0.4) * w, setback - 1.0, z, rng.uniform(3.0, 5.0), 2.0, 1.7, BUILDING)
        for _ in range(int(rng.integers(0, 5))):  # roof plant
            self.put(ac + rng.uniform(-0.4, 0.4) * w, setback + depth * rng.uniform(0.2, 0.8), z + h + 0.5,
                     rng.uniform(1.5, 4.0), rng.uniform(1.5, 4.0), rng.uniform(1.0, 2.5), OTHER_STRUCTURE)
        if rng.random() < s["tanks"] and setback > 7.0:  # a silo or tank in front
            r = rng.uniform(1.5, min(4.0, setback / 2 - 0.5))
            x, y = self.xy(ac + rng.uniform(-0.3, 0.3) * w, setback / 2)
            self.b.add("cylinder", (x, y, self.ground_z(ac, setback / 2) - 0.3), (r, r, rng.uniform(5.0, 15.0)),
                       BUILDING)

    def yard_lot(self) -> None:
        """An open yard: container stacks in rows, or a few tanks, a light tower and a tree or two."""
        rng, s, width = self.rng, self.style, self.a1 - self.a0
        if rng.random() < s["containers"]:
            length = 6.1 if rng.random() < 0.5 else 12.2
            rows = int(rng.integers(1, 4))
            for r in range(rows):
                d = rng.uniform(4.0, 8.0) + r * rng.uniform(5.0, 8.0)
                if d > self.half - 3.0:
                    break
                a = self.a0 + 1.5
                while a + length < self.a1 - 1.5:
                    if rng.random() < 0.8:
                        stack = int(rng.integers(1, 4))
                        self.block(a + length / 2, d, length, 2.44, 2.6 * stack, OTHER_STRUCTURE)
                    a += length + rng.uniform(0.2, 3.0)
        else:
            for _ in range(int(rng.integers(1, 4))):
                a = rng.uniform(self.a0 + 4, max(self.a1 - 4, self.a0 + 4.5))
                d = rng.uniform(5.0, max(self.half - 4, 6))
                r = rng.uniform(2.0, 5.0)
                x, y = self.xy(a, d)
                self.b.add("cylinder", (x, y, self.ground_z(a, d) - 0.3), (r, r, rng.uniform(4.0, 12.0)), BUILDING)
        for _ in range(int(rng.integers(0, 3))):
            add_tree(self.b, self.terrain, rng, *self.xy(rng.uniform(self.a0 + 1, self.a1 - 1),
                                                         rng.uniform(2.0, max(self.half - 2.0, 2.5))))
        if width > 20 and rng.random() < 0.4:  # a light tower
            x, y = self.xy((self.a0 + self.a1) / 2, self.half / 2)
            self.b.add("cylinder", (x, y, float(self.terrain.height(x, y))), (0.25, 0.25, rng.uniform(12.0, 20.0)),
                       POLE)

    def front_fence(self) -> None:
        """A tall fence along the lot front with one gate gap (drawn position, 6-10 m wide)."""
        rng, width = self.rng, self.a1 - self.a0
        gap = rng.uniform(6.0, 10.0)
        if width < gap + 4.0:
            self.block((self.a0 + self.a1) / 2, 0.3, width - 0.4, 0.05, rng.uniform(1.8, 2.5), FENCE)
            return
        g0 = rng.uniform(self.a0 + 1.0, self.a1 - 1.0 - gap)
        h = rng.uniform(1.8, 2.5)
        for lo, hi in ((self.a0 + 0.2, g0), (g0 + gap, self.a1 - 0.2)):
            if hi - lo > 0.5:
                self.block((lo + hi) / 2, 0.3, hi - lo, 0.05, h, FENCE)


def _add_power_line(b: MeshBuilder, grid: StreetGrid, terrain: Terrain, rng: np.random.Generator) -> None:
    """Tall wooden-pole power lines (poles with a cross arm) along one side of a few streets."""
    for _, sgn, o, u, n, length in street_sides(grid):
        if sgn < 0 or rng.random() < 0.5:
            continue
        a = rng.uniform(5.0, 20.0)
        while a < length - 5.0:
            x, y = o + a * u + (grid.road_half + grid.sidewalk + 0.8) * n
            z, h = float(terrain.height(x, y)), rng.uniform(9.0, 12.0)
            b.add("cylinder", (x, y, z), (0.15, 0.15, h), POLE)
            b.add("box", (x, y, z + h - 0.6), (0.15, 2.2, 0.12), POLE, float(np.arctan2(u[1], u[0])))
            a += rng.uniform(35.0, 50.0)


def _lengthen_vehicles(slots: list, rng: np.random.Generator, share: float) -> None:
    """Turn a share of the kerb-side cars into vans and trucks, 6-11 m long and 2.2-2.5 m wide, about
    the same centre (a long one may touch its neighbour, as trucks parked nose to tail do)."""
    for k, (x, y, z, yaw, _, _) in enumerate(slots):
        if rng.random() < share:
            slots[k] = (x, y, z, yaw, rng.uniform(6.0, 11.0), rng.uniform(2.2, 2.5))
