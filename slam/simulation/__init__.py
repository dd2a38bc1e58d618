"""Synthetic KITTI-layout sequences: a procedural town, a looping drive and a ray-cast 64-beam LiDAR.

`simulate(out, seed)` writes OUT/sequences/00/{velodyne,labels,calib.txt,times.txt,world.json} and
OUT/poses/00.txt (left-camera frame, as KITTI) and returns the sequence folder.

SimParams.world picks the world: the town (default), or one of the perceptual-aliasing worlds of
aliasing.py (repeated blocks, long plain corridors, an open car park); each of those fills in its own
defaults (WORLD_PRESETS) for the fields not given.
"""
from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from slam.simulation.params import WORLD_PRESETS, SimParams, WorldKind

log = logging.getLogger(__name__)

def simulate(output_dir: Path, seed: int = 0, *, num_scans: int | None = None, params: SimParams | None = None,
             progress: Callable[[int, int], None] | None = None) -> Path:
    """Write (or reuse) a synthetic KITTI-layout sequence and return OUT/sequences/00.

    The same seed and params give byte-identical files. If the folder already holds a complete
    sequence for the same seed, params and length, nothing is regenerated; an interrupted run keeps
    the scans it finished. progress(done, total) is called after every scan.
    """
    from slam.simulation.drive import RouteTraffic, with_traffic
    from slam.simulation.route import plan_route
    from slam.simulation.sensor import Lidar, LabelledScene
    from slam.simulation.world import build_world
    from slam.simulation.writer import KittiWriter

    params = params or SimParams()
    n = int(num_scans or params.num_scans)
    writer = KittiWriter(Path(output_dir), seed, params, n)
    if writer.is_complete():
        log.info("reusing complete synthetic sequence in %s", writer.sequence_dir)
        return writer.sequence_dir
    world = build_world(params, seed)
    route = plan_route(world, params, seed, n)
    stamps = np.arange(n) / params.scan_rate_hz
    writer.begin(stamps, route.pose_at(stamps))
    lidar, presence = Lidar(params), route.car_presence(world, params, seed)
    traffic = RouteTraffic(route, params, seed) if params.traffic_cars else None

    @lru_cache(maxsize=1)  # the parked cars change with the epoch: the scene is rebuilt then (cheap)
    def parked(epoch: int) -> LabelledScene:
        return LabelledScene([world.static, world.cars(presence[epoch])])

    def cast(k: int):
        scene = parked(route.epoch_of(stamps[k]))
        cast_into = scene if traffic is None else with_traffic(scene, traffic.slots(stamps[k]))
        return lidar.scan(cast_into, route.pose_at, stamps[k], np.random.default_rng([seed, 1, k]))

    return writer.write_scans(cast, progress)


__all__ = ["SimParams", "WORLD_PRESETS", "WorldKind", "simulate"]
