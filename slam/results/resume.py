"""Resume an interrupted run from what its results folder holds (`pse-slam run ... --resume`).

The runner writes as it goes: one odometry row per scan (odometry_kitti.txt) and one loops.csv row
per verified candidate, with ICP's verdict and the loop's information. A resumed run replays the
scans already done with those odometry poses (no KISS-ICP registration) and those ICP results
(no ICP), which rebuilds keyframes, local maps, descriptors and the pose graph; then KISS-ICP is
primed with the last scans at their poses and the run goes on from the first scan not done.
"""
from __future__ import annotations

import copy
import csv
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam import geometry
from slam.errors import ConfigError, DataError, SlamError
from slam.results.writer import information_from_row, loop_pose_from_row
from verification.types import VerificationResult

logger = logging.getLogger(__name__)


@dataclass
class ResumeState:
    """odometry: (M,4,4) T_world_scan of the scans already done, in the run's world frame.
    verified: ICP results by (query scan, match scan)."""

    odometry: np.ndarray
    sigma: np.ndarray  # (M,) the odometry uncertainty each scan's local-map update had (NaN: unknown)
    verified: dict[tuple[int, int], VerificationResult] = field(default_factory=dict)

    def result(self, query_scan: int, match_scan: int) -> VerificationResult | None:
        """A copy of the stored ICP result of that pair (the consistency checks edit results)."""
        found = self.verified.get((query_scan, match_scan))
        return None if found is None else copy.deepcopy(found)


class ReplayVerifier:
    """Verifies loop candidates as `verifier` does, except the pairs an interrupted run already
    verified once `load` has given it that run's results: those get its ICP result again (no ICP),
    so the replay rebuilds the same graph. A resumed run's SlamPipeline takes it as its verifier."""

    def __init__(self, verifier):
        self.verifier = verifier
        self._state: ResumeState | None = None
        self._scan_of = None

    def load(self, state: ResumeState, scan_of) -> None:
        """state: what the interrupted run verified; scan_of(keyframe id) -> its scan index, or None
        for a saved map's keyframe (its scan indices are another run's)."""
        self._state, self._scan_of = state, scan_of

    def verify(self, query_map, match_map, guesses, keys=None, keep_best=None) -> VerificationResult:
        if self._state is not None and keys is not None:
            scans = [self._scan_of(k) for k in keys]
            found = None if None in scans else self._state.result(*scans)
            if found is not None:
                return found
        return self.verifier.verify(query_map, match_map, guesses, keys=keys, keep_best=keep_best)


def load_resume(folder: Path, config_text: str, from_gt_frame, anchor: np.ndarray) -> ResumeState:
    """Read an interrupted run's folder. config_text: this run's config as YAML, which must be
    the one the folder was made with. from_gt_frame, anchor: as the runner writes (rows are
    to_gt_frame(anchor @ T_world_scan)). A partly written last odometry row is dropped."""
    folder = Path(folder)
    for name in ("config.yaml", "odometry_kitti.txt", "loops.csv"):
        if not (folder / name).is_file():
            raise DataError(folder / name, "missing: nothing to resume (run without --resume)")
    if (folder / "metrics.json").is_file():
        raise SlamError(f"{folder}: the run is complete (metrics.json exists); nothing to resume")
    if (folder / "config.yaml").read_text() != config_text:
        raise ConfigError(f"{folder / 'config.yaml'}: the interrupted run used another config; resume with the "
                          f"same options, or -c {folder / 'config.yaml'}")
    rows = _odometry_rows(folder / "odometry_kitti.txt")
    odometry = geometry.inv(anchor) @ from_gt_frame(geometry.from_kitti_rows(rows)) if len(rows) else np.zeros((0, 4, 4))
    state = ResumeState(odometry, _sigmas(folder / "odometry_sigma.txt", len(odometry)))
    path = folder / "loops.csv"
    with open(path, newline="") as f:
        for line, row in enumerate(csv.DictReader(f), start=2):
            if row.get("reason", "").startswith("injected"):
                continue  # planted for testing, planted again
            try:
                key = (int(row["query"]), int(row["match"]))
                T = loop_pose_from_row(row)
                info = information_from_row(row["information"])
                verified = row["verified"] == "1"
                values = [float(row[k]) for k in ("fitness", "rmse", "overlap")]
            except (KeyError, TypeError, ValueError):
                if line == 2 or row.get("information") is None:
                    raise DataError(path, f"line {line}: not a loops.csv this version can resume from") from None
                logger.warning("%s: line %d unreadable (interrupted while writing?); it is verified again", path, line)
                continue
            reason = "accepted" if verified else row["reason"]
            state.verified[key] = VerificationResult(verified, T, info, *values, reason, initial_guess="resumed")
    logger.info("resuming %s: %d scans done, %d verified loops stored", folder, len(odometry), len(state.verified))
    return state


def _sigmas(path: Path, n: int) -> np.ndarray:
    """(n,) per-scan odometry sigmas; NaN where the file has none. The file is cut (or padded)
    to n lines, so the resumed run's lines line up with the odometry rows again."""
    out = np.full(n, np.nan)
    if path.is_file():
        for k, line in enumerate(path.read_text().splitlines()[:n]):
            try:
                out[k] = float(line)
            except ValueError:
                pass
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(f"{v:.6g}\n" for v in out))
    os.replace(tmp, path)
    return out


def _odometry_rows(path: Path) -> np.ndarray:
    """(M,12) complete rows; a partial or corrupt row is only allowed last (then the file is cut there)."""
    good, lines = [], path.read_text().splitlines()
    for k, line in enumerate(lines):
        try:
            values = np.array(line.split(), dtype=float)
        except ValueError:
            values = np.zeros(0)
        if values.shape != (12,) or not np.isfinite(values).all():
            if k != len(lines) - 1:
                raise DataError(path, f"line {k + 1} is not a KITTI pose row; cannot resume from this file")
            logger.warning("%s: last row incomplete (interrupted while writing); it is recomputed", path)
            tmp = path.with_name(f".{path.name}.tmp")
            tmp.write_text("".join(l + "\n" for l in lines[:k]))
            os.replace(tmp, path)
            break
        good.append(values)
    return np.array(good).reshape(-1, 12)
