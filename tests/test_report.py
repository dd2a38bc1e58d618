"""Plots, report.html and the rerun recording of one short run (`pse-slam run --save-rrd`).

One short run (120 scans of a 16-beam town, scan maps, a short exclusion window so that a few
candidates are verified) feeds every test; the plot functions are also fed planted arrays. Tests
that need Chromium or the rerun CLI skip when these are absent (.ci/setup installs both).
"""
import csv
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from typer.testing import CliRunner

from slam.report import plots
from slam.cli.main import app
from slam.report.data import PLOTS, align_positions, load_run, loop_pr
from slam.simulation import SimParams, simulate

WORLD = SimParams(blocks_x=2, blocks_y=2, explore_edges=2, revisit_edges=1, num_beams=16, azimuth_steps=360)
CONFIG = {"loop_closure": {"descriptor": "scan-context", "exclusion_seconds": 1.0, "exclusion_keyframes": 2,
                           "max_descriptor_distance": 0.62},
          "local_map": {"kind": "scan"}}
SIZES = {"trajectory": plots.TRAJECTORY_SIZE, "error": plots.ERROR_SIZE, "pr": plots.PR_SIZE}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """(results folder, recording) of a 120-scan run through the CLI with --save-rrd."""
    tmp = tmp_path_factory.mktemp("short")
    simulate(tmp / "town", seed=0, num_scans=120, params=WORLD)
    (tmp / "cfg.yaml").write_text(yaml.safe_dump(CONFIG))
    out, rrd = tmp / "res", tmp / "run.rrd"
    res = CliRunner().invoke(app, ["run", str(tmp / "town"), "-s", "00", "-c", str(tmp / "cfg.yaml"), "-o", str(out),
                                   "--save-rrd", str(rrd), "--no-progress"])
    assert res.exit_code == 0, res.output
    return out, rrd


def _colours(path: Path) -> tuple[Image.Image, int, float]:
    """The image, its number of distinct colours and its fraction of non-white pixels."""
    img = Image.open(path)
    rgb = np.asarray(img.convert("RGB")).reshape(-1, 3)
    return img, len(np.unique(rgb, axis=0)), float(np.mean(np.any(rgb < 245, axis=1)))


def _check_png(path: Path, size: tuple[int, int]) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    img, colours, ink = _colours(path)
    assert img.format == "PNG" and img.size == size, (path, img.size)
    assert colours > 20 and ink > 0.02, (path, colours, ink)  # drawn, not a blank canvas


def test_run_writes_each_plot_at_its_size(short_run):
    folder, _ = short_run
    for name, file in PLOTS.items():
        _check_png(folder / file, SIZES[name])
    rows = list(csv.DictReader((folder / "retrieval.csv").open()))
    assert rows and all(r["eligible_positive"] in ("0", "1") for r in rows)
    run = load_run(folder)
    assert run.gt is not None and run.gt.shape == run.poses.shape == (120, 4, 4)
    # the folder's ground truth is the dataset's own file (same frame as poses_kitti.txt)
    gt_file = np.loadtxt(folder.parent / "town" / "poses" / "00.txt")[:120]
    assert np.allclose(run.gt[:, :3, :].reshape(120, 12), gt_file, atol=1e-6)
    # the PR curve rebuilt from retrieval.csv gives metrics.json's F1max
    assert loop_pr(run.retrieval).f1_max == pytest.approx(run.metrics["loops"]["retrieval"]["f1_max"], abs=1e-9)


def test_plots_from_planted_arrays(tmp_path):
    t = np.linspace(0, 2 * np.pi, 200)
    gt = np.c_[30 * np.cos(t), np.zeros_like(t), 20 * np.sin(t)]  # KITTI camera frame: y is down, top view x-z
    before = gt + np.c_[np.linspace(0, 4, 200), np.zeros(200), np.zeros(200)]
    assert plots.top_view_axes(gt, before) == (0, 2)
    _check_png(plots.plot_trajectories(tmp_path / "t.png", before, gt + 0.1, gt, [(190, 5, True), (150, 20, False)]),
               plots.TRAJECTORY_SIZE)
    dist = np.r_[0, np.cumsum(np.linalg.norm(np.diff(gt, axis=0), axis=1))]
    _check_png(plots.plot_error_along_distance(tmp_path / "e.png", dist, np.linspace(0, 4, 200), np.full(200, 0.1)),
               plots.ERROR_SIZE)
    _check_png(plots.plot_precision_recall(tmp_path / "p.png", np.array([1, 0.9, 0.6]), np.array([0.2, 0.5, 0.8]),
                                           (0.5, 0.9, 0.64)), plots.PR_SIZE)
    heat = plots.plot_recall_heatmap(tmp_path / "h.png", np.random.default_rng(0).random((6, 5)),
                                     [0, 2, 4, 6, 8, 10], [0, 45, 90, 135, 180], "m: recall@1")
    _check_png(heat, (847, 594))  # (1.1 x 5 turns + 2.2) x 110 dpi, (0.6 x 6 shifts + 1.8) x 110 dpi
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.allclose(align_positions(gt, gt @ rot.T + [5, -3, 2]), gt, atol=1e-9)


def test_report_is_self_contained_with_metrics_plots_loops_and_config(short_run):
    folder, _ = short_run
    text = (folder / "report.html").read_text()
    assert text.count('src="data:image/png;base64,') == len(PLOTS)
    assert not re.search(r"(src|href)=\"(https?:)?//", text)  # nothing fetched from the network
    assert 'id="metrics"' in text and "ATE after, m" in text and "scan-context" in text
    loops = list(csv.DictReader((folder / "loops.csv").open()))
    assert text.count('<tr class="acc">') + text.count('<tr class="rej">') == len(loops)
    assert "exclusion_keyframes: 2" in text  # the config used


def _chromium() -> str | None:
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


def test_report_screenshot_in_headless_chromium(short_run, tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("chromium not installed (apt-get install -y chromium; .ci/setup does it)")
    folder, _ = short_run
    shot, size = tmp_path / "shot.png", (1400, 1800)
    subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
                    f"--window-size={size[0]},{size[1]}", (folder / "report.html").as_uri()],
                   check=True, capture_output=True, timeout=120)
    img, colours, ink = _colours(shot)
    assert img.format == "PNG" and img.size == size
    assert colours > 200 and ink > 0.02, (colours, ink)  # a blank page has 1 colour, no ink
    rgb = np.asarray(img.convert("RGB")).reshape(-1, 3)
    header = np.all(rgb == (0xE8, 0xEE, 0xF6), axis=1).sum()  # the metrics table's header cells
    blue = np.all(np.abs(rgb.astype(int) - (31, 119, 180)) <= 12, axis=1).sum()  # the optimised trajectory
    assert header > 500 and blue > 100, (header, blue)


def test_recording_passes_rrd_verify(short_run):
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        pytest.skip("the rerun CLI is absent (it comes with rerun-sdk, a dependency: pip install -e .)")
    _, rrd = short_run
    verify = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    stats = subprocess.run([exe, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120)
    loops = list(csv.DictReader((short_run[0] / "loops.csv").open()))
    kinds = {"/world/loops/accepted" if r["accepted"] == "1" else "/world/loops/rejected" for r in loops}
    for entity in ("/world/scan", "/world/local_map", "/world/odometry", "/world/optimised", "/world/ground_truth",
                   "/projection", *kinds):
        assert entity in stats.stdout + stats.stderr, entity


def test_report_command_compares_runs_and_names_a_missing_metrics_file(short_run, tmp_path):
    folder, _ = short_run
    other = tmp_path / "other"
    shutil.copytree(folder, other)
    (other / "config.yaml").write_text((other / "config.yaml").read_text().replace("scan-context", "m2dp"))
    for file in PLOTS.values():
        (other / file).unlink()
    out = tmp_path / "cmp.html"
    res = CliRunner().invoke(app, ["report", str(folder), str(other), "-o", str(out)])
    assert res.exit_code == 0, res.output
    page = out.read_text()
    assert folder.name in page and "other" in page and "m2dp" in page and "scan-context" in page
    assert page.count("data:image/png;base64,") == 2 * len(PLOTS)  # the copy's plots were redrawn
    assert all((other / f).is_file() for f in PLOTS.values())
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = CliRunner().invoke(app, ["report", str(empty)])
    assert bad.exit_code == 1 and str(empty / "metrics.json") in bad.output and "Traceback" not in bad.output


def test_a_failing_report_leaves_the_run_alone(tmp_path, monkeypatch, caplog):
    from types import SimpleNamespace

    import slam.report.html
    from slam.config import SlamConfig
    from slam.runner import _write_report

    def broken(folder):
        raise RuntimeError("no fonts")

    monkeypatch.setattr(slam.report.html, "write_report", broken)
    _write_report(tmp_path, SimpleNamespace(loop_closer=None), SimpleNamespace(gt_poses=None), 10, SlamConfig())
    assert "no fonts" in caplog.text and "report not written" in caplog.text
