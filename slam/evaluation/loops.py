"""Loop-closure metrics: retrieval precision/recall and accepted-loop accuracy, pure maths, no file I/O.

Poses are (N,4,4) T_world_sensor in metres; record and loop indexes are rows of gt_poses.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from slam import geometry

__all__ = ["QueryRecord", "LoopPR", "loop_precision_recall", "precision_recall_from_gaps",
           "accepted_loop_errors", "count_wrong_loops", "within_loop_tolerance",
           "has_eligible_positive", "WRONG_LOOP_M", "WRONG_LOOP_DEG", "TRUE_RADIUS_M", "FALSE_RADIUS_M"]

# The loop-quality rules, defined here only (metrics.json, the report, the CLI and the benchmarks
# use and print these): an accepted loop off ground truth by more than WRONG_LOOP_M (m) or
# WRONG_LOOP_DEG (deg) is wrong; a retrieved match nearer than TRUE_RADIUS_M (m) to its query in
# ground truth is true, one farther than FALSE_RADIUS_M false, one in between neither.
WRONG_LOOP_M, WRONG_LOOP_DEG = 1.0, 5.0
TRUE_RADIUS_M, FALSE_RADIUS_M = 3.0, 20.0


@dataclass(frozen=True)
class QueryRecord:
    """Top-1 retrieval of one query. Indexes are into gt_poses; match -1 when nothing was eligible.

    distance: descriptor distance of the match; eligible_positive: whether ANY eligible (older than
    the time gap) entry lies within true_radius of the query in ground truth.
    """

    query: int
    match: int
    distance: float
    eligible_positive: bool


@dataclass(frozen=True)
class LoopPR:
    """Precision/recall over a descriptor-distance threshold sweep (accept when distance <= t)."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    f1: np.ndarray
    f1_max: float
    threshold_at_f1_max: float | None
    precision_at_f1_max: float
    recall_at_f1_max: float
    n_queries: int
    n_positive: int  # recall denominator
    n_true: int  # matches within true_radius (at any threshold)
    n_false: int  # matches beyond false_radius
    n_ignored: int  # matches in between, neither true nor false

    def summary(self) -> dict:
        """JSON-ready scalars (no curve arrays)."""
        return {k: v for k, v in asdict(self).items() if not isinstance(v, np.ndarray)}


def has_eligible_positive(query: int, eligible: Sequence[int], gt_poses: np.ndarray,
                          true_radius: float = TRUE_RADIUS_M) -> bool:
    """Whether any of the eligible indexes lies within true_radius (m) of query in gt positions."""
    if len(eligible) == 0:
        return False
    pos = np.asarray(gt_poses)[:, :3, 3]
    return bool(np.any(np.linalg.norm(pos[np.asarray(eligible)] - pos[query], axis=1) < true_radius))


def loop_precision_recall(records: Sequence[QueryRecord], gt_poses: np.ndarray,
                          true_radius: float = TRUE_RADIUS_M, false_radius: float = FALSE_RADIUS_M) -> LoopPR:
    """Sweep the distance threshold over all record distances; F1max and its threshold.

    A match is true if its gt distance to the query is < true_radius (m), false if > false_radius,
    ignored in between (counts neither way). Recall = true matches / queries with an eligible
    positive (a true match on a query flagged without one also counts as a positive, so recall <= 1).
    """
    pos = np.asarray(gt_poses)[:, :3, 3]
    rec = [r for r in records if r.match >= 0]
    q = np.array([r.query for r in rec], dtype=int)
    m = np.array([r.match for r in rec], dtype=int)
    gap = np.linalg.norm(pos[q] - pos[m], axis=1) if rec else np.zeros(0)
    return precision_recall_from_gaps(records, gap, true_radius, false_radius)


def precision_recall_from_gaps(records: Sequence[QueryRecord], gaps: np.ndarray, true_radius: float = TRUE_RADIUS_M,
                               false_radius: float = FALSE_RADIUS_M) -> LoopPR:
    """`loop_precision_recall` with the ground-truth distances already measured: gaps (M,) in m,
    query to match, of the records with a match (match >= 0), in their order (retrieval.csv keeps them)."""
    rec = [r for r in records if r.match >= 0]
    gap = np.asarray(gaps, dtype=float).reshape(-1)
    if len(gap) != len(rec):
        raise ValueError(f"{len(gap)} gaps for {len(rec)} records with a match")
    d = np.array([r.distance for r in rec], dtype=float)
    true, false = gap < true_radius, gap > false_radius
    n_pos = sum(r.eligible_positive for r in records) + sum(
        bool(t) and not r.eligible_positive for r, t in zip(rec, true))
    order = np.argsort(d, kind="stable")
    d, tp, fp = d[order], np.cumsum(true[order]), np.cumsum(false[order])
    last = np.r_[d[1:] != d[:-1], True] if d.size else np.zeros(0, bool)  # last of equal distances
    thr, tp, fp = d[last], tp[last], fp[last]
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
        recall = tp / n_pos if n_pos else np.zeros_like(thr)
        f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)
    best = int(np.argmax(f1)) if f1.size and f1.max() > 0 else None
    return LoopPR(thr, precision, recall, f1,
                  0.0 if best is None else float(f1[best]),
                  None if best is None else float(thr[best]),
                  0.0 if best is None else float(precision[best]),
                  0.0 if best is None else float(recall[best]),
                  len(records), int(n_pos), int(true.sum()), int(false.sum()),
                  int((~true & ~false).sum()))


def accepted_loop_errors(loops: Sequence[tuple[int, int, np.ndarray]],
                         gt_poses: np.ndarray) -> list[tuple[float, float]]:
    """(translation m, rotation deg) error of each accepted loop (query, match, T_match_query).

    T_match_query is the query sensor pose in the match sensor frame; it is compared with
    inv(gt[match]) @ gt[query], so gt_poses must be in that same sensor frame.
    """
    gt = np.asarray(gt_poses, dtype=float)
    return [geometry.pose_error(geometry.inv(gt[m]) @ gt[q], np.asarray(T, dtype=float))
            for q, m, T in loops]


def count_wrong_loops(errors: Sequence[tuple[float, float]], max_trans_m: float = WRONG_LOOP_M,
                      max_rot_deg: float = WRONG_LOOP_DEG) -> int:
    """Number of loops whose error exceeds max_trans_m (m) or max_rot_deg (deg)."""
    return sum(1 for t, r in errors if t > max_trans_m or r > max_rot_deg)


def within_loop_tolerance(error_m: float, error_deg: float) -> bool:
    """Whether a pose error (m, deg) is within the wrong-loop rule: not over WRONG_LOOP_M nor WRONG_LOOP_DEG."""
    return error_m <= WRONG_LOOP_M and error_deg <= WRONG_LOOP_DEG


def revisit_coverage(kf_scans: Sequence[int], gt_poses: np.ndarray, closed_queries: Sequence[int],
                     min_gap_scans: int, radius: float = TRUE_RADIUS_M, reverse_deg: float = 150.0,
                     max_keyframes: int = 25) -> dict:
    """Which revisits got a loop. A keyframe revisits when an older keyframe (more than
    min_gap_scans before it) lies within `radius` (default: the true radius) of it in ground truth:
    reverse when the nearest one faces the other way (relative yaw over reverse_deg), same when under
    180 - reverse_deg, turned in between. Consecutive revisiting keyframes of one kind, along one
    earlier passage (the nearest older keyframe moves on by under min_gap_scans), form one revisit,
    cut every max_keyframes keyframes (one street, about 50 m at 2 m keyframes). A revisit is closed
    when one of `closed_queries` (query scans of accepted loops) is among its keyframes. Returns per
    kind: revisits, closed, and the open ones' first and last keyframe scans."""
    ks = np.asarray(kf_scans, dtype=int)
    pos = gt_poses[ks, :3, 3]
    yaw = np.array([geometry.yaw_of(gt_poses[k]) for k in ks])
    kinds, near = [], []
    for i, k in enumerate(ks):
        older = np.flatnonzero(ks < k - min_gap_scans)
        d = np.linalg.norm(pos[older] - pos[i], axis=1) if older.size else np.zeros(0)
        if not d.size or d.min() > radius:
            kinds.append(None)
            near.append(-1)
            continue
        near.append(int(ks[older[np.argmin(d)]]))
        turn = abs(np.degrees(np.angle(np.exp(1j * (yaw[i] - yaw[older[np.argmin(d)]])))))
        kinds.append("reverse" if turn > reverse_deg else "same" if turn < 180 - reverse_deg else "turned")
    closed = set(int(q) for q in closed_queries)
    out = {kind: {"revisits": 0, "closed": 0, "open_scans": []} for kind in ("same", "reverse", "turned")}
    i = 0
    while i < len(ks):
        if kinds[i] is None:
            i += 1
            continue
        j = i
        while (j + 1 < len(ks) and kinds[j + 1] == kinds[i] and j + 1 - i < max_keyframes
               and abs(near[j + 1] - near[j]) < min_gap_scans):
            j += 1
        entry = out[kinds[i]]
        entry["revisits"] += 1
        if closed & set(ks[i:j + 1].tolist()):
            entry["closed"] += 1
        else:
            entry["open_scans"].append([int(ks[i]), int(ks[j])])
        i = j + 1
    return out
