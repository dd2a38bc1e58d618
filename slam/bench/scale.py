"""`pse-slam bench scale`: how retrieval, graph update and memory grow with the map.

    python -m slam.bench.scale [--quick] [--compare | --no-consistency] [--profile FILE] [-o out.json] ...

A replay of a long synthetic drive without scans: keyframes every `spacing_m` on a random walk
through a grid of streets (so places are revisited from every direction), odometry edges with
noise (the initial guesses drift), a loop at a revisit at most every `loop_every` keyframes, and
synthetic descriptors of the pipeline's dimension (a code per 8 m cell plus noise, unit length,
with azimuth profiles for the yaw estimate). Each loop carries a verifier-like covariance (per-axis
sigmas in the query's frame, weakest along the street) and its measurement is drawn from it;
`wrong_share` of them are wrong (half slid 1-10 m along the street, a repeated facade; half to a
random older keyframe at any pose within 10 m), marked injected.

Per keyframe, as the pipeline does: retrieval = DescriptorIndex.query then add; graph update =
what SlamPipeline does to the back-end for a keyframe (`_new_keyframe`, `_close_loops`):
add_keyframe + add_odometry, each loop offered to LoopConsistency (the Mahalanobis gate), optimize,
settle, and the group check (GNC) when `keyframe_done` says it is due, with the config's
`consistency` section (backend "checks"); or add_keyframe + add_odometry (+ add_loop) + optimize
on the bare PoseGraph (backend "bare"). Several backends run interleaved, keyframe by keyframe, on
the same measurements, so their times are comparable (the same load on the machine). Stats are
over the `window` keyframes before each checkpoint.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import resource
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from loopclosure.types import Description
from loopclosure.descriptors.pse_match import relative_yaw, yaw_profiles
from loopclosure.index import DescriptorIndex
from slam import geometry
from slam.config import SlamConfig, load_config
from slam.consistency import LoopConsistency
from slam.loops import LoopRecord
from slam.pose_graph import PoseGraph, sigmas_to_information
from verification.types import VerificationResult

CHECKPOINTS = (1000, 2000, 5000, 10000)
BACKENDS = ("checks", "bare")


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


def loop_covariance(rng: np.random.Generator) -> np.ndarray:
    """A verifier-like (6,6) loop covariance, rotation first, in the query's frame (x along the
    street): roll and pitch 0.03-0.1 deg, yaw 0.05-0.3 deg, 2-10 cm along, 1-3 cm across and up."""
    rot = np.radians([rng.uniform(0.03, 0.1), rng.uniform(0.03, 0.1), rng.uniform(0.05, 0.3)])
    trans = [rng.uniform(0.02, 0.10), rng.uniform(0.01, 0.03), rng.uniform(0.01, 0.03)]
    return np.diag(np.r_[rot, trans] ** 2)


def _perturbed(T: np.ndarray, covariance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """T times a right perturbation drawn from `covariance` (rotation vector first, as GTSAM's Pose3)."""
    xi = rng.multivariate_normal(np.zeros(6), covariance)
    return T @ geometry.make(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:])


class _Stream:
    """The measurements of the replay, the same for every backend: per keyframe the noisy odometry
    step and its information, and the loop (match, T_match_query, information, wrong) if one comes in."""

    def __init__(self, config: SlamConfig, gt: np.ndarray, loops: dict[int, int], rng: np.random.Generator,
                 spacing_m: float, wrong_share: float, exclusion: int):
        pg = config.pose_graph
        self.gt, self.loops, self.rng, self.wrong_share, self.exclusion = gt, loops, rng, wrong_share, exclusion
        self.trans = pg.odom_trans_sigma_m + pg.odom_trans_sigma_per_m * spacing_m
        self.rot = pg.odom_rot_sigma_deg + pg.odom_rot_sigma_deg_per_m * spacing_m
        self.odom_info = sigmas_to_information(np.radians(self.rot), self.trans)
        self.wrong = 0

    def __call__(self, i: int) -> tuple[np.ndarray | None, tuple | None]:
        gt, rng = self.gt, self.rng
        step = None if i == 0 else _noisy(geometry.inv(gt[i - 1]) @ gt[i], rng, 0.3 * self.trans, 0.3 * self.rot)
        j = self.loops.get(i)
        if j is None:
            return step, None
        cov = loop_covariance(rng)
        wrong = rng.random() < self.wrong_share
        if wrong and rng.random() < 0.5:  # a repeated facade: the right place, slid along the street
            T = geometry.inv(gt[j]) @ gt[i] @ geometry.make(t=[rng.uniform(1, 10) * rng.choice([-1, 1]), 0, 0])
        elif wrong:  # any older keyframe, any pose within 10 m
            j = int(rng.integers(i - self.exclusion))
            T = geometry.make(geometry.rot_z(rng.uniform(-np.pi, np.pi)), np.r_[rng.uniform(-10, 10, 2), 0.0])
        else:
            T = _perturbed(geometry.inv(gt[j]) @ gt[i], cov, rng)
        self.wrong += bool(wrong)
        return step, (j, T, np.linalg.inv(cov), bool(wrong))


class _Backend:
    """One back-end fed the replay. "checks": PoseGraph behind LoopConsistency (config
    `consistency`), called per keyframe as SlamPipeline does; "bare": the PoseGraph alone, every
    loop added. `seconds` per keyframe: the whole graph update and its parts (offer: the loop to
    the gate and into the graph, or add_loop; optimize; group check: settle and the group check
    when due; 0 where a part did not run)."""

    def __init__(self, kind: str, config: SlamConfig, first_pose: np.ndarray):
        self.first_pose = first_pose
        self.graph = PoseGraph.from_config(config.pose_graph)
        self.checks = LoopConsistency(config.consistency) if kind == "checks" else None
        self.seconds: dict[str, list[float]] = {"update": [], "offer": [], "optimize": [], "group_check": []}
        self.group_ran: list[bool] = []
        self.final_group_check_s = 0.0

    def update(self, i: int, odom_info: np.ndarray, step: np.ndarray | None, loop: tuple | None) -> None:
        graph, checks, clock = self.graph, self.checks, time.perf_counter
        t0 = clock()
        if step is None:
            graph.add_keyframe(i, self.first_pose)
        else:
            graph.add_keyframe(i, graph.pose(i - 1) @ step)
            graph.add_odometry(i - 1, i, step, odom_info)
        t1 = clock()
        if loop is not None:
            j, T, info, wrong = loop
            if checks is None:
                graph.add_loop(j, i, T, info)
            else:
                result = VerificationResult(True, T, info, np.nan, np.nan, np.nan, "accepted")
                checks.offer(graph, LoopRecord(i, j, i, j, np.nan, result, injected=wrong))
        t2 = clock()
        graph.optimize()
        t3 = clock()
        due = False
        if checks is not None:
            checks.settle(graph)
            due = checks.keyframe_done()
            if due:
                checks.group_check(graph)
        t4 = clock()
        self.group_ran.append(due)
        for key, s in (("update", t4 - t0), ("offer", t2 - t1), ("optimize", t3 - t2), ("group_check", t4 - t3)):
            self.seconds[key].append(s)

    def finish(self) -> None:
        """The end of the run, as SlamPipeline.finish (`LoopConsistency.finish`; not in the stats)."""
        if self.checks is not None:
            t0 = time.perf_counter()
            self.checks.finish(self.graph)
            self.final_group_check_s = time.perf_counter() - t0

    def report(self, gt: np.ndarray) -> dict:
        final = self.graph.poses()
        err = np.linalg.norm(np.stack([final[i][:3, 3] for i in range(len(gt))]) - gt[:, :3, 3], axis=1)
        out = {"final_position_error_m": {"median": float(np.median(err)), "max": float(err.max())},
               "loops_in_graph": self.graph.num_loops}
        if self.checks is not None:
            out["consistency"] = self.checks.summary()
            out["final_group_check_s"] = self.final_group_check_s
        return out

    def window(self, w: int, looped: np.ndarray) -> dict:
        """Stats of the last w keyframes: the update (all, without and with a loop) and each part where it ran."""
        s = {k: np.asarray(v[-w:]) for k, v in self.seconds.items()}
        upd, lp = s["update"], looped[-w:]
        ran = np.asarray(self.group_ran[-w:], dtype=bool)
        parts = {"offer": s["offer"][lp], "optimize_with_loop": s["optimize"][lp],
                 "optimize_no_loop": s["optimize"][~lp], "group_check": s["group_check"][ran]}
        row = {"graph_update": _stats(upd),
               "graph_update_no_loop": _stats(upd[~lp]) if (~lp).any() else None,
               "graph_update_with_loop": _stats(upd[lp]) if lp.any() else None,
               "share_of_time": {k: float(s[k].sum() / upd.sum()) for k in ("offer", "optimize", "group_check")}}
        for key, part in parts.items():
            row[key] = dict(_stats(part), calls=int(part.size)) if part.size else None
        return row


def replay(config: SlamConfig, size: int = 10000, checkpoints=CHECKPOINTS, window: int = 500, dim: int = 256,
           seed: int = 0, loop_every: int = 5, spacing_m: float = 2.0, speed_mps: float = 9.5, blocks: int = 6,
           index_backend: str = "auto", progress=None, backends=("checks",), wrong_share: float = 0.05,
           profile: cProfile.Profile | None = None, on_checkpoint=None) -> dict:
    """Replay `size` keyframes through each of `backends` ("checks": the default back-end, the
    gate and group check of config.consistency in front of the graph; "bare": the PoseGraph alone),
    interleaved on the same measurements. Returns params and one row per checkpoint (<= size):
    keyframes, loops so far, retrieval {median_ms, p95_ms, max_ms}, and per backend
    (row["backends"][name]) the graph update's stats over the last `window` keyframes, split by
    whether a loop came in, with its parts (offer, optimize, group check) and their shares of the
    time; the first backend's graph-update stats also at the top of the row; rss_mb (now) and
    peak_rss_mb. `profile` (a cProfile.Profile) runs during the first backend's updates.
    progress(done, total) after each keyframe; on_checkpoint(row) after each checkpoint."""
    if not backends or set(backends) - set(BACKENDS):
        raise ValueError(f"backends: one or more of {BACKENDS}, not {backends!r}")
    rng = np.random.default_rng(seed)
    gt = grid_route(size, rng, blocks=blocks, spacing_m=spacing_m)
    lc = config.loop_closure
    index = DescriptorIndex(SyntheticDescriptor(), num_candidates=lc.num_candidates,
                            exclusion_keyframes=lc.exclusion_keyframes, exclusion_seconds=lc.exclusion_seconds,
                            backend=index_backend)
    stream = _Stream(config, gt, schedule_loops(gt, lc.exclusion_keyframes, loop_every=loop_every), rng, spacing_m,
                     wrong_share, lc.exclusion_keyframes)
    runs = {name: _Backend(name, config, gt[0]) for name in backends}
    codes = _Codes(dim, rng)
    retrieval, looped, rows = [], [], []
    marks = sorted(c for c in checkpoints if c <= size)
    for i in range(size):
        desc, stamp = codes(gt[i]), i * spacing_m / speed_mps
        start = time.perf_counter()
        index.query(i, stamp, desc)
        index.add(i, stamp, desc)
        retrieval.append(time.perf_counter() - start)
        step, loop = stream(i)
        looped.append(loop is not None)
        for n, run in enumerate(runs.values()):
            if n == 0 and profile is not None:
                profile.enable()
            run.update(i, stream.odom_info, step, loop)
            if n == 0 and profile is not None:
                profile.disable()
        if marks and i + 1 == marks[0]:
            n, w = marks.pop(0), min(window, i + 1)
            lp = np.asarray(looped, dtype=bool)
            per = {name: run.window(w, lp) for name, run in runs.items()}
            first = per[backends[0]]
            rows.append({"keyframes": n, "loops": int(lp.sum()), "wrong_loops": stream.wrong,
                         "retrieval": _stats(retrieval[-w:]),
                         **{k: first[k] for k in ("graph_update", "graph_update_no_loop", "graph_update_with_loop")},
                         "backends": per, "rss_mb": _rss_mb(),
                         "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0})
            if on_checkpoint is not None:
                on_checkpoint(rows[-1])
        if progress is not None:
            progress(i + 1, size)
    for run in runs.values():
        run.finish()
    reports = {name: run.report(gt) for name, run in runs.items()}
    return {"params": {"size": size, "window": window, "dim": dim, "seed": seed, "loop_every": loop_every,
                       "spacing_m": spacing_m, "blocks": blocks, "index_backend": index.backend,
                       "extra_iterations": config.pose_graph.extra_iterations, "backends": list(backends),
                       "wrong_share": wrong_share, "consistency": config.consistency.model_dump()},
            "checkpoints": rows, "final_position_error_m": reports[backends[0]]["final_position_error_m"],
            "final": reports,
            "targets": {"retrieval_ms": 2.0, "graph_update_median_ms": 10.0, "graph_update_p95_ms": 100.0,
                        "memory_mb": 4096.0}}


def _ms(stats: dict | None, key: str = "median_ms") -> float | None:
    return None if stats is None else stats[key]


def _print_table(title: str, columns, rows) -> None:
    """A markdown table under its title (None: -, floats to 2 decimals)."""
    print(f"\n{title}\n\n| " + " | ".join(columns) + " |\n|" + "---|" * len(columns))
    for r in rows:
        print("| " + " | ".join("-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v) for v in r) + " |")
    print()


def print_report(result: dict) -> None:
    """Retrieval and memory per checkpoint; per checkpoint and backend the graph update (median,
    p95, max; medians without and with a loop), the group check and the offer where they ran, and
    the parts' shares of the update time; then each backend's end state."""
    rows, sizes = [], []
    for c in result["checkpoints"]:
        r = c["retrieval"]
        sizes.append((c["keyframes"], c["loops"], c["wrong_loops"], r["median_ms"], r["p95_ms"], c["rss_mb"]))
        for name, b in c["backends"].items():
            g, gc, offer, share = b["graph_update"], b["group_check"], b["offer"], b["share_of_time"]
            rows.append((c["keyframes"], name, g["median_ms"], g["p95_ms"], g["max_ms"],
                         _ms(b["graph_update_no_loop"]), _ms(b["graph_update_with_loop"]), _ms(gc), _ms(gc, "p95_ms"),
                         gc and gc["calls"], _ms(offer), _ms(offer, "p95_ms"),
                         " / ".join(f"{share[k]:.0%}" for k in ("offer", "optimize", "group_check"))))
    p, t = result["params"], result["targets"]
    _print_table(f"scale replay: retrieval (index {p['index_backend']}) and memory; ms over the last {p['window']} "
                 f"keyframes", ("keyframes", "loops", "wrong", "retrieval med", "retrieval p95", "RSS MB"), sizes)
    _print_table(f"graph update, ms over the last {p['window']} keyframes (targets at 10k: median <= "
                 f"{t['graph_update_median_ms']:g}, p95 <= {t['graph_update_p95_ms']:g}); group check and offer where "
                 "they ran; offer = the gate and add_loop (bare: add_loop); share of the update time in offer / "
                 "optimize / settle + group check",
                 ("keyframes", "backend", "med", "p95", "max", "med no loop", "med loop", "group med", "group p95",
                  "groups", "offer med", "offer p95", "share"), rows)
    for name, f in result["final"].items():
        line = (f"{name}: final position error median {f['final_position_error_m']['median']:.3f} m, max "
                f"{f['final_position_error_m']['max']:.3f} m; {f['loops_in_graph']} loops in the graph")
        if "consistency" in f:
            s = f["consistency"]
            line += (f"; offered {s['offered']} ({s['injected']} wrong, {s['injected_in_graph']} of them in the "
                     f"graph), gated {s['gated']}, group-rejected {s['group_rejected']}, readmitted "
                     f"{s['readmitted_by_group']}, real out of the graph {s['real_out_of_graph']}; final group "
                     f"check {f['final_group_check_s']:.2f} s")
        print(line)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m slam.bench.scale", description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=10000, help="keyframes to replay")
    ap.add_argument("--checkpoints", default="1000,2000,5000,10000", help="report at these map sizes")
    ap.add_argument("--window", type=int, default=500, help="stats over this many keyframes before each checkpoint")
    ap.add_argument("--loop-every", type=int, default=5, help="at most one loop per this many keyframes")
    ap.add_argument("--wrong-share", type=float, default=0.05, help="share of the loops that are wrong")
    ap.add_argument("--backend", default="auto", help="descriptor index: auto | faiss | numpy")
    ap.add_argument("--config", "-c", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="2000 keyframes, checkpoints 1000,2000")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--no-consistency", action="store_true", help="the bare PoseGraph only (the bench before)")
    mode.add_argument("--compare", action="store_true", help="the default back-end and the bare graph, interleaved")
    ap.add_argument("--profile", type=Path, default=None, help="cProfile of the first backend's updates to this "
                                                               "file; its top entries are printed")
    ap.add_argument("--output", "-o", type=Path, default=None, help="JSON report")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    from slam.bench.progress import progress_bar

    size, marks = (2000, [1000, 2000]) if a.quick else (a.size, [int(v) for v in a.checkpoints.split(",") if v.strip()])
    backends = ("bare",) if a.no_consistency else BACKENDS if a.compare else ("checks",)
    prof = cProfile.Profile() if a.profile else None
    bar, report_progress = progress_bar("bench scale", "kf", not a.no_progress)

    def checkpoint(row: dict) -> None:  # a line per backend as each checkpoint is reached (long runs)
        for name, b in row["backends"].items():
            g = b["graph_update"]
            bar.write(f"{row['keyframes']} keyframes, {name}: graph update median {g['median_ms']:.2f} ms, p95 "
                      f"{g['p95_ms']:.1f} ms, max {g['max_ms']:.1f} ms")

    try:
        result = replay(load_config(a.config), size=size, checkpoints=marks, window=a.window, seed=a.seed,
                        loop_every=a.loop_every, index_backend=a.backend, progress=report_progress, backends=backends,
                        wrong_share=a.wrong_share, profile=prof, on_checkpoint=checkpoint)
    finally:
        bar.close()
    print_report(result)
    if prof is not None:
        prof.dump_stats(str(a.profile))
        pstats.Stats(str(a.profile)).sort_stats("tottime").print_stats(15)
    output = a.output or Path("results/bench_scale") / f"{time.strftime('%Y%m%d_%H%M%S')}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2))
    print(f"report: {output}")


if __name__ == "__main__":
    main()
