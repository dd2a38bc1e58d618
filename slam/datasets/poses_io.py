"""Pose files: KITTI rows (12 numbers, row-major 3x4) and TUM lines (t x y z qx qy qz qw).

The one place pose files are read and written (readers, results folder, `pse-slam evaluate`).
Readers return (N,4,4) float64 transforms in whatever frame the file uses (the left camera for
KITTI ground truth); converting frames is the dataset's job. Blank lines and '#' lines are
skipped; commas count as separators. Malformed content raises DataError naming the file and the
1-based line. Writers are atomic (temporary file in the same folder, then os.replace), so a
results file is never seen half written.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from slam import geometry
from slam.errors import DataError

KITTI_COLUMNS, TUM_COLUMNS = 12, 8


def _is_data(fields: list[str]) -> bool:
    """Whether a split line holds a pose (not blank, not a '#' comment)."""
    return bool(fields) and not fields[0].startswith("#")


def pose_line_numbers(path: str | Path) -> list[int]:
    """1-based line number of each pose of a file read by read_poses (for error messages)."""
    with Path(path).open() as f:
        return [n for n, line in enumerate(f, start=1) if _is_data(line.replace(",", " ").split())]


def _parse_rows(path: Path, widths: tuple[int, ...]) -> np.ndarray:
    """(N,C) float rows of a whitespace-separated file, C one of `widths` (fixed by the first line)."""
    if not path.is_file():
        raise DataError(path, "file not found")
    rows: list[list[float]] = []
    ncols = None
    with path.open() as f:
        for lineno, line in enumerate(f, start=1):
            fields = line.replace(",", " ").split()
            if not _is_data(fields):
                continue
            if ncols is None and len(fields) in widths:
                ncols = len(fields)
            if len(fields) != (ncols or -1):
                expected = ncols or " or ".join(map(str, widths))
                raise DataError(path, f"line {lineno}: {len(fields)} columns, expected {expected}")
            try:
                values = [float(x) for x in fields]
            except ValueError:
                raise DataError(path, f"line {lineno}: non-numeric value in {line.strip()!r}") from None
            if not np.all(np.isfinite(values)):
                raise DataError(path, f"line {lineno}: NaN or inf value")
            rows.append(values)
    if not rows:
        raise DataError(path, "no poses (empty file)")
    return np.asarray(rows, dtype=float)


def _tum_to_poses(path: Path, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    bad = np.flatnonzero(norms < 1e-6)
    if bad.size:
        raise DataError(path, f"pose {bad[0] + 1}: zero quaternion")
    poses = np.stack([geometry.from_xyz_quat(np.r_[r[1:4], r[4:8] / n]) for r, n in zip(rows, norms)])
    return rows[:, 0].copy(), poses


def read_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Poses (N,4,4) and timestamps (N,) in s (None for KITTI) of a KITTI or TUM file (by column count)."""
    path = Path(path)
    rows = _parse_rows(path, (KITTI_COLUMNS, TUM_COLUMNS))
    if rows.shape[1] == KITTI_COLUMNS:
        return geometry.from_kitti_rows(rows), None
    stamps, poses = _tum_to_poses(path, rows)
    return poses, stamps


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N,4,4) poses from a KITTI file: one line of 12 numbers (3x4 row-major) per pose."""
    return geometry.from_kitti_rows(_parse_rows(Path(path), (KITTI_COLUMNS,)))


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """((N,) stamps in seconds, (N,4,4) poses) from a TUM file: `t x y z qx qy qz qw`."""
    path = Path(path)
    return _tum_to_poses(path, _parse_rows(path, (TUM_COLUMNS,)))


def _atomic_write(path: Path, rows: np.ndarray, fmt: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            np.savetxt(f, rows, fmt=fmt)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_kitti(path: str | Path, poses: np.ndarray) -> None:
    """Write (N,4,4) poses as KITTI rows (12 numbers a line)."""
    _atomic_write(Path(path), geometry.to_kitti_rows(np.asarray(poses, dtype=float)), "%.9e")


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    """Write (N,) timestamps in s and (N,4,4) poses as TUM lines `t x y z qx qy qz qw`."""
    poses = np.asarray(poses, dtype=float)
    stamps = np.asarray(stamps, dtype=float).reshape(-1)
    if len(stamps) != len(poses):
        raise DataError(path, f"{len(stamps)} timestamps for {len(poses)} poses")
    rows = np.stack([np.r_[t, geometry.to_xyz_quat(T)] for t, T in zip(stamps, poses)]).reshape(-1, 8)
    _atomic_write(Path(path), rows, "%.9f")
