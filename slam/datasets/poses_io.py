"""Pose files: KITTI rows (12 numbers, row-major 3x4) and TUM lines (t x y z qx qy qz qw).

Readers return (N,4,4) float64 transforms of a frame in the world, in whatever frame the file
uses (the left camera for KITTI ground truth); converting frames is the dataset's job.
Malformed lines raise DataError naming the file and the 1-based line number.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slam import geometry
from slam.errors import DataError


def _numeric_lines(path: Path, width: int, comments: bool) -> np.ndarray:
    """(N, width) float64 of the non-blank lines of `path` (and non-'#' lines when `comments`)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(path, f"cannot read pose file ({exc.strerror or exc})") from exc
    rows: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or (comments and stripped.startswith("#")):
            continue
        tokens = stripped.replace(",", " ").split()
        if len(tokens) != width:
            raise DataError(path, f"line {number}: expected {width} numbers, got {len(tokens)}")
        try:
            values = [float(tok) for tok in tokens]
        except ValueError as exc:
            raise DataError(path, f"line {number}: not a number ({exc})") from exc
        if not np.all(np.isfinite(values)):
            raise DataError(path, f"line {number}: non-finite value")
        rows.append(values)
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N,4,4) poses from a KITTI file: one line of 12 numbers (3x4 row-major) per pose."""
    return geometry.from_kitti_rows(_numeric_lines(Path(path), 12, comments=False))


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    """Write (N,4,4) poses as KITTI rows (no header, space separated)."""
    np.savetxt(Path(path), geometry.to_kitti_rows(np.asarray(poses)), fmt="%.9e")


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """((N,) stamps in seconds, (N,4,4) poses) from a TUM file: `t x y z qx qy qz qw`, '#' comments."""
    rows = _numeric_lines(Path(path), 8, comments=True)
    poses = np.stack([geometry.from_xyz_quat(r[1:]) for r in rows]) if len(rows) else np.zeros((0, 4, 4))
    return rows[:, 0].copy(), poses


def write_tum_poses(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write TUM lines `t x y z qx qy qz qw` (stamps in seconds, quaternion scalar last)."""
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    rows = [np.concatenate([[t], geometry.to_xyz_quat(T)]) for t, T in zip(stamps, poses)]
    np.savetxt(Path(path), np.asarray(rows).reshape(-1, 8), fmt="%.9f")
