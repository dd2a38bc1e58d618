"""What the back-end survives: a finished run's loops replayed into the pose graph with a share
of random wrong loops planted, under each consistency setting.

    python -m slam.bench.outliers RESULTS DATA [--sequence 00] [--fractions 0,0.2,0.5]
                                  [--modes gate+gnc,gnc,gate,kernel] [--seed 0] [-o out.json]

RESULTS is a results folder of `pse-slam run` (it needs loops.csv's `verified` and
`information` columns, written since the consistency release); DATA the dataset with ground
truth. The graph is rebuilt from the run's odometry (odometry_kitti.txt, the run's keyframe
rule, and each edge's information from odometry_edges.csv, else the fixed noise model), and every loop ICP verified is offered in query order, as the pipeline
does, with `consistency.inject_outliers` wrong loops alongside (random older keyframe, any
yaw, within inject_max_m). No ICP runs, so a sweep takes seconds. Modes: gate+gnc (default
config), gnc (no Mahalanobis gate), gate (no group check), kernel (neither: the robust kernel
alone). Prints keyframe ATE per mode and fraction, as a ratio to that mode's clean replay.
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


from slam import geometry
from slam.config import load_config
from slam.consistency import LoopConsistency
from slam.datasets import get_dataset
from slam.datasets.poses_io import read_kitti_poses
from slam.evaluation.trajectory import ate
from slam.keyframes import Keyframe, KeyframeSelector
from slam.loops import LoopRecord
from slam.results.writer import information_from_row, loop_pose_from_row
from slam.pose_graph import PoseGraph, odometry_information
from verification.types import VerificationResult

MODES = {"gate+gnc": {}, "gnc": {"enabled": False}, "gate": {"group_check": "none"},
         "kernel": {"enabled": False, "group_check": "none"}}


def load_run(results: Path, dataset):
    """(config, odometry (N,4,4) in the run's world, verified loops as (query scan, match scan, T, info),
    {(from scan, to scan): information} of the run's keyframe edges (odometry_edges.csv; empty for
    a run older than it))."""
    config = load_config(results / "config.yaml")
    gt = dataset.gt_poses
    odom = geometry.inv(gt[0]) @ dataset.from_gt_frame(read_kitti_poses(results / "odometry_kitti.txt"))
    loops = []
    with open(results / "loops.csv", newline="") as f:
        for row in csv.DictReader(f):
            if "information" not in row:
                raise SystemExit(f"{results / 'loops.csv'}: no information column (a run older than this benchmark)")
            if row["verified"] != "1" or row["reason"].startswith("injected"):
                continue
            loops.append((int(row["query"]), int(row["match"]), loop_pose_from_row(row),
                          information_from_row(row["information"])))
    edges = {}
    if (results / "odometry_edges.csv").is_file():
        from slam.odometry.edges import read_edges

        edges = {(e.from_scan, e.to_scan): e.information for e in read_edges(results / "odometry_edges.csv")}
    return config, odom, loops, edges


def replay(config, odom: np.ndarray, loops, mode: dict, fraction: float, seed: int,
           kind: str = "random", edges: dict | None = None) -> tuple[np.ndarray, list, dict]:
    """Keyframe scans, final keyframe poses and consistency summary of one replay. edges: the run's
    keyframe-edge information by (from scan, to scan), used where the replay's keyframes are the
    run's (else the fixed noise model)."""
    cons_cfg = config.consistency.model_copy(update={**mode, "inject_outliers": fraction, "inject_seed": seed,
                                                     "inject_kind": kind})
    consistency = LoopConsistency(cons_cfg)
    pg = config.pose_graph
    graph = PoseGraph.from_config(pg)
    selector = KeyframeSelector(config.keyframes.distance_m, config.keyframes.angle_deg)
    keyframes: list[Keyframe] = []
    by_scan: dict[int, int] = {}
    for i, T in enumerate(odom):
        if selector.is_keyframe(T):
            selector.accept(T)
            by_scan[i] = len(keyframes)
            keyframes.append(Keyframe(len(keyframes), i, i / config.data.scan_rate_hz, T))
    per_query: dict[int, list] = {}
    for q, m, T, info in loops:
        if q in by_scan and m in by_scan:
            per_query.setdefault(by_scan[q], []).append((by_scan[m], m, T, info))


    for kf in keyframes:
        graph.add_keyframe(kf.id, graph.pose(kf.id - 1) @ geometry.inv(keyframes[kf.id - 1].T_odom) @ kf.T_odom
                           if kf.id else kf.T_odom)
        if kf.id:
            T_rel = geometry.inv(keyframes[kf.id - 1].T_odom) @ kf.T_odom
            info = (edges or {}).get((keyframes[kf.id - 1].scan, kf.scan))
            graph.add_odometry(kf.id - 1, kf.id, T_rel, odometry_information(pg, T_rel) if info is None else info)
        offered = [LoopRecord(kf.id, mid, kf.scan, mscan, 0.0,
                              VerificationResult(True, T, info, 1.0, 0.0, 1.0, "accepted"))
                   for mid, mscan, T, info in per_query.get(kf.id, [])]
        if offered:
            offered += consistency.inject(kf, keyframes[:kf.id], config.loop_closure.exclusion_keyframes, offered[0],
                                          graph.pose)
        for rec in offered:
            consistency.offer(graph, rec)
        graph.optimize()
        if consistency.keyframe_done():
            consistency.group_check(graph)
    consistency.finish(graph)
    est = graph.poses()
    return np.array([k.scan for k in keyframes]), np.stack([est[k.id] for k in keyframes]), consistency.summary()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("data", type=Path)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--fractions", default="0,0.2,0.5")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kind", default="random", choices=["random", "slide"], help="see consistency.inject_kind")
    ap.add_argument("-o", "--output", type=Path)
    args = ap.parse_args(argv)
    dataset = get_dataset("kitti", args.data, sequence=args.sequence)
    config, odom, loops, edges = load_run(args.results, dataset)
    gt = geometry.inv(dataset.gt_poses[0]) @ dataset.gt_poses
    fractions = [float(f) for f in args.fractions.split(",")]
    rows = []
    print(f"{len(loops)} verified loops, {len(odom)} scans; keyframe ATE (m), ratio to the clean replay")
    print(f"{'mode':10s} {'outliers':>8s} {'ATE':>8s} {'ratio':>7s} {'injected':>9s} {'in graph':>9s} {'real out':>9s}")
    # real out: loops ICP verified that the consistency checks kept out of the graph
    for name in args.modes.split(","):
        clean = None
        for f in fractions:
            scans, poses, summary = replay(config, odom, loops, MODES[name], f, args.seed, args.kind, edges)
            err = ate(gt[scans], poses).trans.rmse
            clean = err if clean is None else clean
            row = {"mode": name, "kind": args.kind, "fraction": f, "ate_m": err, "ratio": err / clean, **summary}
            rows.append(row)
            print(f"{name:10s} {f:8.2f} {err:8.3f} {err / clean:7.2f} {summary['injected']:9d} "
                  f"{summary['injected_in_graph']:9d} {summary['real_out_of_graph']:9d}")
    odo_err = ate(gt[scans], odom[scans]).trans.rmse
    print(f"odometry keyframe ATE {odo_err:.3f} m")
    if args.output:
        args.output.write_text(json.dumps({"odometry_ate_m": odo_err, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
