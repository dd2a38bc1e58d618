"""The drive: a no-U-turn walk on the street grid with scheduled revisits, smoothed into a trajectory.

Revisit kinds: the same street in the same direction (changing to the lane on the left half way),
in the opposite direction (the other side of the road), and in the same direction one lane left.
Poses are of the LiDAR in the world frame (x forward, y left, z up), following the terrain in height,
pitch and roll.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import gaussian_filter1d

if TYPE_CHECKING:
    from slam.simulation.params import SimParams
    from slam.simulation.ground import Terrain
    from slam.simulation.town import World

log = logging.getLogger(__name__)
DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))  # east, north, west, south in grid steps
DS = 0.1  # trajectory sample spacing, m


@dataclass
class Route:
    """Trajectory samples: arc length s (M,) m, route time t (M,) s, xy (M,2) m, yaw (M,) rad (unwrapped).

    Sequence time 0 is route time t0. epoch_starts (E,): sequence seconds at which each visit epoch
    (a new set of parked cars) begins; the first is 0.
    """

    s: np.ndarray
    t: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    terrain: Terrain
    mount_height: float
    t0: float
    epoch_starts: np.ndarray

    @property
    def duration(self) -> float:
        """Sequence seconds the trajectory covers."""
        return float(self.t[-1] - self.t0)

    def pose_at(self, times: np.ndarray) -> np.ndarray:
        """(K,4,4) sensor poses in the world at sequence times (K,) seconds (clamped to the route)."""
        return self.pose_at_arc(np.interp(np.asarray(times, dtype=float) + self.t0, self.t, self.s))

    def pose_at_arc(self, s: np.ndarray) -> np.ndarray:
        """(K,4,4) sensor poses in the world at arc lengths (K,) metres along the route (clamped)."""
        s = np.clip(np.asarray(s, dtype=float), self.s[0], self.s[-1])
        x, y = np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])
        yaw = np.interp(s, self.s, self.yaw)
        gx, gy = self.terrain.gradient(x, y)
        fwd = np.column_stack([np.cos(yaw), np.sin(yaw), gx * np.cos(yaw) + gy * np.sin(yaw)])
        up = np.column_stack([-gx, -gy, np.ones_like(gx)])
        up /= np.linalg.norm(up, axis=1, keepdims=True)
        left = np.cross(up, fwd)
        left /= np.linalg.norm(left, axis=1, keepdims=True)
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = np.cross(left, up), left, up
        T[:, :3, 3] = np.column_stack([x, y, self.terrain.height(x, y) + self.mount_height])
        return T

    def epoch_of(self, stamp: float) -> int:
        return int(np.searchsorted(self.epoch_starts, stamp, side="right") - 1)

    def car_presence(self, world: World, p: SimParams, seed: int) -> np.ndarray:
        """(E,S) bool: which car slots are occupied in each epoch. Persistent cars never change, and
        cars within sensor range of the car when an epoch begins keep their state (nothing pops up in view)."""
        rng = np.random.default_rng([seed, 3])
        n = len(world.car_slots)
        persistent = rng.random(n) < p.car_persistent_fraction
        out = [rng.random(n) < p.car_occupancy]
        where = self.pose_at(self.epoch_starts)[:, :2, 3]
        for e in range(1, len(self.epoch_starts)):
            near = np.linalg.norm(world.car_slots[:, :2] - where[e], axis=1) < p.max_range_m
            out.append(np.where(persistent | near, out[-1], rng.random(n) < p.car_occupancy))
        return np.array(out).reshape(len(self.epoch_starts), n)


class _Planner:
    """Grid walk without U-turns. nodes: visited intersections; offsets: lateral offset per edge (m, + right)."""

    def __init__(self, shape: tuple[int, int], p: SimParams, rng: np.random.Generator):
        self.shape, self.p, self.rng = shape, p, rng
        self.nodes = [(int(rng.integers(1, max(shape[0] - 1, 2))), int(rng.integers(1, max(shape[1] - 1, 2))))]
        self.heading, self.offsets, self.epoch_edges, self.used = int(rng.integers(4)), [], [0], set()
        self.visited: set[tuple] = set()

    def options(self, node: tuple[int, int], heading: int) -> list[int]:
        return [d for d in range(4) if d != (heading + 2) % 4
                and 0 <= node[0] + DIRS[d][0] < self.shape[0] and 0 <= node[1] + DIRS[d][1] < self.shape[1]]

    def move(self, d: int, offset: float) -> None:
        a = self.nodes[-1]
        b = (a[0] + DIRS[d][0], a[1] + DIRS[d][1])
        self.visited.add((min(a, b), max(a, b)))
        self.nodes.append(b)
        self.offsets.append(offset)
        self.heading = d

    def explore(self, n: int) -> None:
        """n edges of random walk preferring streets not driven yet, and going straight."""
        for _ in range(n):
            a, opts = self.nodes[-1], self.options(self.nodes[-1], self.heading)
            ends = [(a[0] + DIRS[d][0], a[1] + DIRS[d][1]) for d in opts]
            w = np.array([(0.15 if (min(a, b), max(a, b)) in self.visited else 1.0)
                          * (1.5 if d == self.heading else 1.0) for d, b in zip(opts, ends)])
            self.move(opts[int(self.rng.choice(len(opts), p=w / w.sum()))], self.p.lane_offset_m)

    def _path_to(self, target: tuple[int, int], first: int) -> list[int] | None:
        """Shortest move list from the current state to `target`, arriving so that `first` is no U-turn."""
        start = (self.nodes[-1], self.heading)
        prev, queue = {start: None}, [start]
        for state in queue:
            node, h = state
            if node == target and first != (h + 2) % 4:
                moves = []
                while prev[state] is not None:
                    state, d = prev[state]
                    moves.append(d)
                return moves[::-1]
            for d in self.options(node, h):
                nxt = ((node[0] + DIRS[d][0], node[1] + DIRS[d][1]), d)
                if nxt not in prev:
                    prev[nxt] = (state, d)
                    queue.append(nxt)
        return None

    def revisit(self, kind: str) -> None:
        """Drive to an old chunk of revisit_edges edges and along it: kind 'same', 'opposite' or 'other_lane'."""
        k, best = self.p.revisit_edges, None
        for c in range(max(len(self.nodes) - k - 2, 0)):  # not the last two edges
            chunk = self.nodes[c:c + k + 1][::-1] if kind == "opposite" else self.nodes[c:c + k + 1]
            if (kind, chunk[0], chunk[-1]) in self.used:
                continue
            first = DIRS.index((chunk[1][0] - chunk[0][0], chunk[1][1] - chunk[0][1]))
            path = self._path_to(chunk[0], first)
            if path is not None and (best is None or len(path) + self.rng.random() < best[0]):
                best = (len(path) + self.rng.random(), path, chunk)
        if best is None:
            return
        self.used.add((kind, best[2][0], best[2][-1]))
        self.epoch_edges.append(len(self.offsets))
        for d in best[1]:
            self.move(d, self.p.lane_offset_m)
        for e, (a, b) in enumerate(zip(best[2][:-1], best[2][1:])):
            # 'same' changes to the other lane half way along a chunk of two or more edges
            shifted = kind == "other_lane" or (kind == "same" and k > 1 and e >= k // 2)
            offset = self.p.lane_offset_m - self.p.other_lane_shift_m * shifted
            self.move(DIRS.index((b[0] - a[0], b[1] - a[1])), offset)


def _centreline(pts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples (M,2) every ~DS m along the polyline pts (N,2) with quarter-circle corners of `radius` m,
    and the edge index (M,) each sample belongs to (a corner belongs to the edge before it)."""
    u = np.diff(pts, axis=0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    turn = np.zeros(len(pts), bool)
    turn[1:-1] = np.abs(u[:-1, 0] * u[1:, 1] - u[:-1, 1] * u[1:, 0]) > 0.5
    out, edge = [], []
    for k in range(len(u)):
        a = pts[k] + radius * u[k] * turn[k]
        b = pts[k + 1] - radius * u[k] * turn[k + 1]
        n = max(int(np.linalg.norm(b - a) / DS), 1)
        seg = [a + (b - a) * np.arange(n)[:, None] / n]
        if turn[k + 1]:
            left = np.sign(u[k, 0] * u[k + 1, 1] - u[k, 1] * u[k + 1, 0])
            centre = b + left * radius * np.array([-u[k, 1], u[k, 0]])
            th0 = np.arctan2(*(b - centre)[::-1])
            th = th0 + left * (np.pi / 2) * np.arange(int(radius * np.pi / 2 / DS)) / int(radius * np.pi / 2 / DS)
            seg.append(centre + radius * np.column_stack([np.cos(th), np.sin(th)]))
        seg = np.concatenate(seg)
        out.append(seg)
        edge.append(np.full(len(seg), k))
    return np.concatenate(out + [pts[-1:]]), np.concatenate(edge + [[len(u) - 1]])


def _speed(s: np.ndarray, kappa: np.ndarray, p: SimParams, rng: np.random.Generator) -> np.ndarray:
    """Speed (M,) m/s: nominal with a slow variation, capped by lateral acceleration, acceleration-limited."""
    ph = rng.uniform(0, 2 * np.pi, 2)
    wobble = 0.7 * np.sin(2 * np.pi * s / 173 + ph[0]) + 0.3 * np.sin(2 * np.pi * s / 61 + ph[1])  # periods in m
    v = p.speed_mps * (1 + p.speed_variation * wobble)
    v = np.minimum(v, np.sqrt(p.max_lateral_accel_mps2 / np.maximum(np.abs(kappa), 1e-6)))
    ds = np.diff(s)
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * p.max_accel_mps2 * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * p.max_accel_mps2 * ds[i]))
    return v


def _build(plan: _Planner, world: World, p: SimParams, seed: int) -> Route:
    """Smooth the planned walk into a timed trajectory."""
    pts = np.array([world.grid.node(i, j) for i, j in plan.nodes])
    c, edge = _centreline(pts, p.corner_radius_m)
    c = gaussian_filter1d(c, 2.0 / DS, axis=0, mode="nearest")  # continuous curvature into the corners
    tang = np.gradient(c, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    off = gaussian_filter1d(np.asarray(plan.offsets)[edge], 8.0 / DS, mode="nearest")  # lane changes over ~30 m
    xy = c + off[:, None] * np.column_stack([tang[:, 1], -tang[:, 0]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    d = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    v = _speed(s, np.gradient(yaw) / np.maximum(np.gradient(s), 1e-9), p, np.random.default_rng([seed, 4]))
    t = np.concatenate([[0.0], np.cumsum(np.diff(s) / (0.5 * (v[:-1] + v[1:])))])
    t0 = 1.0 / p.scan_rate_hz  # so that the first sweep (which starts half a period early) is on the route
    first = np.searchsorted(edge, plan.epoch_edges)
    epochs = np.maximum(t[np.minimum(first, len(t) - 1)] - t0, 0.0)
    epochs[0] = 0.0
    return Route(s, t, xy, yaw, world.terrain, p.mount_height_m, t0, np.unique(epochs))


def plan_route(world: World, p: SimParams, seed: int, num_scans: int) -> Route:
    """A route covering max(num_scans, p.num_scans) scans: explore, then cycles of revisits (same
    direction, opposite direction, other lane), exploring a little more between cycles. Shorter
    sequences are prefixes of the default one."""
    rng = np.random.default_rng([seed, 2])
    plan = _Planner((len(world.grid.xs), len(world.grid.ys)), p, rng)
    plan.explore(p.explore_edges)
    need = (max(num_scans, p.num_scans) + 1) / p.scan_rate_hz
    while True:
        for kind in ("same", "opposite", "other_lane"):
            plan.revisit(kind)
        route = _build(plan, world, p, seed)
        if route.duration >= need:
            break
        plan.explore(3)
    log.info("route: %.0f m, %.0f s, %d edges, %d epochs", route.s[-1], route.duration, len(plan.offsets),
             len(route.epoch_starts))
    return route
