"""KITTI / SemanticKITTI layout output for the synthetic sequence.

OUT/sequences/00/velodyne/NNNNNN.bin   float32 x y z intensity, sensor (Velodyne) frame, metres
OUT/sequences/00/labels/NNNNNN.label   uint32: class id (lower 16 bits) | instance id << 16
OUT/sequences/00/calib.txt             P0..P3 and Tr (Velodyne -> left camera), KITTI 00's unless given
OUT/sequences/00/times.txt             scan time in seconds, one line per scan
OUT/sequences/00/world.json            seed, params, number of scans, whether complete
OUT/poses/00.txt                       ground truth in the left-camera frame: Tr @ T_velo @ inv(Tr), or as given
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from slam import geometry

if TYPE_CHECKING:
    from slam.simulation.params import SimParams
    from slam.simulation.sensor import Scan

log = logging.getLogger(__name__)

# KITTI odometry sequence 00 calibration (2011_10_03): Tr maps Velodyne points into the left gray camera
# (x right, y down, z forward); P0..P3 are its rectified projection matrices.
TR_VELO_TO_CAM = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0]])
_P = {"P0": (0.0, 0.0, 0.0), "P1": (-3.861448e02, 0.0, 0.0),
      "P2": (4.538225e01, -1.130887e-01, 3.779761e-03), "P3": (-3.372877e02, 2.369057e00, 4.915215e-03)}


def velo_to_cam_poses(poses: np.ndarray, tr: np.ndarray = TR_VELO_TO_CAM) -> np.ndarray:
    """(N,4,4) Velodyne poses in the world -> KITTI ground truth (left camera): Tr @ T @ inv(Tr)."""
    return geometry.change_frame(poses, geometry.inv(tr))


def calib_text(tr: np.ndarray = TR_VELO_TO_CAM) -> str:
    """calib.txt content: P0..P3 (3x4, row-major, KITTI 00's) and Tr (4,4) Velodyne -> left camera."""
    lines = []
    for name, (tx, ty, tz) in _P.items():
        P = [7.188560e02, 0.0, 6.071928e02, tx, 0.0, 7.188560e02, 1.852157e02, ty, 0.0, 0.0, 1.0, tz]
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(tr)[:3].ravel()))
    return "\n".join(lines) + "\n"


def _write_atomic(path: Path, data: bytes) -> None:
    """Write via a temporary file and rename, so a file that exists is complete."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class KittiWriter:
    """Writes one synthetic sequence (00) under `root`; knows whether a matching one is already there.

    tr: (4,4) Velodyne -> left camera for calib.txt and the ground truth (default KITTI 00's); extra:
    more manifest entries that a matching run must share (e.g. a hash of given poses)."""

    def __init__(self, root: Path, seed: int, params: SimParams, num_scans: int, *,
                 tr: np.ndarray = TR_VELO_TO_CAM, extra: dict | None = None):
        self.root, self.n, self.tr = Path(root), num_scans, np.asarray(tr, dtype=float)
        self.sequence_dir = self.root / "sequences" / "00"
        self.velodyne, self.labels = self.sequence_dir / "velodyne", self.sequence_dir / "labels"
        self.manifest = {"generator": "slam.simulation", "format": 1, "seed": int(seed), "num_scans": num_scans,
                         "params": params.model_dump(mode="json"), **(extra or {})}

    def _read_manifest(self) -> dict | None:
        try:
            return json.loads((self.sequence_dir / "world.json").read_text())
        except (OSError, ValueError):
            return None

    def _matches(self, m: dict | None) -> bool:
        return m is not None and all(m.get(k) == v for k, v in self.manifest.items())

    def is_complete(self) -> bool:
        """True when world.json matches seed/params/length, says complete and every scan file is there."""
        m = self._read_manifest()
        if not (self._matches(m) and m.get("complete")):
            return False
        return (len(list(self.velodyne.glob("*.bin"))) == self.n and len(list(self.labels.glob("*.label"))) == self.n
                and (self.root / "poses" / "00.txt").is_file())

    def begin(self, stamps: np.ndarray, poses: np.ndarray, frame: str = "velodyne") -> None:
        """Write calib, times, ground truth and an incomplete world.json. Scans of a matching interrupted
        run are kept; otherwise old scan files are removed. poses: (N,4,4) ground truth, Velodyne poses in
        the world (written as Tr @ T @ inv(Tr)) or, with frame="camera", left-camera poses written as given."""
        keep = self._matches(self._read_manifest())
        for d in (self.velodyne, self.labels, self.root / "poses"):
            d.mkdir(parents=True, exist_ok=True)
        if not keep:
            for f in [*self.velodyne.glob("[0-9]*.bin"), *self.labels.glob("[0-9]*.label")]:
                f.unlink()
        (self.sequence_dir / "calib.txt").write_text(calib_text(self.tr))
        (self.sequence_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in stamps))
        cam = np.asarray(poses, dtype=float) if frame == "camera" else velo_to_cam_poses(poses, self.tr)
        rows = geometry.to_kitti_rows(cam)
        (self.root / "poses" / "00.txt").write_text("".join(" ".join(f"{v:.12e}" for v in r) + "\n" for r in rows))
        self._write_manifest(complete=False)

    def _write_manifest(self, complete: bool) -> None:
        _write_atomic(self.sequence_dir / "world.json",
                      json.dumps({**self.manifest, "complete": complete}, indent=1, sort_keys=True).encode())

    def has_scan(self, k: int) -> bool:
        return (self.velodyne / f"{k:06d}.bin").is_file() and (self.labels / f"{k:06d}.label").is_file()

    def write_scan(self, k: int, scan: Scan) -> None:
        pts = np.column_stack([scan.points, scan.intensity]).astype(np.float32)
        words = (scan.labels | (scan.instances << 16)).astype(np.uint32)
        _write_atomic(self.labels / f"{k:06d}.label", words.tobytes())
        _write_atomic(self.velodyne / f"{k:06d}.bin", pts.tobytes())

    def finish(self) -> None:
        self._write_manifest(complete=True)
        log.info("wrote %d synthetic scans to %s", self.n, self.sequence_dir)

    def write_scans(self, cast: Callable[[int], Scan], progress: Callable[[int, int], None] | None = None) -> Path:
        """Every scan k < n not on disk yet, cast(k), then `finish`; progress(done, n) after each scan
        (those kept from an interrupted run too). Returns the sequence folder."""
        for k in range(self.n):
            if not self.has_scan(k):
                self.write_scan(k, cast(k))
            if progress is not None:
                progress(k + 1, self.n)
        self.finish()
        return self.sequence_dir
