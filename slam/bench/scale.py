"""`pse-slam bench scale`: how retrieval, graph update and memory grow with the map.

A replay of a long synthetic drive without scans: keyframes every `spacing_m` on a random walk
through a grid of streets (so places are revisited from every direction), odometry edges with
noise (the initial guesses drift), a loop edge at a revisit at most every `loop_every` keyframes,
and synthetic descriptors of the pipeline's dimension (a code per 8 m cell plus noise, unit
length, with azimuth profiles for the yaw estimate). Per keyframe, as the pipeline does:
retrieval = DescriptorIndex.query then add; graph update = add_keyframe + add_odometry (+ add_loop)
+ optimize on the iSAM2 PoseGraph. Stats are over the `window` keyframes before each checkpoint.
"""
from __future__ import annotations

import resource
import time

import numpy as np

from loopclosure.types import Description
from loopclosure.descriptors.pse_match import relative_yaw, yaw_profiles
from loopclosure.index import DescriptorIndex
from slam import geometry
from slam.config import SlamConfig
from slam.pose_graph import PoseGraph, sigmas_to_information

CHECKPOINTS = (1000, 2000, 5000, 10000)


class SyntheticDescriptor:
    """Stands in for pse-match at retrieval: Euclidean distance on the key, yaw from the profiles."""

    name = "synthetic"

    def distance(self, query: Description, match: Description) -> tuple[float, float | None]:
        return float(np.linalg.norm(query.vector - match.vector)), relative_yaw(query.extra, match.extra)


def grid_route(num: int, rng: np.random.Generator, block_m: float = 100.0, blocks: int = 6,
               spacing_m: float = 2.0) -> np.ndarray:
    """(num,4,4) planar poses every spacing_m on a random walk over a blocks x blocks street grid
    (straight, left or right at each crossing, never back; turning back at the border)."""
    node, heading = np.array([0, 0]), np.array([1, 0])
    points = [node * block_m]
    while (len(points) - 1) * block_m / spacing_m < num + 1:
        options = [heading, heading[::-1] * [-1, 1], heading[::-1] * [1, -1]]  # straight, left, right
        options = [h for h in options if np.all((node + h >= 0) & (node + h < blocks))] or [-heading]
        heading = options[rng.integers(len(options))]
        node = node + heading
        points.append(node * block_m)
    points = np.asarray(points, dtype=float)
    seg = np.repeat(np.arange(len(points) - 1), int(block_m / spacing_m))
    frac = np.tile(np.arange(int(block_m / spacing_m)) * spacing_m / block_m, len(points) - 1)
    xy = points[seg] + frac[:, None] * (points[seg + 1] - points[seg])
    d = points[seg + 1] - points[seg]
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.stack([geometry.make(geometry.rot_z(a), [x, y, 0.0]) for (x, y), a in zip(xy[:num], yaw[:num])])


def _noisy(T: np.ndarray, rng: np.random.Generator, trans_m: float, rot_deg: float) -> np.ndarray:
    return T @ geometry.make(geometry.rot_z(np.radians(rot_deg) * rng.normal()), rng.normal(size=3) * trans_m)


def schedule_loops(poses: np.ndarray, exclusion: int, radius_m: float = 3.0, loop_every: int = 5) -> dict[int, int]:
    """query keyframe -> match keyframe: the nearest older keyframe (by more than `exclusion`)
    within radius_m, at most one loop per loop_every keyframes."""
    from scipy.spatial import cKDTree

    xy = poses[:, :2, 3]
    tree = cKDTree(xy)
    loops, last = {}, -loop_every
    for i, near in enumerate(tree.query_ball_point(xy, radius_m)):
        older = [j for j in near if i - j > exclusion]
        if older and i - last >= loop_every:
            loops[i] = min(older, key=lambda j: np.linalg.norm(xy[i] - xy[j]))
            last = i
    return loops


class _Codes:
    """Unit descriptors: a random code per 8 m cell, plus noise, and random azimuth profiles per cell."""

    def __init__(self, dim: int, rng: np.random.Generator, cell_m: float = 8.0, noise: float = 0.3):
        self.dim, self.rng, self.cell_m, self.noise = dim, rng, cell_m, noise
        self.codes: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, T: np.ndarray) -> Description:
        cell = tuple(np.floor(T[:2, 3] / self.cell_m).astype(int))
        if cell not in self.codes:
            self.codes[cell] = (self.rng.normal(size=self.dim), self.rng.random((2, 60)))
        code, profile = self.codes[cell]
        v = code + self.noise * self.rng.normal(size=self.dim)
        v = (v / np.linalg.norm(v)).astype(np.float32)
        shift = int(round(geometry.yaw_of(T) / (2 * np.pi) * 60))
        # as describe() returns them: the profile FFT computed once (pse_match.yaw_profiles)
        return Description(v, v, yaw_profiles(np.roll(profile, shift, axis=1).astype(np.float32)))


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _stats(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max())}


class _GraphReplay:
    """The pose-graph side of the replay: per keyframe, what the pipeline does to the PoseGraph."""

    def __init__(self, config: SlamConfig, gt: np.ndarray, loops: dict[int, int], rng: np.random.Generator,
                 spacing_m: float):
        pg = config.pose_graph
        self.graph = PoseGraph(pg.robust_kernel, pg.kernel_width, extra_iterations=pg.extra_iterations)
        self.gt, self.loops, self.rng = gt, loops, rng
        self.trans = pg.odom_trans_sigma_m + pg.odom_trans_sigma_per_m * spacing_m
        self.rot = pg.odom_rot_sigma_deg + pg.odom_rot_sigma_deg_per_m * spacing_m
        self.odom_info = sigmas_to_information(np.radians(self.rot), self.trans)
        self.loop_info = sigmas_to_information(np.radians(0.2), 0.05)

    def step(self, i: int) -> bool:
        """add_keyframe + add_odometry (+ add_loop) + optimize for keyframe i; whether a loop came in."""
        graph, gt = self.graph, self.gt
        if i == 0:
            graph.add_keyframe(0, gt[0])
        else:
            T_rel = _noisy(geometry.inv(gt[i - 1]) @ gt[i], self.rng, 0.3 * self.trans, 0.3 * self.rot)
            graph.add_keyframe(i, graph.pose(i - 1) @ T_rel)
            graph.add_odometry(i - 1, i, T_rel, self.odom_info)
        j = self.loops.get(i)
        if j is not None:
            graph.add_loop(j, i, _noisy(geometry.inv(gt[j]) @ gt[i], self.rng, 0.02, 0.05), self.loop_info)
        graph.optimize()
        return j is not None

    def position_error(self) -> dict:
        final = self.graph.poses()
        err = np.linalg.norm(np.stack([final[i][:3, 3] for i in range(len(self.gt))]) - self.gt[:, :3, 3], axis=1)
        return {"median": float(np.median(err)), "max": float(err.max())}


def _checkpoint(n: int, window: int, retrieval: list, update: list, looped: list) -> dict:
    w = min(window, n)
    upd, lp = np.asarray(update[-w:]), np.asarray(looped[-w:], dtype=bool)
    row = {"keyframes": n, "loops": int(np.sum(looped)), "retrieval": _stats(retrieval[-w:]),
           "graph_update": _stats(upd), "rss_mb": _rss_mb(),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    for key, part in (("graph_update_no_loop", upd[~lp]), ("graph_update_with_loop", upd[lp])):
        row[key] = _stats(part) if part.size else None
    return row


def replay(config: SlamConfig, size: int = 10000, checkpoints=CHECKPOINTS, window: int = 500, dim: int = 256,
           seed: int = 0, loop_every: int = 5, spacing_m: float = 2.0, speed_mps: float = 9.5, blocks: int = 6,
           index_backend: str = "auto", progress=None) -> dict:
    """Replay `size` keyframes; returns params and one row per checkpoint (<= size): keyframes,
    loops so far, retrieval and graph_update {median_ms, p95_ms, max_ms} over the last `window`
    keyframes (graph updates also split by whether a loop came in), rss_mb (now) and
    peak_rss_mb. progress(done, total) after each keyframe."""
    rng = np.random.default_rng(seed)
    gt = grid_route(size, rng, blocks=blocks, spacing_m=spacing_m)
    lc = config.loop_closure
    index = DescriptorIndex(SyntheticDescriptor(), num_candidates=lc.num_candidates,
                            exclusion_keyframes=lc.exclusion_keyframes, exclusion_seconds=lc.exclusion_seconds,
                            backend=index_backend)
    graph = _GraphReplay(config, gt, schedule_loops(gt, lc.exclusion_keyframes, loop_every=loop_every), rng, spacing_m)
    codes = _Codes(dim, rng)
    retrieval, update, looped, rows = [], [], [], []
    marks = sorted(c for c in checkpoints if c <= size)
    for i in range(size):
        desc, stamp = codes(gt[i]), i * spacing_m / speed_mps
        start = time.perf_counter()
        index.query(i, stamp, desc)
        index.add(i, stamp, desc)
        mid = time.perf_counter()
        looped.append(graph.step(i))
        update.append(time.perf_counter() - mid)
        retrieval.append(mid - start)
        if marks and i + 1 == marks[0]:
            rows.append(_checkpoint(marks.pop(0), window, retrieval, update, looped))
        if progress is not None:
            progress(i + 1, size)
    return {"params": {"size": size, "window": window, "dim": dim, "seed": seed, "loop_every": loop_every,
                       "spacing_m": spacing_m, "blocks": blocks, "index_backend": index.backend,
                       "extra_iterations": config.pose_graph.extra_iterations},
            "checkpoints": rows, "final_position_error_m": graph.position_error(),
            "targets": {"retrieval_ms": 2.0, "graph_update_median_ms": 20.0, "memory_mb": 4096.0}}
