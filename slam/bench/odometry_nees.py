"""Is a keyframe edge's odometry covariance the size of its error? NEES of the odometry edges.

Part of `python -m slam.bench.nees` (which runs the worlds): for each keyframe edge of a results
folder (odometry_edges.csv: the two keyframes' scans and the information the graph used), the
error of the odometry's relative pose (odometry_kitti.txt, before loop closure, estimate-free)
against ground truth, e = Log(T_odom^-1 T_true), rotation (rad) first, and NEES = e^T I e. A
covariance that matches the errors gives chi2(6): mean 6, median 5.35. Edges across an odometry
jump (down-weighted on purpose) are left out. The fixed model's NEES (`pose_graph.odom_*` of the
run's config, `slam.pose_graph.odometry_information`) is given beside it for every edge, whatever
the edge used, so one run shows both.

Fit: with odometry_covariance "registration" and no floor the edge covariance is linear in
odometry_covariance_inflation k, so the k that makes the mean NEES of the fit worlds' registration
edges 6 is k_run * mean / 6.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam import geometry
from slam.config import PoseGraphConfig
from slam.datasets.poses_io import read_poses
from slam.odometry.edges import read_edges
from slam.pose_graph import odometry_information

EDGES_FILE = "odometry_edges.csv"


@dataclass
class EdgeError:
    """One keyframe edge: its error against ground truth and the informations to weigh it with."""

    from_scan: int
    to_scan: int
    error: np.ndarray  # (6,) Log(T_odom^-1 T_true), rotation (rad) first
    information: np.ndarray  # (6,6) the graph's
    fixed: np.ndarray  # (6,6) the fixed model's for the same edge
    source: str

    @property
    def nees(self) -> float:
        return float(self.error @ self.information @ self.error)

    @property
    def fixed_nees(self) -> float:
        return float(self.error @ self.fixed @ self.error)


def edge_errors(results: Path, gt_poses: np.ndarray, from_gt_frame, pose_graph: dict) -> list[EdgeError]:
    """The edges of a results folder (not across jumps) scored against (N,4,4) sensor-frame ground
    truth. from_gt_frame: the dataset's, to read odometry_kitti.txt in the sensor frame.
    pose_graph: the run's config section (plain data; its fixed-model keys)."""
    path = results / EDGES_FILE
    if not path.exists():
        return []
    odom = from_gt_frame(read_poses(results / "odometry_kitti.txt")[0])
    known = {k: v for k, v in pose_graph.items() if k.startswith("odom_")}
    model = PoseGraphConfig(**known)
    out = []
    for e in read_edges(path):
        if e.jump:
            continue
        T_odom = geometry.inv(odom[e.from_scan]) @ odom[e.to_scan]
        T_true = geometry.inv(gt_poses[e.from_scan]) @ gt_poses[e.to_scan]
        omega, v = geometry.se3_log(geometry.inv(T_odom) @ T_true)
        out.append(EdgeError(e.from_scan, e.to_scan, np.r_[omega, v], e.information,
                             odometry_information(model, T_odom), e.source))
    return out


def summarize_edges(edges: list[EdgeError]) -> dict:
    """Per world: edges, mean and median NEES with the graph's information and with the fixed
    model's, the share of edges that used each source, RMS error per axis and median sigma."""
    if not edges:
        return {"edges": 0}
    nees = np.array([e.nees for e in edges])
    fixed = np.array([e.fixed_nees for e in edges])
    err = np.array([e.error for e in edges])
    sig_t = [np.sqrt(np.trace(np.linalg.inv(e.information)[3:, 3:]) / 3) for e in edges]
    sources = [e.source for e in edges]
    return {"edges": len(edges), "mean": float(nees.mean()), "median": float(np.median(nees)),
            "fixed_mean": float(fixed.mean()), "fixed_median": float(np.median(fixed)),
            "registration_share": sources.count("registration") / len(edges),
            "rms_trans_axis_m": float(np.sqrt(np.mean(err[:, 3:] ** 2))),
            "rms_rot_axis_deg": float(np.degrees(np.sqrt(np.mean(err[:, :3] ** 2)))),
            "median_sigma_trans_m": float(np.median(sig_t))}


def fit_odometry_inflation(edges: list[EdgeError], k_run: float, target: float = 6.0) -> float | None:
    """odometry_covariance_inflation making the mean NEES of the registration edges `target`
    (None without any)."""
    nees = [e.nees for e in edges if e.source == "registration"]
    return float(k_run * np.mean(nees) / target) if nees else None


def print_edge_table(rows: list[dict]) -> None:
    print(f"{'world':16s} {'set':5s} {'edges':>5s} {'mean':>8s} {'median':>8s} {'fixed':>8s} {'fix_med':>8s} "
          f"{'reg':>5s} {'rms_t_m':>8s} {'sig_t_m':>8s} {'rms_r_deg':>9s}")
    for r in rows:
        if not r.get("edges"):
            print(f"{r['world']:16s} {r.get('set', ''):5s} {0:5d}")
            continue
        print(f"{r['world']:16s} {r.get('set', ''):5s} {r['edges']:5d} {r['mean']:8.2f} {r['median']:8.2f} "
              f"{r['fixed_mean']:8.3f} {r['fixed_median']:8.3f} {r['registration_share']:5.2f} "
              f"{r['rms_trans_axis_m']:8.4f} {r['median_sigma_trans_m']:8.4f} {r['rms_rot_axis_deg']:9.4f}")
    print("odometry edges, NEES with the graph's information (mean, median) and with the fixed model (fixed, "
          "fix_med); reg: share of edges from the registration; chi2(6): mean 6, median 5.35")
