"""Drive passes through a place, with traffic: the input of the local-map comparison.

A pass drives the route of a `PlaceWorld` from `warmup_m + window_m/2` before a place to
`window_m/2` after it, one scan every `step_m` (about 10 Hz at town speed), sensor turned by the
cell's heading. Moving cars share the road: oncoming ones in the other lane and ones ahead in the
same lane at about the ego's speed, the case that leaves a trail in plain accumulation. They are
labelled SemanticKITTI moving-car (252), so the `labels` segmenter sees them as dynamic.

Scans are ray-cast against the static town with its parked cars and, separately, a small scene of
the moving cars at that scan's time (nearest hit wins), so the town's BVH is built once per pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.simulation.mesh import car_mesh

MOVING_CAR = 252  # SemanticKITTI "moving-car"


@dataclass
class DriveScan:
    """One scan of a pass: T_world_sensor (4,4) ground truth, points (N,3) sensor frame,
    labels (N,) uint32 SemanticKITTI ids."""

    T_world_sensor: np.ndarray
    points: np.ndarray
    labels: np.ndarray


@dataclass
class Traffic:
    """Moving cars of one pass: arc position at t=0 (m), speed along the route (m/s, negative:
    oncoming), left offset from the ego's lane (m), size (K,2) length, width."""

    s0: np.ndarray
    speed: np.ndarray
    left: np.ndarray
    size: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, s_start: float, span_m: float, ego_speed: float, cars: int,
             other_lane_m: float) -> "Traffic":
        """`cars` moving cars: up to two ahead of the ego in its lane (gaps from 8 and 38 m at the
        start, speed +-15% of the ego's), the rest oncoming anywhere along the pass."""
        n_ahead = min(2, cars // 2)
        n_on = cars - n_ahead
        s0 = np.concatenate([rng.uniform(s_start, s_start + span_m + 40.0, n_on),
                             s_start + 8.0 + 30.0 * np.arange(n_ahead) + rng.uniform(0.0, 10.0, n_ahead)])
        speed = np.concatenate([-rng.uniform(6.0, 12.0, n_on), ego_speed * rng.uniform(0.85, 1.15, n_ahead)])
        left = np.concatenate([np.full(n_on, other_lane_m), np.zeros(n_ahead)])
        return cls(s0, speed, left, _car_sizes(rng, cars))

    def slots(self, route, t: float, mount_height: float) -> np.ndarray:
        """(K,6) car slots at time t (s) on the route (cars off either end are dropped)."""
        return slots_on_route(route, self.s0 + self.speed * t, self.left, self.speed < 0, self.size, mount_height)


def _car_sizes(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(3.9, 4.9, n), rng.uniform(1.7, 1.95, n)])


def slots_on_route(route, s: np.ndarray, left: np.ndarray, oncoming: np.ndarray, size: np.ndarray,
                   mount_height: float, keep: np.ndarray | None = None) -> np.ndarray:
    """(K,6) slots (x, y, z ground, yaw, length, width) of cars at arc lengths s on the route, left
    metres to the left of it, facing back along it where oncoming; cars off either end (or not in
    `keep`) are dropped."""
    ok = (s > route.s[0] + 3.0) & (s < route.s[-1] - 3.0)
    if keep is not None:
        ok &= keep
    if not ok.any():
        return np.zeros((0, 6))
    T = route.pose_at_arc(s[ok])
    pos = T[:, :3, 3] + T[:, :3, 1] * left[ok, None]
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0]) + np.where(oncoming[ok], np.pi, 0.0)
    return np.column_stack([pos[:, 0], pos[:, 1], pos[:, 2] - mount_height, yaw, size[ok]])


class RouteTraffic:
    """Moving cars for a whole simulated sequence (SimParams.traffic_cars): up to two in the ego's
    lane ahead of it (gaps breathing between about 9 and 70 m, never overlapping), the rest
    oncoming in the other lane, spread along the route and driving it backwards at 6-12 m/s."""

    def __init__(self, route, p, seed: int):
        rng = np.random.default_rng([seed, 11])
        n = p.traffic_cars
        self.route, self.mount = route, p.mount_height_m
        self.n_ahead = min(2, n // 2)
        self.n_on = n - self.n_ahead
        length, duration = float(route.s[-1]), float(route.duration)
        self.v_on = rng.uniform(6.0, 12.0, self.n_on)
        self.s_on = rng.uniform(0.0, length + self.v_on * duration)
        self.gap0 = 15.0 + 30.0 * np.arange(self.n_ahead) + rng.uniform(0.0, 5.0, self.n_ahead)
        self.gap_amp = rng.uniform(3.0, 6.0, self.n_ahead)
        self.omega = 2 * np.pi / rng.uniform(20.0, 40.0, self.n_ahead)
        self.phase = rng.uniform(0.0, 2 * np.pi, self.n_ahead)
        self.size = _car_sizes(rng, n)
        self.left = np.concatenate([np.full(self.n_on, 2.0 * p.lane_offset_m), np.zeros(self.n_ahead)])
        self.oncoming = np.arange(n) < self.n_on

    def slots(self, t: float, near_m: float = 90.0) -> np.ndarray:
        """(K,6) slots of the moving cars within near_m of arc from the ego at sequence time t (s)."""
        r = self.route
        s_ego = float(np.interp(t + r.t0, r.t, r.s))
        s = np.concatenate([self.s_on - self.v_on * t,
                            s_ego + self.gap0 + self.gap_amp * np.sin(self.omega * t + self.phase)])
        return slots_on_route(r, s, self.left, self.oncoming, self.size, self.mount, np.abs(s - s_ego) < near_m)


def with_traffic(static_scene, slots: np.ndarray):
    """The scene to cast one scan into: the static scene, plus the moving cars at `slots` if any."""
    from slam.simulation.sensor import LabelledScene

    if len(slots) == 0:
        return static_scene
    return _Merged(static_scene, LabelledScene([car_mesh(slots, MOVING_CAR, 1000 + np.arange(len(slots)))]))


def drive_pass(world, static_scene, s_centre: float, rng: np.random.Generator, turn_deg: float = 0.0, *,
               window_m: float = 20.0, warmup_m: float = 10.0, step_m: float = 1.0, cars: int = 6,
               ego_speed: float = 9.5) -> list[DriveScan]:
    """Scans from s_centre - window/2 - warmup to s_centre + window/2 (arc metres) every step_m.

    world: a PlaceWorld; static_scene: its `scene(cars)` of the pass. The centre scan is the one
    at index `centre_index(window_m, warmup_m, step_m)`.
    """
    arcs = s_centre + np.arange(-window_m / 2 - warmup_m, window_m / 2 + 1e-9, step_m)
    p = world.params
    traffic = Traffic.draw(rng, float(arcs[0]), float(arcs[-1] - arcs[0]), ego_speed, cars,
                           2.0 * p.lane_offset_m)
    out = []
    for k, s in enumerate(arcs):
        t = k * step_m / ego_speed
        T = world.pose(float(s), turn_deg)
        scene = with_traffic(static_scene, traffic.slots(world.route, t, p.mount_height_m))
        scan = world.lidar.scan(scene, lambda times, T=T: np.repeat(T[None], len(times), axis=0), 0.0, rng)
        out.append(DriveScan(T, scan.points.astype(np.float64), scan.labels))
    return out


def centre_index(window_m: float = 20.0, warmup_m: float = 10.0, step_m: float = 1.0) -> int:
    """Index of the scan at the place in a `drive_pass` list."""
    return int(round((window_m / 2 + warmup_m) / step_m))


class _Merged:
    """The static scene and the moving cars cast as one, nearest hit wins (Lidar.scan's interface).
    Geometry ids of the moving scene are offset by _MOVING_ID so that `lookup` can tell them apart."""

    def __init__(self, static, moving):
        self.static, self.moving = static, moving

    def cast(self, rays: np.ndarray):
        a, b = self.static.cast(rays), self.moving.cast(rays)
        m = b[0] < a[0]
        gid = np.where(m, b[1].astype(np.int64) + _MOVING_ID, a[1].astype(np.int64))
        return np.where(m, b[0], a[0]), gid, np.where(m, b[2], a[2]), np.where(m[:, None], b[3], a[3])

    def lookup(self, geometry_ids: np.ndarray, primitive_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        moving = geometry_ids >= _MOVING_ID
        labels = np.empty(len(geometry_ids), np.uint32)
        instances = np.empty(len(geometry_ids), np.uint32)
        for scene, sel, gid in ((self.static, ~moving, geometry_ids), (self.moving, moving, geometry_ids - _MOVING_ID)):
            if sel.any():
                labels[sel], instances[sel] = scene.lookup(gid[sel], primitive_ids[sel])
        return labels, instances


_MOVING_ID = 1 << 40
