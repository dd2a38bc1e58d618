"""KISS-ICP odometry over the real KITTI 00 frames 0-5 (skipped when the shared data is absent).

These scans are not motion-compensated and KITTI has no per-point times, so the estimate is
compared loosely: KISS-ICP starts from a zero-velocity prior and is short by ~16% over the first
five frames (measured: 0.72 m end-point error after 4.3 m of travel).
"""
import numpy as np
import pytest

from slam import geometry
from slam.config import SlamConfig
from slam.datasets import get_dataset
from slam.odometry.kinds import make_odometry


@pytest.mark.parametrize("kind", ["kiss-icp", "vgicp"])
def test_odometry_on_real_kitti00(real_kitti00, kind):
    ds = get_dataset("kitti", real_kitti00, sequence="00")
    cfg = SlamConfig(odometry={"kind": kind})
    odometry = make_odometry(cfg.data, cfg.odometry)
    poses = [odometry.register(ds[i].points, ds[i].timestamps).T_world_scan for i in range(6)]
    gt = geometry.inv(ds.gt_poses[0]) @ ds.gt_poses[:6]
    travelled_gt = np.linalg.norm(gt[5][:3, 3])
    travelled = np.linalg.norm(poses[5][:3, 3])
    assert travelled_gt > 4.0
    assert abs(travelled - travelled_gt) < 0.25 * travelled_gt
    # Forward motion along the sensor's +x, heading within a few degrees of ground truth.
    assert poses[5][0, 3] > 3.0
    _, rot_err = geometry.pose_error(gt[5], poses[5])
    assert rot_err < 3.0
    # Each step moves forward by a plausible amount (car at ~8.6 m/s, 10 Hz).
    steps = [np.linalg.norm((geometry.inv(poses[i]) @ poses[i + 1])[:3, 3]) for i in range(5)]
    assert all(0.4 < s < 1.2 for s in steps)


def test_deskew_leaves_a_sweep_with_constant_times_alone():
    from slam.odometry.deskew import to_mid_sweep

    points = np.random.default_rng(0).uniform(-10, 10, (50, 3))
    moved = to_mid_sweep(points, np.zeros(50), np.eye(4))  # KISS-ICP would abort on NaN times
    np.testing.assert_array_equal(moved, points)


@pytest.mark.parametrize("yaw, t", [(0.06, [1.2, 0.05, 0.02]), (-0.3, [0.4, -0.2, 0.1]), (1e-8, [0.9, 0.0, 0.0]),
                                    (0.0, [0.0, 0.0, 0.0])])
def test_deskew_is_kiss_icps(yaw, t):
    """The closed-form deskew moves every point as KISS-ICP's Preprocessor does (one Sophus
    exp per point, to the sweep's end), then by half the motion to mid-sweep."""
    from kiss_icp.preprocess import Preprocessor
    from scipy.spatial.transform import Rotation

    from slam.odometry.deskew import to_mid_sweep

    rng = np.random.default_rng(1)
    points = rng.uniform(-60, 60, (5000, 3))
    times = rng.uniform(0.1, 0.9, 5000)  # not spanning [0, 1]: both normalise
    delta = geometry.make(Rotation.from_euler("zyx", [yaw, 0.01, -0.008]).as_matrix(), t)
    delta = geometry.orthonormalize(delta)
    at_end = Preprocessor(np.inf, 0.0, True, 1).preprocess(points, times, delta)
    want = geometry.transform_points(geometry.interpolate_poses(np.eye(4), delta, np.array([0.5]))[0], at_end)
    np.testing.assert_allclose(to_mid_sweep(points, times, delta), want, atol=1e-9)
