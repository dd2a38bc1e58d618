"""A plain folder of scans: KITTI-style .bin (float32 x,y,z,r), .pcd and .ply (through open3d).

Files are taken in natural name order (scan2 before scan10). Points are in each file's own frame,
taken as the sensor frame, metres. Per-point times come from a `t`, `time` or `timestamp` field of a
.pcd/.ply when present. Scan stamps come from a `times.txt` (one line per scan, seconds) in the
folder or beside it, as the keyframe folders of SC-A-LOAM and FAST_LIO_SLAM have it (`DIR/Scans/*.pcd`,
`DIR/times.txt`); without one, stamps() is None and the runner assumes `data.scan_rate_hz`. No
ground truth.
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from slam.datasets.base import Frame, SensorFrameTruth, check_points, checked_index, normalise_times
from slam.datasets.kitti import read_bin, read_times
from slam.errors import BadScanError, DataError, DependencyError

log = logging.getLogger(__name__)

SUFFIXES = (".bin", ".pcd", ".ply")
TIME_FIELDS = ("t", "time", "timestamp")
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}


def natural_key(path: Path) -> list[int | str]:
    """Sort key that orders digit runs by value: scan2 < scan10."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def check_ply_size(path: Path) -> None:
    """BadScanError if a binary .ply is shorter than its header promises (open3d reads it silently)."""
    with path.open("rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise BadScanError(path, "not a PLY file (no 'ply' magic or no end_header)")
    lines = head[:end].decode("ascii", "replace").splitlines()
    if not any(line.startswith("format binary") for line in lines):
        return  # ASCII: open3d reports nothing either way, leave it to check_points
    need, sizes_known = 0, True
    count, row = 0, 0
    for line in lines + ["element end 0"]:
        words = line.split()
        if words[:1] == ["element"]:
            need += count * row
            count, row = int(words[2]), 0
        elif words[:1] == ["property"]:
            if words[1] == "list" or words[1] not in _PLY_SIZES:
                sizes_known = False
            else:
                row += _PLY_SIZES[words[1]]
    body = path.stat().st_size - (end + len(b"end_header\n"))
    if sizes_known and body < need:
        raise BadScanError(path, f"truncated PLY: {body} data bytes, header needs {need}")


def read_open3d(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """((N,3) float64 points, (N,) raw per-point times or None) of a .pcd/.ply via open3d."""
    try:
        import open3d as o3d
    except ImportError as exc:
        raise DependencyError("reading .pcd/.ply needs open3d (pip install open3d; apt-get install libusb-1.0-0)") from exc
    if path.suffix.lower() == ".ply":
        check_ply_size(path)
    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point or len(cloud.point["positions"]) == 0:
        raise BadScanError(path, "open3d read no points (corrupt, truncated or empty file)")
    xyz = cloud.point["positions"].numpy().astype(np.float64)
    name = next((n for n in TIME_FIELDS if n in cloud.point), None)
    times = cloud.point[name].numpy().reshape(-1).astype(np.float64) if name else None
    return xyz, times


def read_scan_file(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """((N,3+) raw points, (N,) raw per-point times or None) of one .bin/.pcd/.ply scan."""
    if path.suffix.lower() == ".bin":
        return read_bin(path), None
    return read_open3d(path)


class FolderDataset(SensorFrameTruth):
    """Lazy reader of every .bin/.pcd/.ply in one folder (not recursive)."""

    def __init__(self, data_dir: str | Path):
        self.folder = Path(data_dir)
        if not self.folder.is_dir():
            raise DataError(self.folder, "not a folder")
        files = [p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES]
        if not files:
            raise DataError(self.folder, f"no scans ({', '.join(SUFFIXES)}) in the folder")
        self.scan_files = sorted(files, key=natural_key)
        if len({p.suffix.lower() for p in files}) > 1:
            log.warning("%s mixes scan formats: %s", self.folder, sorted({p.suffix for p in files}))
        self.name = self.folder.name
        self.gt_poses: np.ndarray | None = None
        self._stamps, self.stamps_source = None, None
        for path in (self.folder / "times.txt", self.folder.parent / "times.txt"):
            self._stamps = read_times(path, len(self.scan_files))
            if self._stamps is not None:
                self.stamps_source = path
                log.info("%s: scan stamps from %s", self.folder, path)
                break

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> Frame:
        index = checked_index(index, len(self))
        path = self.scan_files[index]
        raw, times = read_scan_file(path)
        points, keep = check_points(raw, str(path))
        timestamps = None if times is None else normalise_times(times[keep])
        return Frame(index=index, points=points, timestamps=timestamps)

    def stamps(self) -> np.ndarray | None:
        """(N,) scan stamps (s) from times.txt, or None when the folder has none."""
        return None if self._stamps is None else self._stamps.copy()
