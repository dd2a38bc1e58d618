"""The viewer side channel: off is a do-nothing object; the rerun viewer's pieces on planted data."""
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loopclosure.semantics.attributes import GROUND, STRUCTURE
from slam.config import ViewerConfig
from slam.viewer.base import NullViewer, get_viewer


def test_viewer_is_off_unless_asked_for():
    viewer = get_viewer(ViewerConfig())
    assert isinstance(viewer, NullViewer)
    viewer.start(None)
    viewer.on_scan(0, None, None, None)
    viewer.on_finish(None)
    viewer.close()


def test_a_run_without_viewer_never_imports_rerun():
    code = ("import sys; from slam.config import ViewerConfig; from slam.viewer.base import get_viewer; import slam.runner; "
            "get_viewer(ViewerConfig()); print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('rerun', 'rerun_bindings') or m == 'slam.viewer.rerun_stream'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_projection_image_shows_a_wall_ahead_in_the_structure_colour():
    from slam.viewer.rerun_stream import ATTRIBUTE_COLORS, projection_image

    y, z = np.meshgrid(np.linspace(-3, 3, 60), np.linspace(-1, 3, 40))
    wall = np.c_[np.full(y.size, 10.0), y.ravel(), z.ravel()]  # 10 m ahead (+x), 6 m wide
    ground = np.c_[np.random.default_rng(0).uniform(-20, 20, (2000, 2)), np.full(2000, -1.7)]
    points = np.r_[wall, ground]
    attributes = np.r_[np.full(len(wall), STRUCTURE), np.full(len(ground), GROUND)].astype(np.uint8)
    img = projection_image(points, attributes, grid=60, max_range=50.0, zoom=1.0)
    assert img.shape == (60, 60, 3) and img.dtype == np.uint8
    ahead = img[25:31, 0].astype(float)  # azimuth 0 at the horizon: the wall, proximity 0.8
    assert np.allclose(ahead / ahead.max(axis=1, keepdims=True), ATTRIBUTE_COLORS[STRUCTURE] / 230, atol=0.02)
    assert ahead.max() == pytest.approx(0.8 * 230, abs=4)
    assert not img[25:31, 30].any()  # nothing behind the sensor at the horizon
    below = img[40:, :].reshape(-1, 3)
    assert (below[below.any(axis=1)].argmax(axis=1) == 0).all()  # ground (brownish, red largest) below it


def test_rerun_recording_of_planted_data_verifies(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk not installed (a dependency: pip install -e .)")
    from slam.viewer.rerun_stream import RerunViewer

    rrd = tmp_path / "planted.rrd"
    viewer = RerunViewer(save_rrd=rrd, max_scan_points=500)
    track = np.c_[np.arange(50.0), np.zeros(50), np.zeros(50)]
    gt = np.tile(np.eye(4), (50, 1, 1))
    gt[:, :3, 3] = track
    viewer.start(gt)
    viewer.rec.set_time("scan", sequence=0)
    viewer.log_scan(np.eye(4), np.random.default_rng(1).normal(size=(2000, 3)), np.full(2000, 50, np.uint32))
    viewer.log_trajectories(track, track + 0.1)
    viewer.log_loops(np.array([[track[40], track[2]], [track[30], track[5]]]), np.array([True, False]),
                     ["40 -> 2 accepted", "30 -> 5 rejected (fitness 0.2 < 0.5)"])
    viewer.close()
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        pytest.skip("the rerun CLI is absent (it comes with rerun-sdk)")
    res = subprocess.run([exe, "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120)
    assert subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, timeout=120).returncode == 0
    out = res.stdout + res.stderr
    assert "/world/loops/accepted" in out and "/world/loops/rejected" in out and "/world/scan" in out
