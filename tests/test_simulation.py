"""Tests of the synthetic world: layout, determinism, labels, sensor model, ground truth and route."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slam import geometry
from slam.datasets.kitti import read_calib_tr
from slam.simulation import SimParams, simulate
from slam.simulation.route import plan_route
from slam.simulation.sensor import LabelledScene, Lidar
from slam.simulation.mesh import MeshBuilder
from slam.simulation.world import build_world

SMALL = SimParams(azimuth_steps=360)  # same town and route as the default, fewer rays
N_SMALL = 30


def read_scan(seq: Path, k: int) -> tuple[np.ndarray, np.ndarray]:
    pts = np.fromfile(seq / "velodyne" / f"{k:06d}.bin", dtype=np.float32).reshape(-1, 4)
    return pts, np.fromfile(seq / "labels" / f"{k:06d}.label", dtype=np.uint32)


def read_tr(seq: Path) -> np.ndarray:
    return read_calib_tr(seq / "calib.txt")


@pytest.fixture(scope="module")
def small_seq(tmp_path_factory) -> Path:
    return simulate(tmp_path_factory.mktemp("sim") / "out", seed=0, num_scans=N_SMALL, params=SMALL)


@pytest.fixture(scope="module")
def default_route():
    p = SimParams()
    world = build_world(p, 0)
    return world, plan_route(world, p, 0, p.num_scans), p


def test_kitti_layout_and_counts(small_seq: Path):
    root = small_seq.parent.parent
    assert len(list((small_seq / "velodyne").glob("*.bin"))) == N_SMALL
    assert len(list((small_seq / "labels").glob("*.label"))) == N_SMALL
    assert len((small_seq / "times.txt").read_text().split()) == N_SMALL
    assert np.loadtxt(root / "poses" / "00.txt").shape == (N_SMALL, 12)
    calib = (small_seq / "calib.txt").read_text()
    assert all(f"{k}:" in calib for k in ("P0", "P1", "P2", "P3", "Tr"))
    assert not np.allclose(read_tr(small_seq), np.eye(4), atol=0.5)  # camera axes differ from the LiDAR's
    meta = json.loads((small_seq / "world.json").read_text())
    assert meta["seed"] == 0 and meta["complete"] and meta["params"]["azimuth_steps"] == 360


def test_same_seed_is_byte_identical_and_other_seed_differs(small_seq: Path, tmp_path: Path):
    again = simulate(tmp_path / "again", seed=0, num_scans=N_SMALL, params=SMALL)
    for rel in ["velodyne/000000.bin", f"velodyne/{N_SMALL - 1:06d}.bin", "labels/000007.label", "times.txt"]:
        assert (again / rel).read_bytes() == (small_seq / rel).read_bytes()
    gt = lambda seq: (seq.parent.parent / "poses" / "00.txt").read_bytes()  # noqa: E731
    assert gt(again) == gt(small_seq)
    other = simulate(tmp_path / "other", seed=1, num_scans=2, params=SMALL)
    assert (other / "velodyne/000000.bin").read_bytes() != (small_seq / "velodyne/000000.bin").read_bytes()
    assert gt(other) != gt(small_seq)[: len(gt(other))]


def test_labels_align_with_points_and_cover_the_classes(small_seq: Path):
    classes: set[int] = set()
    for k in range(0, N_SMALL, 5):
        pts, lab = read_scan(small_seq, k)
        assert len(lab) == len(pts) > 1000
        sem, inst = lab & 0xFFFF, lab >> 16
        classes |= set(np.unique(sem).tolist())
        assert np.all(inst[sem != 10] == 0) and np.all(inst[sem == 10] > 0)  # instances are cars only
    assert {10, 40, 48, 50, 70, 71, 72, 80} <= classes
    assert classes <= {10, 40, 48, 50, 51, 70, 71, 72, 80, 81}  # every point carries a real class


def test_resume_skips_a_complete_sequence(small_seq: Path):
    f = small_seq / "velodyne" / "000000.bin"
    before = f.stat().st_mtime_ns
    assert simulate(small_seq.parent.parent, seed=0, num_scans=N_SMALL, params=SMALL) == small_seq
    assert f.stat().st_mtime_ns == before


def test_full_resolution_scan_count_and_range(tmp_path: Path):
    seq = simulate(tmp_path, seed=0, num_scans=1)
    pts, lab = read_scan(seq, 0)
    assert 100_000 < len(pts) < 135_000 and len(lab) == len(pts)
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.max() < 100.1 and r.min() > 0.9
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() < 1.0
    # the lowest ring sees the road about 1.73 m below the sensor
    assert abs(np.median(pts[lab == 40, 2]) + 1.73) < 0.3


def test_ground_truth_round_trips_through_tr(small_seq: Path):
    T_cam = geometry.from_kitti_rows(np.loadtxt(small_seq.parent.parent / "poses" / "00.txt"))
    Tr = read_tr(small_seq)
    T_velo = geometry.change_frame(T_cam, Tr)  # inv(Tr) @ T_cam @ Tr
    world = build_world(SMALL, 0)
    expected = plan_route(world, SMALL, 0, N_SMALL).pose_at(np.loadtxt(small_seq / "times.txt"))
    assert np.allclose(T_velo, expected, atol=1e-8)
    assert not np.allclose(T_cam[5][:3, 3], T_velo[5][:3, 3], atol=1e-3)


def _wall_scene(x: float) -> LabelledScene:
    b = MeshBuilder()
    b.add("box", (x, 0.0, -50.0), (0.1, 400.0, 100.0), 50)
    return LabelledScene([b.build()])


def _moving(speed: float):
    def pose_at(times: np.ndarray) -> np.ndarray:
        T = np.tile(np.eye(4), (len(times), 1, 1))
        T[:, 0, 3] = speed * np.asarray(times)
        return T
    return pose_at


def test_range_noise_is_present_and_about_2cm():
    lidar = Lidar(SimParams(azimuth_steps=720, motion_distortion=False))
    s = lidar.scan(_wall_scene(10.05), _moving(0.0), 0.0, np.random.default_rng(0))
    front = s.points[np.abs(s.points[:, 1]) < 2.0]
    assert len(front) > 100
    assert 0.012 < np.std(front[:, 0] - 10.0) < 0.03


@pytest.mark.parametrize("distortion", [True, False])
def test_sweep_motion_distortion(distortion: bool):
    """Driving forward at 10 m/s, the first and last columns both look back at a wall 20 m behind:
    fired 0.1 s apart, they see it about 1 m apart in range only when the sweep motion is simulated."""
    lidar = Lidar(SimParams(azimuth_steps=720, motion_distortion=distortion, dropout=0.0, range_noise_m=0.0))
    s = lidar.scan(_wall_scene(-20.05), _moving(10.0), 0.0, np.random.default_rng(0))
    behind = np.abs(s.points[:, 1]) < 0.5
    start = s.points[behind & (s.times < 0.1), 0].mean()
    end = s.points[behind & (s.times > 0.9), 0].mean()
    assert start - end == pytest.approx(1.0 if distortion else 0.0, abs=0.1)


def test_route_revisits_same_opposite_and_other_lane(default_route):
    _, route, p = default_route
    stamps = np.arange(p.num_scans) / p.scan_rate_hz
    T = route.pose_at(stamps)
    xy, yaw = T[:, :2, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])
    far_in_time = np.abs(stamps[:, None] - stamps[None, :]) > 30.0
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (yaw[:, None] - yaw[None])))))
    rel = np.einsum("jba,ijb->ija", T[:, :2, :2], xy[:, None] - xy[None])  # i's position in j's frame
    assert np.any(far_in_time & (dist < 1.0) & (dyaw < 15))  # same direction, same lane
    assert np.any(far_in_time & (dist < 3.0) & (dyaw > 165))  # opposite direction
    lateral = (np.abs(rel[..., 1]) > 2.0) & (np.abs(rel[..., 1]) < 4.0) & (np.abs(rel[..., 0]) < 0.5)
    assert np.any(far_in_time & lateral & (dyaw < 15))  # other lane
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert 0.7 < step.mean() < 1.0 and step.max() < 1.2  # ~8-10 m/s at 10 Hz
    assert np.degrees(np.abs(np.angle(np.exp(1j * np.diff(yaw))))).max() < 10  # smooth turns
    assert np.ptp(T[:, 2, 3]) > 0.1  # the terrain moves z


def test_parked_cars_come_and_go(default_route):
    world, route, p = default_route
    presence = route.car_presence(world, p, 0)
    assert len(presence) >= 3 and len(world.car_slots) > 50
    assert np.any(presence[0] != presence[1]) and np.any(presence[0] & presence[1])


def test_params_reject_unknown_keys():
    with pytest.raises(ValueError):
        SimParams(azimuth_stepz=100)


def test_traffic_adds_moving_cars_and_no_traffic_adds_none(tmp_path):
    from slam.datasets import get_dataset
    from slam.simulation import SimParams, simulate
    from slam.simulation.drive import MOVING_CAR

    p = SimParams(num_beams=16, azimuth_steps=360, blocks_x=2, blocks_y=2)
    calm = get_dataset("kitti", simulate(tmp_path / "calm", seed=2, num_scans=6, params=p))
    busy = get_dataset("kitti", simulate(tmp_path / "busy", seed=2, num_scans=6, params=p.model_copy(
        update={"traffic_cars": 40})))
    assert not any(np.any(calm[k].labels == MOVING_CAR) for k in range(6))
    assert all(np.any(busy[k].labels == MOVING_CAR) for k in range(6))
    static = busy[0].labels != MOVING_CAR
    assert np.count_nonzero(static) > 0.5 * len(static)
