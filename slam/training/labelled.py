"""Labelled clouds from a KITTI-layout sequence, for training and measuring the segmenters.

Reads velodyne/*.bin, labels/*.label, calib.txt and poses/NN.txt (left-camera frame) and builds
single scans or keyframe-like local maps: consecutive scans merged into the middle scan's sensor
frame, voxel-downsampled and cropped, as `slam.local_maps.builders` does. Numpy only; no slam orchestration.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam import geometry
from slam.datasets.kitti import read_bin, read_calib_tr
from slam.datasets.poses_io import read_kitti_poses


@dataclass
class LabelledCloud:
    """points (N,3) float32 m in a sensor frame (z up); labels (N,) uint32 SemanticKITTI ids; view:
    the sweep of the frame's own scan (`LocalMap.view`)."""

    points: np.ndarray
    labels: np.ndarray
    view: np.ndarray | None = None


class LabelledSequence:
    """One sequence folder (…/sequences/NN) with its labels and ground-truth poses (Velodyne frame)."""

    def __init__(self, sequence_dir: Path):
        self.dir = Path(sequence_dir)
        self.scans = sorted((self.dir / "velodyne").glob("*.bin"))
        T_cam = read_kitti_poses(self.dir.parent.parent / "poses" / f"{self.dir.name}.txt")
        # T_velo = Tr^-1 T_cam Tr (docs/design.md, "Frames and conventions")
        self.poses = geometry.change_frame(T_cam, read_calib_tr(self.dir / "calib.txt"))[: len(self.scans)]
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.scans)

    def scan(self, k: int) -> LabelledCloud:
        pts = read_bin(self.scans[k])[:, :3]
        lab = np.fromfile(self.dir / "labels" / f"{self.scans[k].stem}.label", dtype=np.uint32)
        return LabelledCloud(pts, lab, pts)

    def local_map(self, centre: int, num_scans: int = 5, voxel: float = 0.3, max_range: float = 60.0) -> LabelledCloud:
        """Scans centre-num_scans//2 .. (num_scans of them, shifted to stay inside the sequence), each
        voxelised at `voxel` m within `max_range` m, merged into the sensor frame of scan `centre`
        and voxelised again, as slam.local_maps.builders builds a keyframe's map."""
        lo = max(0, min(centre - num_scans // 2, len(self) - num_scans))
        T_c_world = geometry.inv(self.poses[centre])
        chunks, labels = [], []
        for k in range(lo, min(lo + num_scans, len(self))):
            pts, lab = self._downsampled(k, voxel, max_range)
            chunks.append(geometry.transform_points(T_c_world @ self.poses[k], pts))
            labels.append(lab)
        view = chunks[centre - lo].astype(np.float32)
        pts, lab = np.concatenate(chunks), np.concatenate(labels)
        near = np.einsum("ij,ij->i", pts, pts) < max_range**2
        pts, lab, _ = geometry.voxel_downsample(pts, voxel, lab, rows=near)
        return LabelledCloud(pts.astype(np.float32), lab, view)

    def _downsampled(self, k: int, voxel: float, max_range: float) -> tuple[np.ndarray, np.ndarray]:
        """Scan k voxelised (float64 points, labels), kept for the next maps (a few MB per scan)."""
        key = (k, voxel, max_range)
        if key not in self._cache:
            s = self.scan(k)
            near = np.einsum("ij,ij->i", s.points, s.points) < max_range**2
            pts, lab, _ = geometry.voxel_downsample(s.points[near].astype(np.float64), voxel, s.labels[near])
            self._cache[key] = (pts, lab)
        return self._cache[key]

