"""KISS-ICP in a worker process: the same poses as in-process, errors come back named, runs match."""
import numpy as np
import pytest

from slam.config import load_config
from slam.datasets import get_dataset
from slam.errors import SlamError
from slam.odometry.worker import BackgroundOdometry, InlineOdometry
from slam.odometry.deskew import sweep_times
from slam.runner import run_sequence
from slam.simulation import SimParams, simulate

TINY = SimParams(num_scans=24, num_beams=16, azimuth_steps=400)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("worker")
    simulate(root, seed=5, params=TINY)
    return root


def test_worker_gives_the_inline_poses_in_order(world):
    cfg = load_config(None)
    ds = get_dataset("kitti", world, sequence="00")
    inline, background = InlineOdometry(cfg.data, cfg.odometry), BackgroundOdometry(cfg.data, cfg.odometry)
    try:
        frames = [ds[i] for i in range(12)]
        for f in frames:  # all ahead at once: results must still come back one per scan, in order
            background.submit(f.points, sweep_times(f, True))
        assert background.in_flight == 12
        for f in frames:
            inline.submit(f.points, sweep_times(f, True))
            want, _ = inline.result()
            got, seconds = background.result()
            np.testing.assert_allclose(got.T_world_scan, want.T_world_scan, atol=1e-6)
            np.testing.assert_allclose(got.points, want.points, atol=1e-6)  # deskewed the same way
            assert got.sigma == pytest.approx(want.sigma) and seconds > 0
        assert background.in_flight == 0
        assert np.linalg.norm(want.T_world_scan[:3, 3]) > 3.0  # it did move: the comparison means something
    finally:
        background.close()


def test_worker_failure_is_a_named_error():
    cfg = load_config(None)
    worker = BackgroundOdometry(cfg.data, cfg.odometry)
    try:
        worker.submit(np.zeros((10, 2)), None)  # not (N,3): KISS-ICP refuses it
        with pytest.raises(SlamError, match="odometry worker failed"):
            worker.result()
    finally:
        worker.close()


def test_run_with_background_odometry_matches_the_inline_run(world, tmp_path):
    ds = get_dataset("kitti", world, sequence="00")
    runs = {}
    for background in (True, False):
        cfg = load_config(None, odometry={"background": background, "max_ahead": 5},
                          loop_closure={"exclusion_keyframes": 3, "exclusion_seconds": 0.5})
        summary = run_sequence(ds, cfg, tmp_path / str(background), progress=False)
        runs[background] = (summary, np.loadtxt(tmp_path / str(background) / "odometry_kitti.txt"),
                            np.loadtxt(tmp_path / str(background) / "poses_kitti.txt"))
    (s_bg, odo_bg, poses_bg), (s_in, odo_in, poses_in) = runs[True], runs[False]
    assert odo_bg.shape == odo_in.shape == (TINY.num_scans, 12)
    np.testing.assert_allclose(odo_bg, odo_in, atol=1e-5)
    np.testing.assert_allclose(poses_bg, poses_in, atol=1e-4)
    assert s_bg.num_keyframes == s_in.num_keyframes and s_bg.loops_accepted == s_in.loops_accepted


def test_the_reduced_scan_gives_the_same_local_map(world):
    """The odometry sends only the voxel subset an accumulated map keeps: the map is unchanged."""
    from slam.local_maps.builders import AccumulatedLocalMap

    cfg = load_config(None, odometry={"max_num_threads": 1})  # one thread: the two runs give the same bits
    ds = get_dataset("kitti", world, sequence="00")
    full_map, reduced_map = (AccumulatedLocalMap(20.0, 10, 0.3, 30.0) for _ in range(2))
    full = InlineOdometry(cfg.data, cfg.odometry)
    reduced = InlineOdometry(cfg.data, cfg.odometry, reduction=reduced_map.scan_reduction)
    labels = np.arange(len(ds[0].points))
    for i in range(3):
        f = ds[i]
        lab = labels[: len(f.points)]
        full.submit(f.points, sweep_times(f, True))
        reduced.submit(f.points, sweep_times(f, True))
        a, _ = full.result()
        b, _ = reduced.result()
        assert b.kept is not None and 0 < len(b.points) < len(a.points)
        np.testing.assert_array_equal(b.points, a.points[b.kept])
        full_map.add_scan(a.T_world_scan, a.points, lab)
        reduced_map.add_scan(b.T_world_scan, b.points, lab[b.kept], reduced=True)
    for x, y in zip(full_map._scans, reduced_map._scans):
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.labels, y.labels)
