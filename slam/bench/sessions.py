"""Benchmarks of multi-session mapping and relocalization on synthetic towns.

`bench_join`: one KISS-ICP SLAM run over a whole drive, against two sessions over overlapping
parts of it (the second run loaded with the first's saved session and joined to it). The joined
trajectory (the first session's scans, then the second's, each pose in the first's map frame)
and the single run are scored against ground truth with one SE(3) alignment each.

`bench_relocalize`: see RELOCALIZE_PROTOCOL (also written into relocalize.json).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from slam import geometry
from slam.config import SlamConfig, load_config
from slam.datasets import get_dataset
from slam.datasets.base import Subsequence
from slam.odometry.external import ExternalOdometry
from slam.evaluation.loops import WRONG_LOOP_DEG, WRONG_LOOP_M, within_loop_tolerance
from slam.evaluation.trajectory import ate
from slam.relocalize import Relocalizer
from slam.runner import run_sequence
from slam.session import load_session
from slam.simulation import simulate

logger = logging.getLogger(__name__)
RELOCALIZE_PROTOCOL = (
    "`bench_relocalize`: a session is mapped over the first part of a drive (ground-truth odometry, so the map "
    "is as good as a loop-closed one), then single scans are ray-cast at random poses within `max_offset_m` of "
    "the mapped route, at any heading, with their own parked cars; and at poses on streets of the same town "
    "farther than `unmapped_m` from any mapped pose, and in a town never mapped. A mapped query is right when "
    f"the answer is within {WRONG_LOOP_M:g} m and {WRONG_LOOP_DEG:g} deg of the truth.")


def _world(folder: Path, seed: int, scans: int | None):
    simulate(folder, seed, num_scans=scans)
    return get_dataset("kitti", folder, sequence="00")


def bench_join(output: Path, seed: int = 1, scans: int | None = None, first: float = 0.6, second: float = 0.4,
               config: SlamConfig | None = None, progress: bool = True) -> dict:
    """Single run over scans [0, N) against session A = [0, first*N) then B = [second*N, N) joined to A."""
    config = config or load_config()
    output = Path(output)
    dataset = _world(output / "world", seed, scans)
    n = len(dataset)
    a_end, b_start = int(first * n), int(second * n)
    single = run_sequence(dataset, config, output / "single", progress=progress)
    run_a = run_sequence(Subsequence(dataset, 0, a_end), config, output / "session_a", progress=progress,
                         save_to=output / "map_a")
    run_b = run_sequence(Subsequence(dataset, b_start, n), config, output / "session_b", progress=progress,
                         session=load_session(output / "map_a"), save_to=output / "map_ab")
    joined = load_session(output / "map_ab")
    gt = dataset.gt_poses
    gt_joined = np.concatenate([gt[:a_end], gt[b_start:]])
    result = {
        "protocol": "ATE RMSE after SE(3) alignment (no scale); joined = session A's scans then session B's, "
                    "each in A's map frame, one alignment for all",
        "seed": seed, "scans": n, "session_a": [0, a_end], "session_b": [b_start, n],
        "aligned": bool(run_b.metrics.get("session", {}).get("aligned")),
        "loops_into_map_accepted": run_b.metrics.get("session", {}).get("loops_into_map_accepted"),
        "ate_single_m": single.metrics["trajectory"]["after"]["ate_rmse_m"],
        "ate_single_odometry_m": single.metrics["trajectory"]["before"]["ate_rmse_m"],
        "ate_session_a_m": run_a.metrics["trajectory"]["after"]["ate_rmse_m"],
        "ate_joined_m": float(ate(gt_joined, joined.scan_poses).trans.rmse),
    }
    result["joined_over_single"] = result["ate_joined_m"] / result["ate_single_m"]
    (output / "join.json").write_text(json.dumps(result, indent=2))
    return result


def _gt_odometry(dataset) -> ExternalOdometry:
    """Ground-truth poses as the odometry (the mapping run's map is then as good as loop closure makes it)."""
    n = len(dataset)
    return ExternalOdometry(dataset.gt_poses, np.ones(n, bool), None, [], "ground truth", "index")


def _query_poses(place_world, s_range: tuple[float, float], count: int, max_offset_m: float,
                 rng: np.random.Generator) -> np.ndarray:
    """(count,4,4) poses on the route within max_offset_m (along and across the road) of
    arc lengths in s_range, turned to a uniformly random heading."""
    out = []
    for _ in range(count):
        r, a = max_offset_m * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        T = place_world.pose(float(rng.uniform(*s_range) + r * np.cos(a)))
        T[:3, 3] += r * np.sin(a) * T[:3, 1]  # across the road, along the sensor's left axis
        T[:3, :3] = T[:3, :3] @ geometry.rot_z(rng.uniform(0, 2 * np.pi))
        out.append(T)
    return np.stack(out)


def bench_relocalize(output: Path, seed: int = 1, scans: int | None = None, map_fraction: float = 0.5,
                     queries: int = 100, unmapped_queries: int = 40, max_offset_m: float = 5.0,
                     unmapped_m: float = 40.0, other_seed: int = 2, config: SlamConfig | None = None,
                     progress: bool = True) -> dict:
    """Relocalization recall near the mapped route and "lost" answers away from it (see module doc)."""
    from slam.simulation.places import PlaceWorld

    config = config or load_config()
    output = Path(output)
    dataset = _world(output / "world", seed, scans)
    n_map = int(map_fraction * len(dataset))
    if not (output / "map" / "session.json").is_file():
        run_sequence(Subsequence(dataset, 0, n_map), config, output / "mapping", progress=progress,
                     odometry=_gt_odometry(Subsequence(dataset, 0, n_map)), save_to=output / "map")
    relocalizer = Relocalizer(load_session(output / "map"), config)
    world = PlaceWorld(seed, num_scans=len(dataset))
    stamps = dataset.stamps()
    T_world_map = world.route.pose_at(np.array([stamps[0]]))[0]  # the map frame: the first scan's sensor
    s_mapped = np.interp(stamps[n_map - 1] + world.route.t0, world.route.t, world.route.s)
    s_first = np.interp(stamps[0] + world.route.t0, world.route.t, world.route.s)
    mapped_xy = world.route.pose_at_arc(np.arange(s_first, s_mapped, 1.0))[:, :2, 3]
    rng = np.random.default_rng([seed, 11])
    near = _query_poses(world, (s_first + 10, s_mapped - 10), queries, max_offset_m, rng)
    far_s = [s for s in np.arange(s_mapped, world.length, 2.0)
             if np.min(np.linalg.norm(mapped_xy - world.pose(float(s))[:2, 3], axis=1)) > unmapped_m]
    far = np.stack([world.pose(float(s), float(rng.uniform(0, 360)))
                    for s in rng.choice(far_s, min(unmapped_queries, len(far_s)), replace=False)]) if far_s else None
    other = PlaceWorld(other_seed, num_scans=len(dataset))
    elsewhere = _query_poses(other, (10.0, other.length - 10), unmapped_queries, 0.0, rng)
    rows = []
    groups = [("mapped", world, near), ("unmapped_same_town", world, far), ("other_town", other, elsewhere)]
    bar = tqdm(total=sum(0 if g[2] is None else len(g[2]) for g in groups), desc="relocalize", disable=not progress)
    for name, w, poses in groups:
        if poses is None:
            continue
        scene = w.scene(w.pass_cars(int(rng.integers(1 << 30))))
        for T in poses:
            scan = w.lidar.scan(scene, lambda t, T=T: np.repeat(T[None], len(t), axis=0), 0.0, rng)
            r = relocalizer.locate(scan.points.astype(np.float64), scan.labels)
            row = {"group": name, "found": r.found}
            truth = geometry.inv(T_world_map) @ T
            if w is world:  # how near the retrieved keyframes came: retrieval or verification failed?
                where = relocalizer.session.T_map[[k for k, _, _ in r.tried], :3, 3]
                row["nearest_candidate_m"] = float(np.min(np.linalg.norm(where - truth[:3, 3], axis=1))) if len(where) else None
            if r.found:
                row["error_m"], row["error_deg"] = geometry.pose_error(truth, r.T_map_scan) if w is world else (None, None)
            rows.append(row)
            bar.update()
    bar.close()
    summary = {"protocol": RELOCALIZE_PROTOCOL, "seed": seed, "map_scans": n_map,
               "max_offset_m": max_offset_m, "unmapped_m": unmapped_m, "groups": {}}
    for name, *_ in groups:
        g = [r for r in rows if r["group"] == name]
        if not g:
            continue
        right = [r for r in g if r["found"] and r.get("error_m") is not None
                 and within_loop_tolerance(r["error_m"], r["error_deg"])]
        summary["groups"][name] = {"queries": len(g), "found": sum(r["found"] for r in g), "right": len(right),
                                   "lost": sum(not r["found"] for r in g),
                                   "recall": len(right) / len(g) if name == "mapped" else None,
                                   "lost_rate": sum(not r["found"] for r in g) / len(g)}
    (output / "relocalize.json").write_text(json.dumps({"summary": summary, "rows": rows}, indent=1, default=float))
    return summary
