"""NCLT reader (University of Michigan North Campus Long-Term, Velodyne HDL-32E).

Layout: DATA/velodyne_sync/<utime>.bin (utime = microseconds UTC) and, optionally, ground truth
`groundtruth_<date>.csv` (utime, x, y, z, roll, pitch, yaw; body frame in a local NED world) in
DATA, DATA/ground_truth/ or DATA/../ground_truth/. DATA may also be a root holding DATA/<sequence>/.

Frames: NCLT publishes scans and poses in the body frame (x forward, y right, z down). We flip it
to z up, F = diag(1, -1, -1): points are F @ p_body and gt_poses = F @ T_body @ F (kiss-icp does the
same). `to_gt_frame` applies F again, giving body-frame poses comparable with the csv.
Ground truth is interpolated at each scan time (linear translation, slerp rotation); scans outside
the ground-truth span are dropped (logged) so that gt_poses covers every scan.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from slam.datasets.base import Frame, check_points, checked_index
from slam.errors import BadScanError, DataError

log = logging.getLogger(__name__)

_SCALE, _OFFSET = 0.005, -100.0  # metres per count and zero offset of the packed coordinates
_POINT = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("intensity", "u1"), ("laser", "u1")])
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # body (z down) <-> z up; its own inverse


def read_velodyne_sync(path: Path) -> np.ndarray:
    """(N,3) float64 body-frame points (m, z down) of one packed NCLT velodyne_sync .bin."""
    size = path.stat().st_size
    if size % _POINT.itemsize:
        raise BadScanError(path, f"size {size} bytes is not a multiple of 8 (packed NCLT points); truncated?")
    raw = np.fromfile(path, dtype=_POINT)
    return np.stack([raw["x"], raw["y"], raw["z"]], axis=1).astype(np.float64) * _SCALE + _OFFSET


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """((M,) utime in microseconds, (M,4,4) body poses in the NED world) from an NCLT csv; NaN rows skipped."""
    try:
        data = np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataError(path, f"malformed ground-truth csv ({exc})") from exc
    if data.shape[1] < 7:
        raise DataError(path, f"expected 7 columns (utime,x,y,z,roll,pitch,yaw), got {data.shape[1]}")
    data = data[np.isfinite(data[:, :7]).all(axis=1)]
    if len(data) < 2:
        raise DataError(path, "fewer than two valid ground-truth rows")
    data = data[np.argsort(data[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("ZYX", data[:, [6, 5, 4]]).as_matrix()  # yaw, pitch, roll
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0], poses


def interpolate_gt(utimes: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """(K,4,4) poses at query times (inside [utimes[0], utimes[-1]]): lerp translation, slerp rotation."""
    out = np.tile(np.eye(4), (len(query), 1, 1))
    for axis in range(3):
        out[:, axis, 3] = np.interp(query, utimes, poses[:, axis, 3])
    keep = np.concatenate([[True], np.diff(utimes) > 0])  # Slerp needs strictly increasing times
    out[:, :3, :3] = Slerp(utimes[keep], Rotation.from_matrix(poses[keep, :3, :3]))(query).as_matrix()
    return out


def _find_groundtruth(seq_dir: Path) -> Path | None:
    patterns = [(seq_dir, "groundtruth_*.csv"), (seq_dir / "ground_truth", "groundtruth_*.csv"),
                (seq_dir.parent / "ground_truth", f"groundtruth_{seq_dir.name}.csv")]
    for folder, pattern in patterns:
        found = sorted(folder.glob(pattern)) if folder.is_dir() else []
        if len(found) > 1:
            raise DataError(folder, f"several ground-truth files: {', '.join(p.name for p in found)}")
        if found:
            return found[0]
    return None


class NcltDataset:
    """Lazy NCLT sequence; Frame.points z-up (see module doc), stamp = utime / 1e6 seconds (UTC)."""

    def __init__(self, data_dir: str | Path, sequence: str | None = None):
        data_dir = Path(data_dir)
        self.seq_dir = data_dir / sequence if sequence is not None else data_dir
        scans_dir = self.seq_dir / "velodyne_sync"
        if not scans_dir.is_dir():
            found = sorted(p.name for p in data_dir.iterdir() if (p / "velodyne_sync").is_dir()) if data_dir.is_dir() else []
            raise DataError(scans_dir, f"not found; sequences found: {', '.join(found) or 'none'}")
        files = sorted(scans_dir.glob("*.bin"))
        try:
            utimes = np.array([int(p.stem) for p in files], dtype=np.int64)
        except ValueError as exc:
            raise DataError(scans_dir, f"scan names must be microsecond timestamps ({exc})") from exc
        order = np.argsort(utimes, kind="stable")
        self.scan_files, self.utimes = [files[i] for i in order], utimes[order]
        self.name = f"nclt_{self.seq_dir.name}"
        self.gt_poses: np.ndarray | None = None
        gt_path = _find_groundtruth(self.seq_dir)
        if gt_path is not None:
            self._attach_groundtruth(gt_path)
        if not self.scan_files:
            raise DataError(scans_dir, "no .bin scans (inside the ground-truth span)")

    def _attach_groundtruth(self, path: Path) -> None:
        gt_t, gt_T = read_groundtruth(path)
        inside = (self.utimes >= gt_t[0]) & (self.utimes <= gt_t[-1])
        if not inside.all():
            log.warning("%s: dropping %d of %d scans outside the ground-truth span", path, (~inside).sum(), len(inside))
        self.scan_files = [p for p, k in zip(self.scan_files, inside) if k]
        self.utimes = self.utimes[inside]
        body = interpolate_gt(gt_t, gt_T, self.utimes.astype(np.float64))
        self.gt_poses = _FLIP @ body @ _FLIP

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> Frame:
        index = checked_index(index, len(self))
        path = self.scan_files[index]
        points, _ = check_points(read_velodyne_sync(path), str(path))
        return Frame(index=index, points=points * np.array([1.0, -1.0, -1.0]), stamp=self.utimes[index] / 1e6)

    def stamps(self) -> np.ndarray | None:
        """(N,) scan times, seconds UTC (file name / 1e6)."""
        return self.utimes / 1e6

    def to_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """z-up sensor poses (N,4,4) -> NCLT body frame in the NED world, as in the csv (F @ T @ F)."""
        return _FLIP @ np.asarray(poses) @ _FLIP

    def from_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """NCLT body-frame poses (N,4,4), as in the csv -> z-up sensor poses (F @ T @ F, F its own inverse)."""
        return _FLIP @ np.asarray(poses) @ _FLIP
