"""pse-match-sc's retrieval key and Scan Context share, chosen on the keyframe maps a SLAM run built.

    python -m slam.bench.fusion RESULTS SESSION [--calib CALIB] [--weights 0,0.5,0.8,1]
                                [--keys scan-context,joint,exhaustive] [--split] [--bev-weights 0,0.5,1]

RESULTS is the folder of `pse-slam run ... --descriptor pse-match-sc` (its config.yaml,
retrieval.csv and ground_truth_kitti.txt), SESSION the session the same run saved
(`--save-session`), whose descriptions.npz holds each keyframe's PSE-Match and Scan Context parts
as the run described them (no map is described again). For every query of retrieval.csv, the
`loop_closure.num_candidates` eligible keyframes nearest by each key (pse-match-sc's `key`:
scan-context, joint; or every eligible keyframe: exhaustive) are re-ranked by the fused distance at
each Scan Context share w ((1 - w) PSE-Match / its threshold + w Scan Context / its threshold) and
the nearest is the top-1, as a run does: w = 0 is PSE-Match alone, w = 1 with the scan-context key
is Scan Context alone, its own search, on the same maps. Printed per key and w: the retrieval F1max
of metrics.json's protocol (slam.evaluation.loops) and the share of queries with a true revisit
whose top-1 is one (within TRUE_RADIUS_M); `--split` also splits that share by the revisit's
direction (same: within 45 deg, reverse: over 135 deg). `--bev-weights` adds a line per
`bev_weight` with each top-1's distance rescored by the bird's-eye-view check, as the run's
LoopCloser does (the top-1 does not change, its score does; loopclosure/bev.py).

Ground truth is measured between sensor positions, as the run's metrics.json does: ground_truth_kitti.txt
is in the dataset's ground-truth frame (KITTI: the left camera), so pass the sequence's calib.txt
(`--calib`) for KITTI data; without it the file's own frame is used (right for sensor-frame data).
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from slam.evaluation.loops import TRUE_RADIUS_M, LoopPR, QueryRecord, has_eligible_positive, loop_precision_recall


def part_distances(fused, descriptions: list, queries: list[tuple[int, np.ndarray]]) -> tuple[dict, dict]:
    """({query: (E,) PSE-Match distances / its threshold}, {query: (E,) Scan Context's likewise}) of
    each query keyframe against its eligible keyframes (`PseMatchScanContext.part_distances`)."""
    pse, sc = {}, {}
    for q, eligible in queries:
        parts = np.array([fused.part_distances(descriptions[q], descriptions[m])[:2] for m in eligible]).reshape(-1, 2)
        pse[q], sc[q] = parts[:, 0], parts[:, 1]
    return pse, sc


def key_candidates(keys: np.ndarray, queries: list[tuple[int, np.ndarray]], num: int | None) -> dict:
    """{query: positions in its eligible array of the `num` keyframes nearest by keys (K, D)}, or
    of all of them when num is None (exhaustive)."""
    out = {}
    for q, eligible in queries:
        if num is None:
            out[q] = np.arange(len(eligible))
        else:
            d = np.linalg.norm(keys[eligible] - keys[q], axis=1)
            out[q] = np.argsort(d, kind="stable")[:num]
    return out


def fused_retrieval(pse: dict, sc: dict, queries: list[tuple[int, np.ndarray]], scans: np.ndarray,
                    gt: np.ndarray, w: float, candidates: dict | None = None,
                    rescore=None) -> tuple[LoopPR, list[tuple[int, int]]]:
    """(precision/recall of the top-1s, [(query keyframe, top-1 keyframe)]) at Scan Context share w
    among each query's candidates (`key_candidates`; None: every eligible keyframe); scans (K,) the
    keyframes' scan indices, gt the per-scan ground-truth sensor poses (N,4,4). rescore(query,
    top-1, distance) -> the top-1's final distance, as the run's LoopCloser gives it (None: the
    distance itself)."""
    records, pairs = [], []
    for q, eligible in queries:
        c = np.arange(len(eligible)) if candidates is None else candidates[q]
        d = (1.0 - w) * pse[q][c] + w * sc[q][c]
        j = int(c[int(np.argmin(d))])
        score = float(d.min()) if rescore is None else float(rescore(q, int(eligible[j]), float(d.min())))
        records.append(QueryRecord(int(scans[q]), int(scans[eligible[j]]), score,
                                   has_eligible_positive(int(scans[q]), scans[eligible], gt)))
        pairs.append((q, int(eligible[j])))
    return loop_precision_recall(records, gt), pairs


def revisit_direction(gt_q: np.ndarray, gt_eligible: np.ndarray) -> str | None:
    """'same', 'turned' or 'reverse': the heading of the nearest eligible pose (E,4,4) against the
    query's (4,4); None when none lies within TRUE_RADIUS_M."""
    dist = np.linalg.norm(gt_eligible[:, :3, 3] - gt_q[:3, 3], axis=1)
    if not len(dist) or dist.min() >= TRUE_RADIUS_M:
        return None
    R = gt_q[:3, :3].T @ gt_eligible[int(np.argmin(dist)), :3, :3]
    yaw = abs(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
    return "same" if yaw < 45 else ("reverse" if yaw > 135 else "turned")


def main(argv: list[str] | None = None) -> None:
    from loopclosure.descriptors.base import get_descriptor
    from loopclosure.descriptors.fused import KEYS
    from slam import geometry
    from slam.datasets.kitti import read_calib_tr
    from slam.config import load_config
    from slam.datasets.poses_io import read_kitti_poses
    from slam.errors import ConfigError, DataError
    from slam.loop_closer import descriptor_params
    from slam.session import load_session

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, help="results folder of a pse-match-sc run")
    p.add_argument("session", type=Path, help="the session that run saved (--save-session)")
    p.add_argument("--calib", type=Path, help="KITTI calib.txt of the sequence: ground truth in the LiDAR frame")
    p.add_argument("--weights", default="0,0.25,0.5,0.6,0.7,0.8,0.9,1", help="Scan Context shares to score")
    p.add_argument("--keys", default="scan-context,joint", help="retrieval keys to score (scan-context, joint, "
                   "exhaustive: every eligible keyframe re-ranked)")
    p.add_argument("--split", action="store_true", help="top-1 right per revisit direction as well")
    p.add_argument("--bev-weights", default=None, help="also score the top-1 rescored by pse-match-sc's "
                   "bird's-eye-view check at these bev_weight values (e.g. 0,0.25,0.5,1); grids from the "
                   "descriptions, or the session's maps where they have none")
    args = p.parse_args(argv)
    session = load_session(args.session)
    config = load_config(args.results / "config.yaml")
    if config.loop_closure.descriptor != "pse-match-sc" or session.descriptor != "pse-match-sc":
        raise ConfigError(f"{args.results}: the run and its session must use pse-match-sc, got "
                          f"{config.loop_closure.descriptor} / {session.descriptor}")
    retrieval = args.results / "retrieval.csv"
    if not retrieval.is_file():
        raise DataError(retrieval, "missing: the results folder of a finished run has it")
    gt = read_kitti_poses(args.results / "ground_truth_kitti.txt")
    if args.calib is not None:
        gt = geometry.change_frame(gt, read_calib_tr(args.calib))  # camera -> LiDAR (Tr: LiDAR -> camera)
    keys = [k.strip() for k in args.keys.split(",") if k.strip()]
    bad = [k for k in keys if k not in (*KEYS, "exhaustive")]
    if bad:
        raise ConfigError(f"--keys: unknown {', '.join(bad)}; choose from {', '.join(KEYS)}, exhaustive")
    fused = get_descriptor("pse-match-sc", **descriptor_params(config.loop_closure))
    scans = np.array([k.scan for k in session.keyframes])
    of_scan = {int(s): i for i, s in enumerate(scans)}
    queries = []
    with retrieval.open() as f:
        for row in csv.DictReader(f):
            eligible = np.flatnonzero(scans <= int(row["eligible_upto_scan"]))
            if len(eligible) and int(row["query"]) in of_scan:
                queries.append((of_scan[int(row["query"])], eligible))
    pse, sc = part_distances(fused, session.descriptions, queries)
    bev_weights = [float(x) for x in args.bev_weights.split(",")] if args.bev_weights else []
    agreement = _bev_agreement(fused, session) if bev_weights else None
    direction = {q: revisit_direction(gt[scans[q]], gt[scans[e]]) for q, e in queries}
    print(f"{args.results}: {len(queries)} queries, {sum(d is not None for d in direction.values())} with a true revisit")
    for key in keys:
        candidates = None
        if key != "exhaustive":
            fused.key = key
            index_keys = np.stack([fused.index_key(d) for d in session.descriptions])
            candidates = key_candidates(index_keys, queries, config.loop_closure.num_candidates)
        for w in (float(x) for x in args.weights.split(",")):
            pr, pairs = fused_retrieval(pse, sc, queries, scans, gt, w, candidates)
            print(f"{key} key, sc share {w:.2f}: " + _summary(pr, pairs, scans, gt, direction, args.split), flush=True)
            for b in bev_weights:
                pr, pairs = fused_retrieval(pse, sc, queries, scans, gt, w, candidates,
                                            rescore=lambda q, m, d, b=b: d + b * (1.0 - agreement(q, m)))
                print(f"  + bev_weight {b:.2f}: " + _summary(pr, pairs, scans, gt, direction, args.split), flush=True)


def _bev_agreement(fused, session):
    """agreement(query keyframe, match keyframe) -> `bev.agreement` of their grids at the fused
    yaw estimate, cached; grids from the descriptions, else from the session's keyframe maps."""
    from loopclosure import bev

    grids, cache = {}, {}

    def grid(k: int) -> np.ndarray:
        if k not in grids:
            g = fused.grid(session.descriptions[k])
            grids[k] = g if g is not None else bev.bev_grid(session.keyframes[k].local_map.points)
        return grids[k]

    def agreement(q: int, m: int) -> float:
        if (q, m) not in cache:
            yaw = fused.part_distances(session.descriptions[q], session.descriptions[m])[2]
            cache[q, m] = bev.agreement(grid(q), grid(m), 0.0 if yaw is None else yaw)
        return cache[q, m]

    return agreement


def _summary(pr: LoopPR, pairs: list[tuple[int, int]], scans: np.ndarray, gt: np.ndarray, direction: dict,
             split: bool) -> str:
    right = {q: np.linalg.norm(gt[scans[m], :3, 3] - gt[scans[q], :3, 3]) < TRUE_RADIUS_M for q, m in pairs}
    line = (f"F1max {pr.f1_max:.3f} (P {pr.precision_at_f1_max:.2f}, R {pr.recall_at_f1_max:.2f}), "
            f"top-1 right {np.mean([right[q] for q in right if direction[q]]):.3f}")
    if split:
        for kind in ("same", "turned", "reverse"):
            hits = [right[q] for q in right if direction[q] == kind]
            if hits:
                line += f", {kind} {np.mean(hits):.2f} of {len(hits)}"
    return line

if __name__ == "__main__":
    main()
