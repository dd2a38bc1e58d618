"""Procedural town: street grid, terrain, buildings, street furniture, trees and parked-car slots (or an
aliasing world of aliasing.py: repeated blocks, corridors, a car park).

World frame: metres, z up, streets axis-aligned; street centrelines at x = grid.xs[i] and y = grid.ys[j].
Every triangle carries a SemanticKITTI class id and an instance id (0 for stuff, slot + 1 for cars).
The parts are built in ground.py (streets, terrain), town.py (lots, furniture) and mesh.py (primitives).
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from slam.simulation.ground import add_ground, town_layout
from slam.simulation.mesh import MeshBuilder
from slam.simulation.town import World, add_buildings, add_street_furniture

if TYPE_CHECKING:
    from slam.simulation.params import SimParams

log = logging.getLogger(__name__)


def build_world(params: SimParams, seed: int) -> World:
    """The town for a seed: different seeds give different block sizes, buildings and furniture; or, with
    params.world other than "town", that world family (families.py: suburb, industrial) or aliasing
    world (aliasing.py)."""
    if params.world in ("suburb", "industrial"):
        from slam.simulation.families import build_family_world

        world = build_family_world(params, seed)
        log.info("%s world: %d static triangles, %d car slots", params.world, len(world.static.triangles),
                 len(world.car_slots))
        return world
    if params.world != "town":
        from slam.simulation.aliasing import build_aliasing_world

        world = build_aliasing_world(params, seed)
        log.info("%s world: %d static triangles, %d car slots", params.world, len(world.static.triangles),
                 len(world.car_slots))
        return world
    rng = np.random.default_rng([seed, 0])
    grid, terrain = town_layout(params, rng)
    b = MeshBuilder()
    add_ground(b, grid, terrain, params)
    add_buildings(b, grid, terrain, params, rng)
    slots = add_street_furniture(b, grid, terrain, params, rng)
    world = World(grid, terrain, b.build(), slots)
    log.info("world: %d static triangles, %d car slots", len(world.static.triangles), len(slots))
    return world
