"""odometry.external.refine_maps: an external odometry's scans are merged into local maps at poses
registered on the scans, so a heading slip of the odometry does not bend the maps; the graph keeps
the external poses."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam import geometry
from slam.config import load_config
from slam.datasets import get_dataset
from slam.odometry.deskew import sweep_times, to_mid_sweep
from slam.odometry.refine import MapPoseRefiner
from slam.pipeline import SlamPipeline
from slam.simulation import SimParams, simulate

SMALL = SimParams(num_scans=40, num_beams=32, azimuth_steps=700)
SLIP_AT, SLIP_DEG = 20, 1.5  # inside the default refine_max_correction_deg (2)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("refine")
    simulate(root, seed=5, params=SMALL)
    ds = get_dataset("kitti", root, sequence="00")
    frames = [ds[i] for i in range(len(ds))]
    gt = ds.gt_poses[: len(frames)]
    # each sweep at mid-sweep with the true motion, as an odometry's deskew would leave it
    points = [to_mid_sweep(f.points, sweep_times(f, True), geometry.inv(gt[max(i - 1, 0)]) @ gt[i]) if i else f.points
              for i, f in enumerate(frames)]
    return frames, points, gt


def _slipped(gt: np.ndarray) -> np.ndarray:
    """The true poses with a heading slip of SLIP_DEG between scans SLIP_AT - 1 and SLIP_AT."""
    turn = geometry.make(Rotation.from_euler("z", SLIP_DEG, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    pivot = gt[SLIP_AT - 1]
    out = gt.copy()
    out[SLIP_AT:] = pivot @ turn @ geometry.inv(pivot) @ gt[SLIP_AT:]
    return out


def _turn_error(P: np.ndarray, gt: np.ndarray, a: int, b: int) -> float:
    return geometry.pose_error(geometry.inv(gt[a]) @ gt[b], geometry.inv(P[a]) @ P[b])[1]


def _refined(points, external, **settings) -> tuple[np.ndarray, MapPoseRefiner]:
    cfg = load_config(None, odometry={"external": settings})
    refiner = MapPoseRefiner(cfg.data, cfg.odometry, cfg.odometry.external)
    return np.stack([refiner.pose(T, p) for T, p in zip(external, points)]), refiner


def test_refined_poses_undo_a_heading_slip(world):
    _, points, gt = world
    external = _slipped(gt)
    a, b = SLIP_AT - 5, SLIP_AT + 5
    assert _turn_error(external, gt, a, b) == pytest.approx(SLIP_DEG, abs=0.01)
    refined, refiner = _refined(points, external)
    assert _turn_error(refined, gt, a, b) < 0.3
    assert refiner.rejected == 0 and refiner.scans == len(points)
    np.testing.assert_allclose(refined[0], external[0], atol=1e-6)  # the first scan keeps its external pose


def test_a_registration_far_from_the_external_step_is_not_taken(world):
    _, points, gt = world
    external = _slipped(gt)
    refined, refiner = _refined(points, external, refine_max_correction_m=1e-4, refine_max_correction_deg=1e-3)
    assert refiner.rejected == len(points) - 1  # every scan after the first (the first has no map)
    for i in range(1, len(points)):
        np.testing.assert_allclose(geometry.inv(refined[i - 1]) @ refined[i], geometry.inv(external[i - 1]) @ external[i],
                                   atol=1e-6)


@pytest.mark.parametrize("refine", [True, False])
def test_pipeline_merges_maps_at_the_refined_poses_and_keeps_the_external_ones(world, refine):
    frames, _, gt = world
    external = _slipped(gt)
    cfg = load_config(None, odometry={"external": {"refine_maps": refine}}, loop_closure={"enabled": False})
    pipeline = SlamPipeline(cfg, azimuth_times=True, external_odometry=True)
    for i, (f, T) in enumerate(zip(frames, external)):
        pipeline.process_pose(i, f, float(i) / 10, T)
    pipeline.finish()
    np.testing.assert_allclose(np.stack(pipeline.odom_poses), external)  # the graph's odometry is the external one
    kfs = pipeline.keyframes
    assert all((kf.T_map is not None) == refine for kf in kfs)
    assert (pipeline.map_poses is not None) == refine
    before = [kf for kf in kfs if kf.scan < SLIP_AT - 2][-1]
    after = next(kf for kf in kfs if kf.scan > SLIP_AT + 2)
    own = np.stack([kf.T_odom if kf.T_map is None else kf.T_map for kf in kfs])
    i, j = kfs.index(before), kfs.index(after)
    error = _turn_error(own, gt[[kf.scan for kf in kfs]], i, j)
    assert (error < 0.3) if refine else (error == pytest.approx(SLIP_DEG, abs=0.01)), (error, before.scan, after.scan)


def test_translation_is_kept_at_the_guess_where_the_registration_is_weak():
    """Along a direction whose sigma is over weak_ratio times the best one, the scan stays at the guess;
    along well-constrained directions, and in rotation, the registration's pose is taken."""
    from slam.odometry.kinds import _keep_guess_where_weak

    guess = geometry.make(geometry.rot_z(0.3), [5.0, -2.0, 0.5])
    turn = geometry.rot_z(np.radians(0.5))
    T = guess @ geometry.make(turn, [0.30, 0.04, 0.02])  # the registration moved it mostly along x
    axes = Rotation.from_euler("z", 0.3).as_matrix()  # the covariance's axes need not be the frame's
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * 1e-6
    cov[3:, 3:] = axes @ np.diag([0.02, 0.002, 0.001]) ** 2 @ axes.T
    kept = geometry.inv(guess) @ _keep_guess_where_weak(guess, T, cov, ratio=3.0)
    t = axes.T @ kept[:3, 3]  # in the covariance's axes
    want = axes.T @ np.array([0.30, 0.04, 0.02])
    assert t[0] == pytest.approx(0.0, abs=1e-9)  # sigma 20 mm > 3 x 1 mm: weak, left at the guess
    assert t[1:] == pytest.approx(want[1:], abs=1e-9)  # 2 mm and 1 mm: taken
    np.testing.assert_allclose(kept[:3, :3], turn, atol=1e-9)  # rotation from the registration
    every = geometry.inv(guess) @ _keep_guess_where_weak(guess, T, cov, ratio=30.0)  # nothing weak
    np.testing.assert_allclose(every, geometry.inv(guess) @ T, atol=1e-9)


def test_weak_ratio_keeps_a_refined_slip_undone(world):
    """With refine_weak_ratio the heading slip is still undone (rotation is always the registration's)."""
    _, points, gt = world
    external = _slipped(gt)
    refined, _ = _refined(points, external, refine_weak_ratio=2.0)
    assert _turn_error(refined, gt, SLIP_AT - 5, SLIP_AT + 5) < 0.3
