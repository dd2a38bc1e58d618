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
