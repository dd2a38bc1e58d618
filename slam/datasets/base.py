"""The typed dataset interface every reader implements."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol, runtime_checkable

import numpy as np


@dataclass
class Frame:
    """One LiDAR scan.

    points: (N,3) float64, metres, in the sensor frame (Velodyne frame for KITTI).
    timestamps: (N,) float64 per-point times normalised to [0, 1] within the sweep, or None.
    labels: (N,) uint32 SemanticKITTI class ids (lower 16 bits of the .label word), or None.
    stamp: scan time in seconds since the sequence start (or absolute), or None.
    """

    index: int
    points: np.ndarray
    timestamps: np.ndarray | None = None
    labels: np.ndarray | None = None
    stamp: float | None = None


@runtime_checkable
class Dataset(Protocol):
    """A sequence of scans, with optional ground truth.

    gt_poses: (N,4,4) ground-truth poses of the *sensor* frame in the world, or None.
    to_gt_frame(poses): maps (N,4,4) sensor-frame poses to the frame ground truth is published in
        (the left camera for KITTI: Tr @ T @ inv(Tr)); identity for formats whose ground truth is
        the sensor itself. Writers use it so output files line up with the dataset's ground truth.
    from_gt_frame(poses): its inverse (pose files in the ground-truth frame -> sensor frame).
    __getitem__ raises slam.errors.BadScanError for an unusable scan (the file named).
    """

    name: str
    gt_poses: np.ndarray | None

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...

    def stamps(self) -> np.ndarray | None: ...

    def to_gt_frame(self, poses: np.ndarray) -> np.ndarray: ...

    def from_gt_frame(self, poses: np.ndarray) -> np.ndarray: ...


class SensorFrameTruth:
    """to_gt_frame / from_gt_frame of a reader with no ground-truth frame of its own (a plain folder,
    a bag): identity both ways."""

    def to_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """Identity: there is no separate ground-truth frame."""
        return np.asarray(poses)

    def from_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """Identity, the inverse of to_gt_frame."""
        return np.asarray(poses)


def iterate(dataset: Dataset) -> Iterator[Frame]:
    """Frames in order."""
    for i in range(len(dataset)):
        yield dataset[i]


def checked_index(index: int, length: int) -> int:
    """`index` as a position in [0, length) (negative counts from the end); IndexError outside."""
    if not -length <= index < length:
        raise IndexError(index)
    return index % length


def check_points(points: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate a scan: returns ((M,3) float64 finite points, (N,) bool mask of the rows kept).

    Apply the mask to labels/timestamps too. Raises BadScanError naming `source` when the array
    has the wrong shape or no finite point remains (empty, all NaN/inf). Points farther than
    1e5 m are treated as corrupt and dropped as well.
    """
    from slam.errors import BadScanError

    if points.ndim != 2 or points.shape[1] < 3:
        raise BadScanError(source, f"expected an (N,3+) point array, got shape {points.shape}")
    raw = points[:, :3]
    # False for NaN and inf too; on the input's own dtype, per column (no (N,3) temporaries)
    keep = (np.abs(raw[:, 0]) < 1e5) & (np.abs(raw[:, 1]) < 1e5) & (np.abs(raw[:, 2]) < 1e5)
    if not keep.any():
        raise BadScanError(source, "scan has no usable points (empty, or all NaN/inf/huge)")
    xyz = np.ascontiguousarray(raw, dtype=np.float64)
    return (xyz if keep.all() else xyz[keep]), keep


def normalise_times(times: np.ndarray) -> np.ndarray:
    """Per-point times (any unit, any offset) mapped linearly to [0, 1] float64 within the sweep.

    A constant or non-finite-only array maps to zeros; non-finite entries map to 0.
    """
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    finite = np.isfinite(t)
    if not finite.any():
        return np.zeros_like(t)
    lo, hi = t[finite].min(), t[finite].max()
    out = np.zeros_like(t)
    if hi > lo:
        out[finite] = (t[finite] - lo) / (hi - lo)
    return out


class Subsequence:
    """Scans [start, stop) of another dataset, re-indexed from 0, with its ground truth and
    stamps cut the same way (a second session over part of a sequence, for example)."""

    def __init__(self, dataset: Dataset, start: int = 0, stop: int | None = None):
        n = len(dataset)
        self.base, self.start = dataset, max(0, min(int(start), n))
        self.stop = n if stop is None else max(self.start, min(int(stop), n))
        self.name = f"{dataset.name}[{self.start}:{self.stop}]"
        gt = dataset.gt_poses
        self.gt_poses = None if gt is None else gt[self.start:self.stop]
        self.azimuth_times = getattr(dataset, "azimuth_times", False)

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, index: int) -> Frame:
        frame = self.base[self.start + checked_index(index, len(self))]
        frame.index -= self.start
        return frame

    def stamps(self) -> np.ndarray | None:
        stamps = self.base.stamps()
        return None if stamps is None else np.asarray(stamps)[self.start:self.stop]

    def to_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        return self.base.to_gt_frame(poses)

    def from_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        return self.base.from_gt_frame(poses)
