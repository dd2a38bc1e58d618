"""The command line: user mistakes give one clear line, bad scans inside a run are skipped and counted."""
import json
import shutil

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from slam import __version__
from slam.cli.main import app
from slam.simulation import SimParams, simulate

TINY = SimParams(num_scans=30, num_beams=16, azimuth_steps=400)
runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    simulate(root, seed=3, params=TINY)
    return root


def _invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_version_and_dump_config(tmp_path):
    assert __version__ in _invoke("--version").output
    res = _invoke("dump-config")
    assert res.exit_code == 0
    assert set(yaml.safe_load(res.output)) >= {"data", "odometry", "loop_closure", "verification", "pose_graph"}


def test_missing_sequence_is_one_line(tiny_world):
    res = _invoke("run", tiny_world, "--sequence", "07")
    assert res.exit_code == 1
    assert "error:" in res.output and "07" in res.output and "Traceback" not in res.output


def test_config_typo_is_reported(tiny_world, tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("keyframes:\n  distanse_m: 3\n")
    res = _invoke("run", tiny_world, "--sequence", "00", "--config", cfg)
    assert res.exit_code == 1 and "distanse_m" in res.output and "bad.yaml" in res.output


def test_unknown_descriptor_and_dataloader(tiny_world):
    assert "unknown descriptor" in _invoke("run", tiny_world, "-s", "00", "--descriptor", "nope").output
    res = _invoke("run", tiny_world, "-d", "velodyne9000")
    assert res.exit_code == 1 and "kitti" in res.output


def test_bad_scans_are_skipped_and_counted(tiny_world, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(tiny_world, data)
    velodyne = data / "sequences" / "00" / "velodyne"
    truncated = velodyne / "000010.bin"
    truncated.write_bytes(truncated.read_bytes()[:-6])  # not a multiple of 16 bytes
    nan_scan = velodyne / "000011.bin"
    n = nan_scan.stat().st_size // 16
    np.full((n, 4), np.nan, np.float32).tofile(nan_scan)
    (velodyne / "000000.bin").write_bytes(b"")  # an empty first scan: outputs must still align
    (data / "sequences" / "00" / "labels").rename(data / "sequences" / "00" / "labels_off")
    out = tmp_path / "res"
    res = _invoke("run", data, "-s", "00", "-o", out, "--no-progress")
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["skipped_scans"] == 3
    assert np.loadtxt(out / "poses_kitti.txt").shape == (TINY.num_scans, 12)
    assert np.loadtxt(out / "odometry_kitti.txt").shape == (TINY.num_scans, 12)


def test_evaluate_identical_is_zero(tiny_world):
    gt = tiny_world / "poses" / "00.txt"
    res = _invoke("evaluate", gt, gt)
    assert res.exit_code == 0
    assert json.loads(res.output)["after"]["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9)


def test_evaluate_bad_file(tmp_path, tiny_world):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    res = _invoke("evaluate", tiny_world / "poses" / "00.txt", bad)
    assert res.exit_code == 1 and "bad.txt" in res.output and "line 1" in res.output


def test_describe_one_row_per_scan(tiny_world, tmp_path):
    out = tmp_path / "d.npy"
    res = _invoke("describe", tiny_world, "-s", "00", "--descriptor", "scan-context", "-o", out)
    assert res.exit_code == 0, res.output
    rows = np.load(out)
    assert rows.shape[0] == TINY.num_scans and np.isfinite(rows).all()
    # Consecutive scans are nearer to each other than to a scan far along the route.
    assert np.linalg.norm(rows[1] - rows[0]) < np.linalg.norm(rows[29] - rows[0])


def test_the_run_summary_says_whether_the_edge_noise_fit_was_applied(capsys):
    from types import SimpleNamespace

    from slam.cli.run import _print_summary
    from slam.noise_fit import NoiseScales

    def summary(scales):
        metrics = {"fps": 10.0, "peak_memory_mb": 100.0, "noise_fit": scales.as_dict()}
        return SimpleNamespace(folder="R", num_scans=10, skipped=0, num_keyframes=4, loops_accepted=12,
                               loops_rejected=0, metrics=metrics)

    fitted = dict(rotation=0.04, translation=1.0, loop=3.6, loops=12, outliers=1)
    _print_summary(summary(NoiseScales(**fitted, chi2_median=5.7, applied=True)))
    out = capsys.readouterr().out
    assert "edge noise fitted to 12 loops (1 left out): applied: odometry rotation x0.04" in out
    _print_summary(summary(NoiseScales(**fitted, chi2_median=1.1)))
    out = capsys.readouterr().out
    assert "not applied, the graph keeps its stated noise (the fitted loops' median chi2 is 1.10" in out
