"""odometry.kind: KISS-ICP and its pipeline with VGICP registration track the same world; VGICP
recovers a planted motion, resumes from primed poses and runs in the worker process."""
import numpy as np
import pytest

from slam import geometry
from slam.config import load_config
from slam.datasets import get_dataset
from slam.errors import ConfigError
from slam.evaluation.trajectory import ate
from slam.odometry.kinds import VgicpOdometry, make_odometry
from slam.odometry.worker import BackgroundOdometry, InlineOdometry
from slam.odometry.deskew import sweep_times
from slam.simulation import SimParams, simulate

SMALL = SimParams(num_scans=40, num_beams=32, azimuth_steps=700)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("kinds")
    simulate(root, seed=3, params=SMALL)
    ds = get_dataset("kitti", root, sequence="00")
    return ds, [ds[i] for i in range(len(ds))]


def _track(kind: str, frames, **odometry) -> np.ndarray:
    cfg = load_config(None, odometry={"kind": kind, **odometry})
    model = make_odometry(cfg.data, cfg.odometry)
    return np.stack([model.register(f.points, sweep_times(f, True)).T_world_scan for f in frames])


def test_both_kinds_follow_the_ground_truth(world):
    ds, frames = world
    gt = ds.gt_poses[: len(frames)]
    travelled = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    assert travelled > 20.0  # a real drive, not a few centimetres
    errors = {kind: ate(gt, _track(kind, frames)).trans.rmse for kind in ("kiss-icp", "vgicp")}
    assert errors["vgicp"] < 0.02 * travelled, errors
    assert errors["kiss-icp"] < 0.02 * travelled, errors
    # the same class of accuracy: a broken registration (e.g. poses left at the prediction) drifts far more
    assert errors["vgicp"] < 3 * errors["kiss-icp"] + 0.05, errors
    held = np.stack([np.eye(4)] * len(frames))
    assert ate(gt, held).trans.rmse > 5 * errors["vgicp"]


def test_vgicp_recovers_a_planted_motion(world):
    _, frames = world
    points = frames[10].points
    cfg = load_config(None, odometry={"kind": "vgicp"}, data={"deskew": False})
    model = VgicpOdometry(cfg.data, cfg.odometry)
    from scipy.spatial.transform import Rotation

    T_true = geometry.make(Rotation.from_euler("xyz", [0.5, -0.3, 4.0], degrees=True).as_matrix(), [0.9, -0.25, 0.05])
    model.register(points, None)
    # the same scene seen from the moved sensor: p_new = T^-1 p
    out = model.register(geometry.transform_points(geometry.inv(T_true), points), None)
    dt, dr = geometry.pose_error(T_true, out.T_world_scan)
    assert dt < 0.03 and dr < 0.2, (dt, dr)
    assert np.isfinite(out.sigma) and out.sigma > 0


def test_vgicp_resumes_from_primed_poses(world):
    _, frames = world
    full = _track("vgicp", frames)
    cfg = load_config(None, odometry={"kind": "vgicp"})
    resumed = VgicpOdometry(cfg.data, cfg.odometry)
    k = 25
    # the deskewed points each scan had, at the poses the first run gave them
    first = InlineOdometry(cfg.data, cfg.odometry)
    scans = []
    for f in frames[:k]:
        first.submit(f.points, sweep_times(f, True))
        out, _ = first.result()
        scans.append((out.points, out.T_world_scan))
    resumed.prime(scans)
    rest = np.stack([resumed.register(f.points, sweep_times(f, True)).T_world_scan for f in frames[k:]])
    dt = np.linalg.norm(rest[:, :3, 3] - full[k:, :3, 3], axis=1)
    assert dt.max() < 0.05, dt.max()


def test_vgicp_in_the_worker_gives_the_inline_poses(world):
    _, frames = world
    cfg = load_config(None, odometry={"kind": "vgicp"})
    inline, background = InlineOdometry(cfg.data, cfg.odometry), BackgroundOdometry(cfg.data, cfg.odometry)
    try:
        for f in frames[:10]:
            background.submit(f.points, sweep_times(f, True))
        for f in frames[:10]:
            inline.submit(f.points, sweep_times(f, True))
            want, _ = inline.result()
            got, _ = background.result()
            np.testing.assert_allclose(got.T_world_scan, want.T_world_scan, atol=1e-6)
    finally:
        background.close()


def test_unknown_odometry_kind_is_a_config_error():
    with pytest.raises(ConfigError, match="kind"):
        load_config(None, odometry={"kind": "loam"})
