"""One short end-to-end run: simulate a small town, run SLAM through the CLI, check the results folder.

The route returns to its start after ~30 s; the error after loop closure must be below the
odometry's and every accepted loop within 1 m / 5 deg of ground truth.
"""
import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from slam import geometry
from slam.cli.main import app
from slam.datasets import get_dataset
from slam.evaluation.loops import accepted_loop_errors
from slam.simulation import SimParams, simulate

SMALL = SimParams(blocks_x=3, blocks_y=2, explore_edges=3, revisit_edges=1, num_scans=400,
                  num_beams=32, azimuth_steps=900)


@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("town")
    simulate(root, seed=0, params=SMALL)
    return root


@pytest.fixture(scope="module")
def results(small_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    res = CliRunner().invoke(app, ["run", str(small_world), "--sequence", "00", "--output", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "ATE" in res.output
    return out


def test_results_folder_contract(results):
    for name in ["poses_kitti.txt", "poses_tum.txt", "odometry_kitti.txt", "loops.csv", "graph.g2o",
                 "config.yaml", "metrics.json"]:
        assert (results / name).is_file(), name
    assert np.loadtxt(results / "poses_kitti.txt").shape == (SMALL.num_scans, 12)
    assert np.loadtxt(results / "odometry_kitti.txt").shape == (SMALL.num_scans, 12)
    assert np.loadtxt(results / "poses_tum.txt").shape == (SMALL.num_scans, 8)


def test_loop_closure_cuts_error_and_loops_are_right(results, small_world):
    metrics = json.loads((results / "metrics.json").read_text())
    traj = metrics["trajectory"]
    assert metrics["loops"]["accepted"] >= 1
    assert traj["after"]["ate_rmse_m"] < traj["before"]["ate_rmse_m"]
    assert metrics["loops"]["wrong"] == 0
    assert metrics["oracle"] == []  # the simulator writes labels; the default segmenter does not read them
    # Recompute loop errors from loops.csv in the sensor frame, as an outside checker would.
    ds = get_dataset("kitti", small_world, sequence="00")
    rows = [r for r in csv.DictReader(open(results / "loops.csv")) if r["accepted"] == "1"]
    loops = [(int(r["query"]), int(r["match"]),
              geometry.from_xyz_quat([float(r[k]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")])) for r in rows]
    errors = accepted_loop_errors(loops, ds.gt_poses)
    assert errors and max(e[0] for e in errors) < 1.0 and max(e[1] for e in errors) < 5.0


def test_outputs_are_in_the_ground_truth_frame(results, small_world):
    ds = get_dataset("kitti", small_world, sequence="00")
    cam = ds.to_gt_frame(ds.gt_poses)
    est = geometry.from_kitti_rows(np.loadtxt(results / "poses_kitti.txt"))
    # Both start at the first ground-truth pose and stay close (no alignment needed).
    assert np.allclose(est[0], cam[0], atol=1e-6)
    assert np.linalg.norm(est[:, :3, 3] - cam[:, :3, 3], axis=1).max() < 5.0


def test_oracle_labels_only_when_asked_and_then_said(small_world, tmp_path):
    cfg = tmp_path / "labels.yaml"
    cfg.write_text("loop_closure:\n  pse_match:\n    segmenter: labels\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["run", str(small_world), "-s", "00", "-c", str(cfg), "-o", str(out),
                                   "--no-progress", "--max-scans", "60"])
    assert res.exit_code == 0, res.output
    assert "ORACLE: oracle labels" in res.output
    assert json.loads((out / "metrics.json").read_text())["oracle"][0].startswith("oracle labels")
    assert "oracle labels" in (out / "report.html").read_text()


def test_oracle_labels_named_for_every_descriptor_that_reads_them():
    from slam.config import SlamConfig
    from slam.results.metrics import oracle_inputs

    cfg = SlamConfig()
    assert oracle_inputs(cfg) == []
    for descriptor in ("pse-match", "pse-match-sc"):
        asked = cfg.model_copy(deep=True)
        asked.loop_closure.descriptor, asked.loop_closure.pse_match.segmenter = descriptor, "labels"
        assert oracle_inputs(asked)[0].startswith("oracle labels"), descriptor
