"""Real keyframe folders as FAST_LIO_SLAM saves them (`Scans/*.pcd`, `times.txt`, `odom_poses.txt`),
run as a user would, with the defaults: `pse-slam run DIR/Scans --dataloader folder --odometry
DIR/odom_poses.txt`. Skipped when ../shared/data/real is absent.

HKU_1 / HKU_2: Livox Avia loops that end where they began; the end-to-start revisit must close and
no accepted loop may join keyframes more than 20 m apart (by the SC-PGO optimised poses, the best
reference there is). Riverside02: 2.4 km of Ouster scans with no revisit; the run must finish with
no accepted loop.
"""
from __future__ import annotations

import csv

import numpy as np
import pytest
from typer.testing import CliRunner

from slam.bench.real_data import REAL_DATA
from slam.cli.main import app

KEYFRAMES = REAL_DATA / "fastlio2_sc-slam_keyframes"


def _run(name: str, out) -> tuple[list[dict], np.ndarray]:
    folder = KEYFRAMES / name
    if not (folder / "Scans").is_dir():
        pytest.skip(f"real keyframe folder {folder} absent (set PSE_SLAM_REAL_DATA)")
    res = CliRunner().invoke(app, ["run", str(folder / "Scans"), "--dataloader", "folder", "--odometry",
                                   str(folder / "odom_poses.txt"), "-o", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert np.loadtxt(out / "poses_kitti.txt").shape == (len(list((folder / "Scans").glob("*.pcd"))), 12)
    accepted = [r for r in csv.DictReader(open(out / "loops.csv")) if r["accepted"] == "1"]
    return accepted, np.loadtxt(folder / "optimized_poses.txt").reshape(-1, 3, 4)[:, :, 3]


@pytest.mark.parametrize("name, revisit_from", [("HKU_1_bag", 230), ("HKU_2_bag", 220)])
def test_livox_loops_close_their_revisit(name, revisit_from, tmp_path):
    accepted, positions = _run(name, tmp_path / name)
    pairs = [(int(r["query"]), int(r["match"])) for r in accepted]
    assert any(q >= revisit_from and m <= 30 for q, m in pairs), pairs  # the end comes back to the start
    gaps = [float(np.linalg.norm(positions[q] - positions[m])) for q, m in pairs]
    assert max(gaps) <= 20.0, list(zip(pairs, gaps))


def test_ouster_without_revisit_finishes_with_no_loop(tmp_path):
    accepted, _ = _run("new_Riverside02_bag_281", tmp_path / "riverside")
    assert accepted == []
