"""KITTI odometry / SemanticKITTI reader.

Layout: DATA/sequences/SS/{velodyne/*.bin, calib.txt, times.txt, [labels/*.label], [poses.txt]}
and DATA/poses/SS.txt; DATA may also be the sequence folder itself. Points are in the Velodyne
frame (metres). Ground truth on disk is the left camera (cam0) in the world; it is converted to the
Velodyne frame on load, T_velo = inv(Tr) @ T_cam @ Tr, and back by `to_gt_frame` (as kiss-icp does).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from slam import geometry
from slam.datasets.base import Frame, check_points, checked_index
from slam.datasets.poses_io import read_kitti_poses
from slam.errors import BadScanError, DataError

log = logging.getLogger(__name__)

# kiss-icp's KITTI intrinsic fix: every ray is tilted up by 0.205 deg (its _correct_kitti_scan).
_VERTICAL_OFFSET_RAD = np.deg2rad(0.205)


def read_bin(path: Path) -> np.ndarray:
    """(N,4) float32 x, y, z (m), reflectance of a KITTI .bin; BadScanError if truncated."""
    size = path.stat().st_size
    if size % 16:
        raise BadScanError(path, f"size {size} bytes is not a multiple of 16 (float32 x,y,z,r); truncated?")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def read_labels(path: Path, n_points: int) -> np.ndarray:
    """(N,) uint32 SemanticKITTI class ids (lower 16 bits) of a .label file with n_points entries."""
    size = path.stat().st_size
    if size % 4 or size // 4 != n_points:
        raise BadScanError(path, f"{size} bytes = {size / 4:g} labels for a scan of {n_points} points")
    return np.fromfile(path, dtype="<u4") & np.uint32(0xFFFF)


def correct_scan(points: np.ndarray) -> np.ndarray:
    """kiss-icp's vertical-angle correction of KITTI scans: rotate each point 0.205 deg about p x z."""
    axis = np.cross(points, np.array([0.0, 0.0, 1.0]))
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.divide(axis, norm, out=np.zeros_like(axis), where=norm > 0)
    c, s = np.cos(_VERTICAL_OFFSET_RAD), np.sin(_VERTICAL_OFFSET_RAD)
    # Rodrigues' formula, vectorised; the axis is perpendicular to the point so the last term is 0.
    return points * c + np.cross(axis, points) * s + axis * (axis * points).sum(1, keepdims=True) * (1 - c)


def tr_numbers(lines: list[str]) -> list[str] | None:
    """The 12 number tokens of the first `Tr:` line of a KITTI calib.txt's lines, or None without one."""
    for line in lines:
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            return rest.split()
    return None


def parse_tr(path: Path, numbers: list[str], where: str = "Tr line") -> np.ndarray:
    """(4,4) Tr (Velodyne -> left camera) from the 12 numbers (3x4, row-major) of a calibration line;
    DataError naming the file and `where` (the line) unless they are 12 finite numbers."""
    try:
        values = np.array([float(tok) for tok in numbers])
    except ValueError as exc:
        raise DataError(path, f"unreadable {where} ({exc})") from exc
    if values.shape != (12,) or not np.isfinite(values).all():
        raise DataError(path, f"{where} must hold 12 finite numbers, got {values.size}")
    return geometry.from_kitti_rows(values)[0]


def read_calib_tr(path: Path) -> np.ndarray:
    """(4,4) Tr (Velodyne -> left camera) from the `Tr:` line of a KITTI calib.txt."""
    if not path.is_file():
        raise DataError(path, "calib.txt not found (needed for Tr, Velodyne -> camera)")
    numbers = tr_numbers(path.read_text().splitlines())
    if numbers is None:
        raise DataError(path, "no 'Tr:' line (Velodyne -> camera transform)")
    return parse_tr(path, numbers)


def _sequence_dir(data_dir: Path, sequence: str | None) -> Path:
    """The folder holding velodyne/: data_dir itself or data_dir/sequences/SS."""
    if (data_dir / "velodyne").is_dir():
        if sequence is not None and sequence.zfill(2) != data_dir.name.zfill(2):
            log.warning("%s is a sequence folder; ignoring sequence %r", data_dir, sequence)
        return data_dir
    root = data_dir / "sequences"
    if not root.is_dir():
        raise DataError(data_dir, "not a KITTI folder: expected sequences/SS/velodyne/ or velodyne/")
    found = sorted(p.name for p in root.iterdir() if p.is_dir())
    if sequence is None:
        if len(found) != 1:
            raise DataError(root, f"choose a sequence; sequences found: {', '.join(found) or 'none'}")
        sequence = found[0]
    name = sequence.zfill(2) if sequence.isdigit() else sequence
    if not (root / name / "velodyne").is_dir():
        raise DataError(root / name, f"no such sequence (with velodyne/); sequences found: {', '.join(found) or 'none'}")
    return root / name


def read_times(path: Path, num_scans: int) -> np.ndarray | None:
    """(num_scans,) scan stamps in seconds from a times.txt (one number per line, one line per
    scan, as KITTI, SC-A-LOAM and FAST_LIO_SLAM write it), or None when there is no such file."""
    if not path.is_file():
        return None
    try:
        times = np.loadtxt(path, dtype=np.float64, ndmin=1).reshape(-1)
    except ValueError as exc:
        raise DataError(path, f"unreadable times ({exc})") from exc
    if len(times) != num_scans:
        raise DataError(path, f"{len(times)} times for {num_scans} scans")
    return times


class KittiDataset:
    """Lazy KITTI odometry sequence; Frame.points in the Velodyne frame, stamps from times.txt (s).

    KITTI scans carry no per-point times, and the reader declares nothing about their motion
    distortion (`azimuth_times` is None; nothing is read from a simulator's world.json either):
    with `data.azimuth_timestamps: auto` the scans themselves decide whether they get times from
    azimuth and are deskewed (slam.odometry.deskew.check_sweep_distortion).
    """

    def __init__(self, data_dir: str | Path, sequence: str | None = None, correct: bool = False):
        """correct: apply kiss-icp's 0.205 deg vertical correction to every scan (off by default)."""
        self.seq_dir = _sequence_dir(Path(data_dir), None if sequence is None else str(sequence))
        self.name = f"kitti_{self.seq_dir.name}"
        self.correct = correct
        self.scan_files = sorted((self.seq_dir / "velodyne").glob("*.bin"))
        if not self.scan_files:
            raise DataError(self.seq_dir / "velodyne", "no .bin scans")
        self.labels_dir = self.seq_dir / "labels"
        self.Tr = read_calib_tr(self.seq_dir / "calib.txt")
        # KITTI's Tr is orthonormal only to ~1e-7: a true inverse (as kiss-icp) makes the round trip exact.
        self.Tr_inv = np.linalg.inv(self.Tr)
        self._stamps = read_times(self.seq_dir / "times.txt", len(self.scan_files))
        self.stamps_source = self.seq_dir / ("times.txt" if self._stamps is not None else "velodyne")
        self.gt_poses = self._read_gt()
        self.azimuth_times = None  # not declared: `auto` decides from the scans

    def _read_gt(self) -> np.ndarray | None:
        seq = self.seq_dir.name
        candidates = [self.seq_dir.parent.parent / "poses" / f"{seq}.txt", self.seq_dir / "poses.txt"]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            return None
        T_cam = read_kitti_poses(path)
        if len(T_cam) != len(self.scan_files):
            raise DataError(path, f"{len(T_cam)} poses for {len(self.scan_files)} scans")
        return self.Tr_inv @ T_cam @ self.Tr

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> Frame:
        index = checked_index(index, len(self))
        path = self.scan_files[index]
        raw = read_bin(path)
        points, keep = check_points(raw, str(path))
        if self.correct:
            points = correct_scan(points)
        labels = None
        label_path = self.labels_dir / f"{path.stem}.label"
        if label_path.is_file():
            labels = read_labels(label_path, len(raw))[keep]
        stamp = None if self._stamps is None else float(self._stamps[index])
        return Frame(index=index, points=points, labels=labels, stamp=stamp)

    def stamps(self) -> np.ndarray | None:
        """(N,) scan times in seconds since the sequence start (times.txt), or None."""
        return None if self._stamps is None else self._stamps.copy()

    def to_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """Velodyne-frame poses (N,4,4) -> left-camera frame, Tr @ T @ inv(Tr), as in poses/SS.txt."""
        return self.Tr @ np.asarray(poses) @ self.Tr_inv

    def from_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """Left-camera poses (N,4,4), as in poses/SS.txt -> Velodyne frame, inv(Tr) @ T @ Tr."""
        return self.Tr_inv @ np.asarray(poses) @ self.Tr
