"""What the plots and the report show, read from a results folder (and the extra files the runner
writes for them: retrieval.csv, ground_truth_kitti.txt), so a folder can be re-plotted on its own.

Poses are (N,4,4) in the folder's frame (the dataset's ground-truth frame, e.g. KITTI's left
camera), one per input scan; scan indices in loops.csv and retrieval.csv index them.
"""
from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam.report import plots
from slam.datasets.poses_io import read_kitti_poses, write_kitti
from slam.errors import DataError
from slam.evaluation.loops import QueryRecord, has_eligible_positive, precision_recall_from_gaps

logger = logging.getLogger(__name__)

GROUND_TRUTH = "ground_truth_kitti.txt"
RETRIEVAL = "retrieval.csv"
RETRIEVAL_COLUMNS = ["query", "match", "distance", "eligible_upto_scan", "eligible_positive", "gt_gap_m"]
PLOTS = {"trajectory": "plot_trajectory.png", "error": "plot_error_distance.png", "pr": "plot_loop_pr.png"}


def write_retrieval(path: Path, queries, keyframe_scans: np.ndarray, gt: np.ndarray | None) -> None:
    """retrieval.csv: one row per keyframe query (slam.loop_closer.RetrievalRecord: scan indices,
    match -1 when nothing was eligible). With ground truth gt (N,4,4, any one frame), also whether
    an eligible keyframe lay within the true radius (slam.evaluation.loops.TRUE_RADIUS_M), and the
    query-match distance in m (the loop PR inputs)."""
    kf = np.asarray(keyframe_scans, dtype=int)
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(RETRIEVAL_COLUMNS)
        for q in queries:
            positive = gap = ""
            if gt is not None:
                positive = int(has_eligible_positive(q.query_scan, kf[kf <= q.eligible_upto_scan], gt))
                if q.match_scan >= 0:
                    gap = f"{np.linalg.norm(gt[q.query_scan, :3, 3] - gt[q.match_scan, :3, 3]):.4f}"
            out.writerow([q.query_scan, q.match_scan, f"{q.distance:.6g}", q.eligible_upto_scan, positive, gap])


def write_ground_truth(folder: Path, gt_out_frame: np.ndarray) -> None:
    """ground_truth_kitti.txt: gt (N,4,4) of the processed scans in the frame of poses_kitti.txt."""
    write_kitti(folder / GROUND_TRUTH, gt_out_frame)


@dataclass
class RunFiles:
    """One results folder, loaded. gt is None without ground_truth_kitti.txt; loops and retrieval
    are the CSV rows as dicts of strings (retrieval None when the file is absent)."""

    folder: Path
    metrics: dict
    config_text: str
    odometry: np.ndarray
    poses: np.ndarray
    gt: np.ndarray | None = None
    loops: list[dict] = field(default_factory=list)
    retrieval: list[dict] | None = None

    @property
    def descriptor(self) -> str:
        for line in self.config_text.splitlines():
            if line.strip().startswith("descriptor:"):
                return line.split(":", 1)[1].strip()
        return "?"


def _csv_rows(path: Path) -> list[dict] | None:
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def load_run(folder: Path, gt_file: Path | None = None) -> RunFiles:
    """Read a results folder; gt_file (KITTI poses, the folder's frame) overrides ground_truth_kitti.txt.
    Raises DataError naming the file when metrics.json or a pose file is missing or unreadable."""
    folder = Path(folder)
    metrics_path = folder / "metrics.json"
    if not metrics_path.is_file():
        raise DataError(metrics_path, "not found: not a finished pse-slam results folder")
    try:
        metrics = json.loads(metrics_path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(metrics_path, f"not valid JSON ({e})") from None
    config = folder / "config.yaml"
    gt_path = Path(gt_file) if gt_file is not None else folder / GROUND_TRUTH
    gt = read_kitti_poses(gt_path) if gt_file is not None or gt_path.is_file() else None
    run = RunFiles(folder, metrics, config.read_text() if config.is_file() else "",
                   read_kitti_poses(folder / "odometry_kitti.txt"), read_kitti_poses(folder / "poses_kitti.txt"),
                   gt, _csv_rows(folder / "loops.csv") or [], _csv_rows(folder / RETRIEVAL))
    if run.gt is not None and len(run.gt) < len(run.poses):
        raise DataError(gt_path, f"{len(run.gt)} ground-truth poses for {len(run.poses)} scans")
    return run


def align_positions(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """est (N,3) moved by the rotation and translation (no scale) that best fit it to gt (N,3) (Umeyama)."""
    mu_g, mu_e = gt.mean(axis=0), est.mean(axis=0)
    U, _, Vt = np.linalg.svd((gt - mu_g).T @ (est - mu_e))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ D @ Vt
    return (est - mu_e) @ R.T + mu_g


def loop_pr(rows: list[dict] | None):
    """LoopPR (slam.evaluation.loops) from retrieval.csv rows, or None without ground-truth columns."""
    if not rows or any(r["eligible_positive"] == "" for r in rows):
        return None
    records = [QueryRecord(int(r["query"]), int(r["match"]), float(r["distance"]), r["eligible_positive"] == "1")
               for r in rows]
    gaps = [float(r["gt_gap_m"]) for r in rows if int(r["match"]) >= 0]
    return precision_recall_from_gaps(records, np.array(gaps))


def write_plots(run: RunFiles) -> dict[str, Path]:
    """The plots the folder's files allow, written into it: {name: path} (names as in PLOTS)."""
    n = len(run.poses)
    gt = None if run.gt is None else run.gt[:n, :3, 3]
    before, after = run.odometry[:n, :3, 3], run.poses[:, :3, 3]
    loops = [(int(r["query"]), int(r["match"]), r["accepted"] == "1") for r in run.loops]
    name = f"{run.folder.name} ({run.descriptor})"
    out = {"trajectory": plots.plot_trajectories(run.folder / PLOTS["trajectory"], before, after, gt, loops,
                                                 title=f"{name}: top view, first pose anchored")}
    if gt is not None and n > 2:
        travelled = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(gt, axis=0), axis=1))]
        err_before = np.linalg.norm(align_positions(gt, before) - gt, axis=1) if len(before) == n else None
        err_after = np.linalg.norm(align_positions(gt, after) - gt, axis=1)
        out["error"] = plots.plot_error_along_distance(run.folder / PLOTS["error"], travelled, err_before, err_after,
                                                       title=f"{name}: position error after SE(3) alignment")
    pr = loop_pr(run.retrieval)
    if pr is not None:
        best = (pr.recall_at_f1_max, pr.precision_at_f1_max, pr.f1_max) if pr.f1_max > 0 else None
        out["pr"] = plots.plot_precision_recall(run.folder / PLOTS["pr"], pr.precision, pr.recall, best,
                                                title=f"{name}: loop retrieval, top-1 per keyframe")
    return out
