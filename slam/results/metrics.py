"""metrics.json of a run: trajectory error before/after, loop quality, timing, counts."""
from __future__ import annotations

import numpy as np

from slam.datasets.base import Dataset
from slam.evaluation.trajectory import evaluate_trajectories
from slam.evaluation.loops import (FALSE_RADIUS_M, TRUE_RADIUS_M, WRONG_LOOP_DEG, WRONG_LOOP_M, QueryRecord,
                                   accepted_loop_errors, count_wrong_loops, has_eligible_positive,
                                   loop_precision_recall, revisit_coverage)

LOOP_PROTOCOL = ("retrieval: top-1 of each keyframe query over keyframes older than the exclusion "
                 f"window; true within {TRUE_RADIUS_M:g} m of ground truth, false beyond {FALSE_RADIUS_M:g} m, "
                 "threshold swept on the descriptor distance; a wrong loop is an accepted loop off ground truth "
                 f"by > {WRONG_LOOP_M:g} m or > {WRONG_LOOP_DEG:g} deg")


def oracle_inputs(config) -> list[str]:
    """What of the dataset's ground truth the run used, in words (empty: none, the default). Every
    output of a run names these: metrics.json ("oracle"), the report and the summary line."""
    used = []
    if config.loop_closure.enabled and config.loop_closure.descriptor in ("pse-match", "pse-match-sc") \
            and config.loop_closure.pse_match.segmenter == "labels":
        used.append("oracle labels: the dataset's SemanticKITTI labels gave PSE-Match its point semantics "
                    "(loop_closure.pse_match.segmenter: labels)")
    return used


def run_metrics(pipeline, dataset: Dataset, poses: np.ndarray, stamps: np.ndarray,
                skipped: int, wall_s: float) -> dict:
    """Everything measurable about a finished run (`pipeline`: the SlamPipeline that made it);
    trajectory/loop metrics only with ground truth."""
    n = len(poses)
    accepted = [r for r in pipeline.loops if r.result.accepted and not r.in_map]
    metrics: dict = {
        "oracle": oracle_inputs(pipeline.config),
        "num_scans": n, "num_keyframes": len(pipeline.keyframes), "skipped_scans": skipped,
        "loops": {"verified": len(pipeline.loops), "accepted": len(accepted),
                  "rejected": len(pipeline.loops) - len(accepted)},
        "timing": pipeline.timer.summary(), "wall_s": wall_s, "fps": n / wall_s if wall_s > 0 else None,
    }
    if pipeline.loop_closer is not None:
        metrics["loops"]["consistency"] = pipeline.consistency.summary()
    if pipeline.noise_scales is not None:
        metrics["noise_fit"] = pipeline.noise_scales.as_dict()
    if pipeline.map_poses is not None:  # odometry.external.refine_maps
        metrics["map_refinement"] = {"scans": pipeline.map_poses.scans, "left_at_external": pipeline.map_poses.rejected}
    gt = dataset.gt_poses
    if gt is None or len(gt) < n:
        return metrics
    gt = gt[:n]
    metrics["trajectory"] = evaluate_trajectories(gt, poses, odometry=np.stack(pipeline.odom_poses))
    errors = accepted_loop_errors([(r.query_scan, r.match_scan, r.result.T_match_query) for r in accepted], gt)
    metrics["loops"]["wrong"] = count_wrong_loops(errors)
    metrics["loops"]["max_error_m"] = max((e[0] for e in errors), default=None)
    metrics["loops"]["max_error_deg"] = max((e[1] for e in errors), default=None)
    if pipeline.loop_closer is not None:
        metrics["loops"]["skipped_implausible"] = pipeline.loop_closer.implausible
        metrics["loops"]["retrieval"] = _retrieval_pr(pipeline, gt)
        lc = pipeline.config.loop_closure
        period = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
        gap = max(round(lc.exclusion_seconds / period) if period > 0 else 1, 1)  # the window in scans, from the stamps
        own = [k.scan for k in pipeline.keyframes]
        if own:
            metrics["loops"]["revisits"] = revisit_coverage(own, gt, [r.query_scan for r in accepted], int(gap))
    metrics["loops"]["protocol"] = LOOP_PROTOCOL
    return metrics


def _retrieval_pr(pipeline, gt: np.ndarray) -> dict:
    kf_scans = np.array([k.scan for k in pipeline.keyframes])
    records = [QueryRecord(q.query_scan, q.match_scan, q.distance,
                           has_eligible_positive(q.query_scan, kf_scans[kf_scans <= q.eligible_upto_scan], gt))
               for q in pipeline.loop_closer.queries]
    return loop_precision_recall(records, gt).summary()
