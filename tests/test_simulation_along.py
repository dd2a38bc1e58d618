"""Tests of the world laid along a given trajectory: free corridors, one world for every pass, ground
under the sensor, the written ground truth and calibration, and the real KITTI 00 trajectory."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from slam import geometry
from slam.bench.real_data import REAL_DATA
from slam.cli.main import app
from slam.errors import DataError
from slam.simulation import SimParams
from slam.simulation.along import build_world_along, pose_track, read_tr, simulate_along
from slam.simulation.mesh import ROAD, SIDEWALK, TERRAIN
from slam.simulation.sensor import LabelledScene, Lidar

P = SimParams()
REAL = REAL_DATA
# streets (m): east along y=0, a block to the north, south across the first street at x=150, and back west
# along y=0 from x=50: that stretch is driven again in the opposite direction
STREETS = np.array([(-100, 0), (300, 0), (300, 150), (150, 150), (150, -100), (50, -100), (50, 0), (-100, 0)], float)
TR_08 = geometry.from_kitti_rows(np.array([  # KITTI 04-10 Tr, Velodyne -> left camera
    -1.857739385241e-03, -9.999659513510e-01, -8.039975204516e-03, -4.784029760483e-03, -6.481465826011e-03,
    8.051860151134e-03, -9.999466081774e-01, -7.337429464231e-02, 9.999773098287e-01, -1.805528627661e-03,
    -6.496203536139e-03, -3.339968064433e-01]))[0]


def hill(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Ground z (m): a 6 m hill (slopes up to about 5 %)."""
    return 6.0 * np.exp(-((x - 150.0) ** 2 + (y - 60.0) ** 2) / (2 * 80.0**2))


def drive(streets: np.ndarray, step: float = 1.0) -> np.ndarray:
    """(N,4,4) LiDAR poses driving the street centrelines `streets` (K,2) in the right-hand lane
    (lane_offset_m), one pose every `step` m, mount_height_m above the hill, pitched with it."""
    seg = [a + (b - a) * np.linspace(0, 1, int(np.linalg.norm(b - a) / 0.1), endpoint=False)[:, None]
           for a, b in zip(streets[:-1], streets[1:])]
    c = gaussian_filter1d(np.concatenate(seg + [streets[-1:]]), 60, axis=0, mode="nearest")  # rounded corners
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    xy = c + P.lane_offset_m * np.column_stack([t[:, 1], -t[:, 0]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    at = np.arange(0.0, s[-1], step)
    xy, t = np.column_stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])]), \
        np.column_stack([np.interp(at, s, t[:, 0]), np.interp(at, s, t[:, 1])])
    z = hill(xy[:, 0], xy[:, 1])
    fwd = np.column_stack([t / np.linalg.norm(t, axis=1, keepdims=True), np.gradient(z, step)])
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.column_stack([-fwd[:, 1], fwd[:, 0], np.zeros(len(fwd))])
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    T = np.tile(np.eye(4), (len(at), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = fwd, left, np.cross(fwd, left)
    T[:, :3, 3] = np.column_stack([xy, z + P.mount_height_m])
    return T


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    return drive(STREETS)


@pytest.fixture(scope="module")
def world(poses):
    return build_world_along(poses, P, seed=4)


def _centreline(poses: np.ndarray) -> cKDTree:
    left = poses[:, :2, 1] / np.linalg.norm(poses[:, :2, 1], axis=1, keepdims=True)
    return cKDTree(poses[:, :2, 3] + P.lane_offset_m * left)


def test_nothing_stands_in_the_corridor_of_any_pass(world, poses):
    m = world.static
    things = np.isin(m.labels, [ROAD, SIDEWALK, TERRAIN], invert=True)
    v = m.vertices[np.unique(m.triangles[things])]
    assert len(v) > 10_000
    sensor, centre = cKDTree(poses[:, :2, 3]), _centreline(poses)
    assert sensor.query(v[:, :2])[0].min() > 3.0  # nothing over the lanes, at any height
    low = v[:, 2] - world.ground.height(v[:, 0], v[:, 1]) < 0.5  # where things meet the ground
    assert low.sum() > 1000 and centre.query(v[low, :2])[0].min() >= P.road_width_m / 2
    slots = world.car_slots
    assert len(slots) > 50
    c, s, half_l, half_w = np.cos(slots[:, 3]), np.sin(slots[:, 3]), slots[:, 4] / 2, slots[:, 5] / 2
    corners = np.concatenate([slots[:, :2] + np.column_stack([c * dl - s * dw, s * dl + c * dw])
                              for dl in (-half_l, half_l) for dw in (-half_w, half_w)])
    road = cKDTree(world.centreline.xy)  # as centre, continued past the ends of the drive
    assert road.query(centre.data)[0].max() < 0.15  # samples every 0.25 m
    d = road.query(corners)[0]
    assert d.min() > P.road_width_m / 2 - 2.5 and d.max() < P.road_width_m / 2 + 0.4  # at the road's edge
    assert sensor.query(corners)[0].min() > 3.0


def test_ground_is_mount_height_below_the_sensor(world, poses):
    x, y, z = poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3]
    err = np.abs(world.ground.height(x, y) - (z - P.mount_height_m))
    assert np.median(err) < 0.01 and err.max() < 0.06  # the most where the road crosses a hillside
    assert np.abs(world.render_poses(poses)[:, 2, 3] - z).max() < 0.06
    rays = np.zeros((len(poses), 6), np.float32)
    rays[:, :3], rays[:, 5] = poses[:, :3, 3], -1.0
    r, gid, pid, _ = LabelledScene([world.static]).cast(rays)
    assert np.abs(r - P.mount_height_m).max() < 0.07
    assert np.all(LabelledScene([world.static]).lookup(gid.astype(np.int64), pid)[0] == ROAD)
    assert np.ptp(z) > 4.0  # the test drives over the hill


def _buildings_in_world(world, poses, k: int) -> np.ndarray:
    p = P.model_copy(update={"azimuth_steps": 720, "motion_distortion": False})
    T = world.render_poses(poses[k:k + 1])
    scan = Lidar(p).scan(LabelledScene([world.static]), pose_track(np.zeros(1), T), 0.0, np.random.default_rng(k))
    return geometry.transform_points(T[0], scan.points[scan.labels == 50].astype(float))


def test_opposite_revisit_sees_the_same_buildings(world, poses):
    xy, heading = poses[:, :2, 3], poses[:, 0, 0]
    first = int(np.argmin(np.linalg.norm(xy - (0.0, -P.lane_offset_m), axis=1) + 100 * (heading < 0.9)))
    back = int(np.argmin(np.linalg.norm(xy - (0.0, P.lane_offset_m), axis=1) + 100 * (heading > -0.9)))
    far = int(np.argmin(np.linalg.norm(xy - (225.0, 150.0 + P.lane_offset_m), axis=1)))
    assert back - first > 600 and np.linalg.norm(xy[back] - xy[first]) < 3.0
    a, b, c = (_buildings_in_world(world, poses, k) for k in (first, back, far))
    assert min(len(a), len(b), len(c)) > 1000
    overlap = lambda p, q: np.mean(cKDTree(q).query(p)[0] < 0.5)  # noqa: E731
    assert overlap(a, b) > 0.5 and overlap(b, a) > 0.5
    assert overlap(a, c) < 0.05


def test_written_ground_truth_is_the_given_camera_poses(tmp_path, poses):
    cam = geometry.change_frame(poses, geometry.inv(TR_08))
    cam = np.vstack([np.float64(f"{v:.6e}") for v in cam.ravel()]).reshape(cam.shape)  # as a KITTI file's
    p = SimParams(num_beams=16, azimuth_steps=256)
    seq = simulate_along(tmp_path, cam, TR_08, seed=4, params=p, num_scans=3)
    gt = geometry.from_kitti_rows(np.loadtxt(tmp_path / "poses" / "00.txt"))
    assert np.array_equal(gt, cam[:3])
    tr_line = next(x for x in (seq / "calib.txt").read_text().splitlines() if x.startswith("Tr:"))
    assert np.allclose(np.array(tr_line.split()[1:], float), TR_08[:3].ravel(), rtol=0, atol=1e-12)
    render = geometry.from_kitti_rows(np.loadtxt(tmp_path / "poses" / "00_render.txt"))
    assert np.allclose(render, cam[:3], atol=0.05)
    assert len(list((seq / "velodyne").glob("*.bin"))) == 3 and len((seq / "times.txt").read_text().split()) == 3
    meta = json.loads((seq / "world.json").read_text())
    assert meta["complete"] and meta["num_poses"] == len(cam) and len(meta["poses_sha256"]) == 64
    before = (seq / "velodyne" / "000000.bin").stat().st_mtime_ns
    assert simulate_along(tmp_path, cam, TR_08, seed=4, params=p, num_scans=3) == seq  # complete: reused
    assert (seq / "velodyne" / "000000.bin").stat().st_mtime_ns == before


def test_calibration_files_and_their_errors(tmp_path):
    table = tmp_path / "calib_table.txt"
    row = " ".join(f"{v:.12e}" for v in TR_08[:3].ravel())
    table.write_text(f"# Tr per sequence\n00 {' '.join(['0'] * 12)}\n08 {row}\n")
    assert np.allclose(read_tr(table, "8"), TR_08)
    calib = tmp_path / "calib.txt"
    calib.write_text(f"P0: {' '.join(['1'] * 12)}\nTr: {row}\n")
    assert np.allclose(read_tr(calib), TR_08)
    bad = tmp_path / "bad.txt"
    for text, sequence, what in ((f"08 {row} 1\n", "08", "line 1"), ("08 a b c d e f g h i j k l\n", "08", "line 1"),
                                 (f"05 {row}\n", "08", "no Tr for sequence"), ("hello\n", "08", "line 1")):
        bad.write_text(text)
        with pytest.raises(DataError, match=what) as err:
            read_tr(bad, sequence)
        assert str(bad) in str(err.value)
    with pytest.raises(DataError, match="not a rigid transform"):
        read_tr(table, "00")
    with pytest.raises(DataError, match="not found"):
        read_tr(tmp_path / "missing.txt")


def test_cli_simulate_along(tmp_path, poses):
    cam = geometry.change_frame(poses[:400], geometry.inv(TR_08))
    rows = geometry.to_kitti_rows(cam)
    (tmp_path / "08.txt").write_text("".join(" ".join(f"{v:.6e}" for v in r) + "\n" for r in rows))
    table = tmp_path / "calib_table.txt"
    table.write_text(f"08 {' '.join(f'{v:.12e}' for v in TR_08[:3].ravel())}\n05 {' '.join(['0'] * 12)}\n")
    run = CliRunner().invoke(app, ["simulate", str(tmp_path / "out"), "--along", str(tmp_path / "08.txt"),
                                   "--calib", str(table), "--scans", "2"])
    assert run.exit_code == 0, run.output
    assert len(list((tmp_path / "out/sequences/00/velodyne").glob("*.bin"))) == 2
    run = CliRunner().invoke(app, ["simulate", str(tmp_path / "out"), "--along", str(tmp_path / "08.txt"),
                                   "--calib", str(table), "--calib-sequence", "05"])
    assert run.exit_code == 1 and "calib_table.txt" in run.output and "Traceback" not in run.output


@pytest.mark.skipif(not (REAL / "kitti_poses" / "00.txt").is_file(), reason=f"real KITTI poses absent ({REAL})")
def test_world_along_real_kitti_00_start():
    from slam.datasets.poses_io import read_kitti_poses

    tr = read_tr(REAL / "kitti_poses" / "calib_Tr_velo_to_cam.txt", "00")
    T = geometry.change_frame(read_kitti_poses(REAL / "kitti_poses" / "00.txt")[:300], tr)
    world = build_world_along(T, P, seed=0)
    assert np.any(world.static.labels == 50) and len(world.car_slots) > 10
    assert np.abs(world.render_poses(T)[:, 2, 3] - T[:, 2, 3]).max() < 0.1  # one pass: z as given
    v = world.static.vertices[np.unique(world.static.triangles[world.static.labels == 50])]
    assert _centreline(T).query(v[:, :2])[0].min() > P.road_width_m / 2 + P.sidewalk_width_m - 0.5
