"""The results folder of a run, written as the run goes (DESIGN.md output contract)."""
from __future__ import annotations

import csv
import json
import os
from datetime import datetime
from pathlib import Path

import numpy as np

from slam import geometry
from slam.errors import SlamError
from slam.datasets.poses_io import write_kitti, write_tum
from slam.loop_closer import LoopRecord

LOOP_COLUMNS = ["query", "match", "distance", "fitness", "rmse", "overlap", "accepted", "reason",
                "x", "y", "z", "qx", "qy", "qz", "qw"]


def results_dir(output: Path | None, name: str) -> Path:
    """`output` itself when given, else a new timestamped folder under ./results."""
    if output is not None:
        path = Path(output)
    else:
        path = Path("results") / f"{datetime.now():%Y-%m-%d_%H-%M-%S}_{name}"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SlamError(f"{path}: cannot create the results folder ({e.strerror})") from None
    return path


class ResultsWriter:
    """Appends odometry and loop rows as they come; rewrites pose files atomically on `flush_poses`.

    Poses are given in the sensor frame and written in the dataset's ground-truth frame via
    `to_gt_frame` ((N,4,4) -> (N,4,4)).
    """

    def __init__(self, folder: Path, to_gt_frame, anchor: np.ndarray):
        self.folder = folder
        self._to_gt = to_gt_frame
        self._anchor = anchor  # world frame of the outputs: the first ground-truth pose, or identity
        self._pose_anchor = None
        self._odom = open(folder / "odometry_kitti.txt", "w")
        self._loops_file = open(folder / "loops.csv", "w", newline="")
        self._loops = csv.writer(self._loops_file)
        self._loops.writerow(LOOP_COLUMNS)
        self._loops_file.flush()

    def _out(self, poses: np.ndarray, anchor: np.ndarray | None = None) -> np.ndarray:
        return self._to_gt((self._anchor if anchor is None else anchor) @ poses)

    def set_anchor(self, anchor: np.ndarray | None) -> None:
        """World frame of the optimised pose files from now on (None: the run's own); the
        odometry file keeps the run's own."""
        self._pose_anchor = anchor

    def write_odometry(self, T_world_scan: np.ndarray) -> None:
        row = geometry.to_kitti_rows(self._out(T_world_scan[None]))[0]
        self._odom.write(" ".join(f"{v:.9g}" for v in row) + "\n")

    def write_loop(self, rec: LoopRecord) -> None:
        self._loops.writerow(_loop_row(rec))
        self._loops_file.flush()

    def write_loops_file(self, name: str, records: list[LoopRecord]) -> None:
        """A loops.csv-like table of `records` (loops into a saved map: `match` indexes its scans)."""
        with open(self.folder / name, "w", newline="") as f:
            out = csv.writer(f)
            out.writerow(LOOP_COLUMNS)
            out.writerows(_loop_row(r) for r in records)

    def flush_poses(self, poses: np.ndarray, stamps: np.ndarray) -> None:
        """Rewrite poses_kitti.txt / poses_tum.txt with the current optimised per-scan poses."""
        self._odom.flush()
        out = self._out(poses, self._pose_anchor)
        write_kitti(self.folder / "poses_kitti.txt", out)
        write_tum(self.folder / "poses_tum.txt", stamps[: len(out)], out)

    def write_json(self, name: str, data: dict) -> None:
        tmp = self.folder / f".{name}.tmp"
        tmp.write_text(json.dumps(data, indent=2, default=_json_default))
        os.replace(tmp, self.folder / name)

    def close(self) -> None:
        self._odom.close()
        self._loops_file.close()


def _loop_row(rec: LoopRecord) -> list:
    r = rec.result
    return [rec.query_scan, rec.match_scan, f"{rec.distance:.6g}", f"{r.fitness:.4f}", f"{r.rmse:.4f}",
            f"{r.overlap:.4f}", int(r.accepted), r.reason, *(f"{v:.9g}" for v in geometry.to_xyz_quat(r.T_match_query))]


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")
