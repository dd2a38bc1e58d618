"""Place recognition worlds: local maps of chosen places, seen again from shifted and turned poses.

A `PlaceWorld` is a synthetic town with its looping route. Places are arc lengths along the route,
kept at least `spacing_m` apart in the plane. The local map of a place is a few ray-cast scans taken
along the road around it (`scan_offsets_m` of arc length), merged in the frame of the centre scan and
voxelised, as a keyframe's local map is in the SLAM run. A query of the same place comes from a
pass with its own parked cars (`pass_cars`) and sensor noise, shifted along the road and turned
about the vertical axis; the ground truth is the pose `local_map` returns.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopclosure.types import LocalMap
from slam import geometry
from slam.simulation.params import SimParams


@dataclass
class PlaceMap:
    """A place's local map and where it was taken: T_world_map (4,4), arc length s (m)."""

    local_map: LocalMap
    T_world_map: np.ndarray
    s: float


class PlaceWorld:
    """The town and route of `seed`, ray-cast without motion distortion at fixed poses.

    azimuth_steps: columns per scan (the SLAM simulator uses 2000; local maps are voxelised, so
    fewer columns change little and cast faster). voxel_size, max_range: as the local map config.
    """

    def __init__(self, seed: int, params: SimParams | None = None, *, num_scans: int | None = None,
                 scan_offsets_m: tuple[float, ...] = (-8.0, -4.0, 0.0, 4.0, 8.0), azimuth_steps: int = 1024,
                 voxel_size: float = 0.3, max_range: float = 60.0):
        from slam.simulation.route import plan_route
        from slam.simulation.sensor import Lidar
        from slam.simulation.world import build_world

        p = (params or SimParams()).model_copy(update={"motion_distortion": False, "azimuth_steps": azimuth_steps})
        self.seed, self.params = seed, p
        self.world = build_world(p, seed)
        self.route = plan_route(self.world, p, seed, int(num_scans or p.num_scans))
        self.lidar = Lidar(p)
        self.offsets = np.asarray(scan_offsets_m, dtype=float)
        self.voxel_size, self.max_range = voxel_size, max_range
        rng = np.random.default_rng([seed, 7])
        self._persistent = rng.random(len(self.world.car_slots)) < p.car_persistent_fraction
        self._base_cars = rng.random(len(self.world.car_slots)) < p.car_occupancy

    @property
    def length(self) -> float:
        return float(self.route.s[-1])

    def choose_places(self, spacing_m: float, margin_m: float = 12.0, max_places: int | None = None) -> np.ndarray:
        """Arc lengths (P,) of places at least spacing_m apart in the plane (revisited stretches of
        road give no second place), margin_m from either end of the route."""
        xy = self.route.xy
        chosen, where = [], np.zeros((0, 2))
        for s in np.arange(margin_m, self.length - margin_m, 1.0):
            p = np.array([np.interp(s, self.route.s, xy[:, 0]), np.interp(s, self.route.s, xy[:, 1])])
            if len(where) == 0 or np.min(np.linalg.norm(where - p, axis=1)) >= spacing_m:
                chosen.append(s)
                where = np.vstack([where, p])
                if max_places is not None and len(chosen) >= max_places:
                    break
        return np.asarray(chosen)

    def pass_cars(self, pass_seed: int) -> np.ndarray:
        """(S,) bool parked cars of one pass: persistent cars stay, the others are drawn again."""
        rng = np.random.default_rng([self.seed, 8, pass_seed])
        fresh = rng.random(len(self.world.car_slots)) < self.params.car_occupancy
        return np.where(self._persistent, self._base_cars, fresh)

    def scene(self, cars: np.ndarray):
        """A ray-casting scene of the static town plus the given parked cars."""
        from slam.simulation.sensor import LabelledScene

        return LabelledScene([self.world.static, self.world.cars(cars)])

    def pose(self, s: float, turn_deg: float = 0.0) -> np.ndarray:
        """(4,4) sensor pose at arc length s, turned by turn_deg about its vertical axis."""
        T = self.route.pose_at_arc(np.array([s]))[0]
        T[:3, :3] = T[:3, :3] @ geometry.rot_z(np.radians(turn_deg))
        return T

    def local_map(self, scene, s: float, rng: np.random.Generator, turn_deg: float = 0.0) -> PlaceMap:
        """Local map at arc length s (sensor turned by turn_deg), from scans at s + offsets."""
        T_map = self.pose(s, turn_deg)
        T_map_world = geometry.inv(T_map)
        chunks, labels = [], []
        for off in self.offsets:
            T_scan = self.pose(s + off, turn_deg)
            scan = self.lidar.scan(scene, lambda t, T=T_scan: np.repeat(T[None], len(t), axis=0), 0.0, rng)
            chunks.append(geometry.transform_points(T_map_world @ T_scan, scan.points.astype(np.float64)))
            labels.append(scan.labels)
        view = chunks[int(np.argmin(np.abs(self.offsets)))].astype(np.float32)
        points, lab = np.concatenate(chunks), np.concatenate(labels)
        near = np.einsum("ij,ij->i", points, points) < self.max_range**2
        points, lab, _ = geometry.voxel_downsample(points, self.voxel_size, lab, rows=near)
        return PlaceMap(LocalMap(points.astype(np.float32), lab.astype(np.uint32), view), T_map, float(s))


def write_place_cache(path, seed: int, *, spacing_m: float = 4.0, passes: int = 3, jitter_m: float = 1.5,
                      params: SimParams | None = None, progress=None, **world_kwargs) -> None:
    """Local maps of every place of world `seed` in `passes` passes, written to an .npz at `path`.

    Each pass has its own parked cars and noise; every map is taken at its place's arc length plus a
    uniform jitter of +-jitter_m and turned by a uniform random heading. Points are stored in
    centimetres (int16) with their SemanticKITTI labels (uint8), and each map's view (its centre
    scan, voxelised as the map is: what a SLAM keyframe map carries); `read_place_cache` reads them
    back. The file is written once, at the end, atomically.
    """
    from pathlib import Path

    path = Path(path)
    world = PlaceWorld(seed, params, **world_kwargs)
    places = world.choose_places(spacing_m)
    rng = np.random.default_rng([seed, 9])
    chunks, labels, xy, yaw, pass_ids, place_ids, sizes = [], [], [], [], [], [], []
    views, view_sizes = [], []
    total, done = passes * len(places), 0
    for k in range(passes):
        scene = world.scene(world.pass_cars(k))
        for i, s in enumerate(places):
            turn = rng.uniform(0.0, 360.0)
            pm = world.local_map(scene, s + rng.uniform(-jitter_m, jitter_m), rng, turn)
            chunks.append(_centimetres(pm.local_map.points))
            labels.append(np.minimum(pm.local_map.labels & 0xFFFF, 255).astype(np.uint8))
            sizes.append(len(pm.local_map.points))
            view = geometry.voxel_downsample(pm.local_map.view.astype(np.float64), world.voxel_size)[0]
            views.append(_centimetres(view))
            view_sizes.append(len(view))
            xy.append(pm.T_world_map[:2, 3])
            yaw.append(np.arctan2(pm.T_world_map[1, 0], pm.T_world_map[0, 0]))
            pass_ids.append(k)
            place_ids.append(i)
            done += 1
            if progress is not None:
                progress(done, total)
    tmp = path.with_name(path.name + ".part.npz")
    np.savez(tmp, points=np.concatenate(chunks), labels=np.concatenate(labels),
             offsets=np.concatenate([[0], np.cumsum(sizes)]), xy=np.array(xy, np.float32),
             yaw=np.array(yaw, np.float32), pass_id=np.array(pass_ids, np.int16),
             place_id=np.array(place_ids, np.int32), seed=seed, view_points=np.concatenate(views),
             view_offsets=np.concatenate([[0], np.cumsum(view_sizes)]))
    tmp.replace(path)


def _centimetres(points: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(points * 100.0), -32767, 32767).astype(np.int16)


def read_place_cache(path):
    """(maps, xy (M,2), yaw (M,), pass_id (M,), place_id (M,)) of a cache file; maps is a list of
    LocalMap in metres with uint32 labels and their views (None in a cache written before views)."""
    with np.load(path) as z:
        pts, lab, off = z["points"], z["labels"], z["offsets"]
        views = [None] * (len(off) - 1)
        if "view_points" in z:
            vp, voff = z["view_points"], z["view_offsets"]
            views = [vp[a:b].astype(np.float32) / 100.0 for a, b in zip(voff[:-1], voff[1:])]
        maps = [LocalMap(pts[a:b].astype(np.float32) / 100.0, lab[a:b].astype(np.uint32), view)
                for a, b, view in zip(off[:-1], off[1:], views)]
        return maps, z["xy"], z["yaw"], z["pass_id"], z["place_id"]
