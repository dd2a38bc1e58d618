"""The noise of a keyframe edge from the odometry's own step covariances.

Each scan's step covariance (the odometry's registration, `OdometryResult.covariance`, or an
external odometry's, `ExternalOdometry.covariances`) is compounded along the edge with the adjoint
(`slam.odometry.covariance.compound_covariance`); an edge with a step that has none takes, from an
external odometry, its drift model (`slam.pose_graph.external_edge_information`), else the fixed
noise model (`slam.pose_graph.odometry_information`). What each edge got is kept as an
`OdometryEdge`, written to the results folder (`odometry_edges.csv`) for `slam.bench.nees`.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam import geometry
from slam.odometry.covariance import compound_covariance

EDGE_COLUMNS = ["from_scan", "to_scan", "source", "jump", "information"]


@dataclass
class OdometryEdge:
    """One keyframe edge as the graph got it: scans (input indices) of its two keyframes, its (6,6)
    information (GTSAM order, after any jump down-weighting), and where it came from: "registration"
    (our odometry's Hessians), "external" (the poses' covariances), "drift" (an external odometry's
    drift model, odometry.external.drift_*) or "model" (the fixed model)."""

    from_scan: int
    to_scan: int
    information: np.ndarray
    source: str
    jump: bool = False


class EdgeCovariance:
    """Step covariances since the last keyframe, compounded; `complete` while every step had one."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.covariance = np.zeros((6, 6))
        self.complete = True

    def add(self, T_step: np.ndarray, covariance: np.ndarray | None) -> None:
        """One step T_prev_scan (4,4) with its (6,6) covariance (scan body frame), or None: unknown."""
        if covariance is None:
            self.complete = False
        else:
            self.covariance = compound_covariance(self.covariance, T_step, np.asarray(covariance, float).reshape(6, 6))

    def information(self) -> np.ndarray | None:
        """(6,6) inverse of the compounded covariance; None when a step had none (or no step moved)."""
        if not self.complete or np.trace(self.covariance) <= 0:
            return None
        info = np.linalg.inv(self.covariance + 1e-12 * np.eye(6))
        return 0.5 * (info + info.T)


def write_edges(path: Path, edges: list[OdometryEdge]) -> None:
    """odometry_edges.csv: one row per keyframe edge (EDGE_COLUMNS; information as the upper
    triangle, row-major, like loops.csv's)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(EDGE_COLUMNS)
        for e in edges:
            out.writerow([e.from_scan, e.to_scan, e.source, int(e.jump), geometry.triu_text(e.information)])
    tmp.replace(path)


def read_edges(path: Path) -> list[OdometryEdge]:
    """The rows of an odometry_edges.csv."""
    with open(path, newline="") as f:
        return [OdometryEdge(int(r["from_scan"]), int(r["to_scan"]), geometry.from_triu_text(r["information"]),
                             r["source"], r["jump"] == "1") for r in csv.DictReader(f)]
