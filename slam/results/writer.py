"""The results folder of a run, written as the run goes (docs/design.md, "Output contracts")."""
from __future__ import annotations

import csv
import errno
import functools
import json
import os
from datetime import datetime
from pathlib import Path

import numpy as np

from slam import geometry
from slam.errors import OutputError, SlamError
from slam.datasets.poses_io import write_kitti, write_tum
from slam.loops import LoopRecord

LOOP_COLUMNS = ["query", "match", "distance", "fitness", "rmse", "overlap", "accepted", "reason",
                "x", "y", "z", "qx", "qy", "qz", "qw", "chi2", "verified", "information"]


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


def _guarded(method):
    """A write that fails (disk full, permissions) raises OutputError naming the file; files
    written before are complete (pose files are replaced atomically, rows are appended)."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except OSError as e:
            what = "disk full" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            raise OutputError(e.filename or self.folder, f"cannot write results ({what}); what was written "
                              "before is kept: free space and rerun with --resume") from None
    return wrapper


class ResultsWriter:
    """Appends odometry and loop rows as they come; rewrites pose files atomically on `flush_poses`.

    Poses are given in the sensor frame and written in the dataset's ground-truth frame via
    `to_gt_frame` ((N,4,4) -> (N,4,4)).
    """

    @_guarded
    def __init__(self, folder: Path, to_gt_frame, anchor: np.ndarray, resume: bool = False):
        """resume: append to the files of an interrupted run (see slam.results.resume) instead of starting them."""
        self.folder = folder
        self._to_gt = to_gt_frame
        self._anchor = anchor  # world frame of the outputs: the first ground-truth pose, or identity
        self._pose_anchor = None
        self.muted = False  # while a resumed run replays what is already on disk
        self._odom = open(folder / "odometry_kitti.txt", "a" if resume else "w")
        self._sigma = open(folder / "odometry_sigma.txt", "a" if resume else "w")  # for --resume
        self._loops_file = open(folder / "loops.csv", "a" if resume else "w", newline="")
        self._loops = csv.writer(self._loops_file)
        if not resume:
            self._loops.writerow(LOOP_COLUMNS)
        self._loops_file.flush()

    def _out(self, poses: np.ndarray, anchor: np.ndarray | None = None) -> np.ndarray:
        return self._to_gt((self._anchor if anchor is None else anchor) @ poses)

    def set_anchor(self, anchor: np.ndarray | None) -> None:
        """World frame of the optimised pose files from now on (None: the run's own); the
        odometry file keeps the run's own."""
        self._pose_anchor = anchor

    @_guarded
    def write_odometry(self, T_world_scan: np.ndarray, sigma: float = float("nan")) -> None:
        """One scan's odometry pose, and (odometry_sigma.txt, for --resume) the odometry's
        uncertainty the local map was given for it (m)."""
        if self.muted:
            return
        row = geometry.to_kitti_rows(self._out(T_world_scan[None]))[0]
        self._odom.write(" ".join(f"{v:.9g}" for v in row) + "\n")
        self._sigma.write(f"{sigma:.6g}\n")

    @_guarded
    def write_loop(self, rec: LoopRecord) -> None:
        if self.muted:
            return
        self._loops.writerow(_loop_row(rec))
        self._loops_file.flush()

    @_guarded
    def write_loops_file(self, name: str, records: list[LoopRecord]) -> None:
        """A loops.csv-like table of `records` (loops into a saved map: `match` indexes its scans),
        written atomically."""
        tmp = self.folder / f".{name}.tmp"
        with open(tmp, "w", newline="") as f:
            out = csv.writer(f)
            out.writerow(LOOP_COLUMNS)
            out.writerows(_loop_row(r) for r in records)
        os.replace(tmp, self.folder / name)

    @_guarded
    def rewrite_loops(self, records: list[LoopRecord]) -> None:
        """Replace loops.csv with `records` as they stand now (the consistency checks change a
        loop's verdict after it was appended), and keep appending to the new file."""
        self._loops_file.close()
        self.write_loops_file("loops.csv", records)
        self._loops_file = open(self.folder / "loops.csv", "a", newline="")
        self._loops = csv.writer(self._loops_file)

    @_guarded
    def flush_poses(self, poses: np.ndarray, stamps: np.ndarray) -> None:
        """Rewrite poses_kitti.txt / poses_tum.txt with the current optimised per-scan poses."""
        self._odom.flush()
        self._sigma.flush()
        out = self._out(poses, self._pose_anchor)
        write_kitti(self.folder / "poses_kitti.txt", out)
        write_tum(self.folder / "poses_tum.txt", stamps[: len(out)], out)

    @_guarded
    def write_json(self, name: str, data: dict) -> None:
        tmp = self.folder / f".{name}.tmp"
        tmp.write_text(json.dumps(data, indent=2, default=_json_default))
        os.replace(tmp, self.folder / name)

    @_guarded
    def write_odometry_edges(self, edges) -> None:
        """odometry_edges.csv: the noise each keyframe edge got (slam.odometry.edges.write_edges)."""
        from slam.odometry.edges import write_edges

        write_edges(self.folder / "odometry_edges.csv", edges)

    def close(self) -> None:
        self._odom.close()
        self._sigma.close()
        self._loops_file.close()


def _loop_row(rec: LoopRecord) -> list:
    r = rec.result
    return [rec.query_scan, rec.match_scan, f"{rec.distance:.6g}", f"{r.fitness:.4f}", f"{r.rmse:.4f}",
            f"{r.overlap:.4f}", int(r.accepted), r.reason, *(f"{v:.9g}" for v in geometry.to_xyz_quat(r.T_match_query)),
            "" if rec.chi2 is None else f"{rec.chi2:.4g}", int(rec.verified),
            geometry.triu_text(r.information)]


def loop_pose_from_row(row: dict) -> np.ndarray:
    """The (4,4) measured T_match_query of a loops.csv row (a csv.DictReader dict)."""
    return geometry.from_xyz_quat(np.array([float(row[k]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")]))


def information_from_row(text: str) -> np.ndarray:
    """The (6,6) loop information of a loops.csv `information` cell (upper triangle, row-major)."""
    return geometry.from_triu_text(text)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")
