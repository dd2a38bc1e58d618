"""`data.azimuth_timestamps: auto` decides from the scans whether they are deskewed
(slam.odometry.deskew.check_sweep_distortion), never from a simulator's world.json.

A short simulated town is written twice, as raw sweeps of a spinning sensor and motion-compensated,
and its world.json removed (the user's data has none). Measured (small_gicp 1 m voxel, 2 cores):
the check's geometric mean of deskewed / as-given GICP error per inlier over the turning pairs is
0.84 raw (5/5 pairs lower) and 1.19 compensated; default odometry ATE 0.041 m raw (0.219 m if it
were left as given) and 0.020 m compensated (0.184 m if it were deskewed).
"""
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from slam import geometry
from slam.config import load_config
from slam.datasets import get_dataset
from slam.datasets.base import Frame, Subsequence
from slam.evaluation.trajectory import ate
from slam.odometry import deskew
from slam.odometry.deskew import (MARGIN, azimuth_timestamps, check_sweep_distortion, resolve_azimuth_times,
                                  sweep_times, to_mid_sweep)
from slam.odometry.kinds import make_odometry
from slam.simulation import SimParams, simulate

SMALL = dict(blocks_x=3, blocks_y=2, explore_edges=3, revisit_edges=1, num_scans=120, num_beams=32, azimuth_steps=900)
DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """{True: the raw (motion-distorted) town, False: its compensated twin}, without world.json."""
    out = {}
    for distorted in (True, False):
        root = tmp_path_factory.mktemp("raw" if distorted else "compensated")
        simulate(root, seed=0, params=SimParams(**SMALL, motion_distortion=distorted))
        (root / "sequences" / "00" / "world.json").unlink()
        out[distorted] = get_dataset("kitti", root, sequence="00")
    return out


def test_the_check_finds_distortion_in_raw_sweeps_only(twins):
    raw, compensated = (check_sweep_distortion(twins[d], load_config(None)) for d in (True, False))
    assert raw.deskew and not compensated.deskew, (raw.summary(), compensated.summary())
    assert len(raw.ratios) >= deskew.MIN_PAIRS and min(raw.turns_deg) >= deskew.MIN_TURN_DEG
    assert raw.mean_ratio <= 1.0 - MARGIN < 1.0 < compensated.mean_ratio


def test_default_odometry_on_raw_sweeps_is_as_good_as_on_compensated_ones(twins):
    cfg = load_config(None)

    def track(ds, azimuth: bool) -> float:
        model = make_odometry(cfg.data, cfg.odometry)
        frames = (ds[i] for i in range(len(ds)))
        poses = np.stack([model.register(f.points, sweep_times(f, azimuth)).T_world_scan for f in frames])
        return ate(ds.gt_poses, poses).trans.rmse

    assert resolve_azimuth_times(cfg, twins[True]) is True
    assert resolve_azimuth_times(cfg, twins[False]) is False
    compensated, raw = track(twins[False], False), track(twins[True], True)
    bound = 1.5 * compensated + 0.05
    assert compensated < 0.05 and raw <= bound, (raw, compensated)
    assert track(twins[True], False) > bound  # the raw sweeps as given: what a wrong decision costs


def test_a_sensor_that_does_not_turn_leaves_the_scans_as_given(twins):
    straight = Subsequence(twins[True], 0, 50)  # raw sweeps, but the route runs straight until scan 55
    check = check_sweep_distortion(straight, load_config(None))
    assert not check.deskew and not check.ratios and "turns" in check.reason


class _Fake:
    """Scans from a list of frames, no ground truth."""

    def __init__(self, frames, name="fake"):
        self.frames, self.name, self.gt_poses = frames, name, None

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]

    def stamps(self):
        return None


def test_scans_with_their_own_times_are_not_checked(twins):
    frame = twins[True][0]
    timed = _Fake([Frame(i, frame.points, timestamps=azimuth_timestamps(frame.points)) for i in range(30)])
    check = check_sweep_distortion(timed, load_config(None))
    assert not check.deskew and check.scans_read == 1 and "per-point times" in check.reason


def test_always_never_and_a_declaring_reader_are_not_checked(monkeypatch, twins):
    monkeypatch.setattr(deskew, "detect_sweep_distortion", lambda *a: pytest.fail("checked"))
    assert resolve_azimuth_times(load_config(None, data={"azimuth_timestamps": "always"}), twins[False]) is True
    assert resolve_azimuth_times(load_config(None, data={"azimuth_timestamps": "never"}), twins[True]) is False
    assert resolve_azimuth_times(load_config(None, data={"deskew": False}), _Fake([])) is False
    declaring = _Fake([])
    declaring.azimuth_times = True
    assert resolve_azimuth_times(load_config(None), declaring) is True


def test_the_check_runs_once_per_sequence_and_logs_its_numbers(caplog, twins):
    ds = get_dataset("kitti", twins[True].seq_dir, sequence="00")  # not yet checked
    with caplog.at_level(logging.INFO, logger="slam.odometry.deskew"):
        assert resolve_azimuth_times(load_config(None), ds) is True
        assert resolve_azimuth_times(load_config(None), ds) is True
        # a part of the sequence (a second session) is deskewed as the sequence, straight or not
        assert resolve_azimuth_times(load_config(None), Subsequence(ds, 0, 50)) is True
    lines = [r.getMessage() for r in caplog.records if r.name == "slam.odometry.deskew"]
    assert len(lines) == 1 and "azimuth deskew ON" in lines[0] and "geometric mean" in lines[0]


def test_the_demo_is_deskewed():
    """The demo town (`pse-slam demo`, raw sweeps) decided from its scans: measured geometric
    mean 0.478, 6/6 turning pairs lower, 39 scans read in 1.5 s."""
    meta = DEMO / "sequences" / "00" / "world.json"
    if not meta.is_file() or not json.loads(meta.read_text()).get("complete"):
        pytest.skip("no complete demo world in data/demo (pse-slam demo writes it)")
    check = check_sweep_distortion(get_dataset("kitti", DEMO, sequence="00"), load_config(None))
    assert check.deskew, check.summary()


def _pair_ratio(scans, a: np.ndarray, b: np.ndarray, guess: np.ndarray, sweeps: int) -> float:
    """Deskewed / as-given GICP error per inlier of two scans `sweeps` apart, both deskewed with
    the motion per sweep of their registration (constant velocity between them): the check's
    comparison (slam.odometry.deskew._compare) on one pair."""
    a, b = scans.downsample(a), scans.downsample(b)
    raw = scans.align(scans.cloud(a), scans.cloud(b), guess)
    T = np.asarray(raw.T_target_source)
    per_sweep = deskew._scaled(T, 1.0 / sweeps)
    deskewed = scans.align(scans.cloud(to_mid_sweep(a, azimuth_timestamps(a), per_sweep)),
                           scans.cloud(to_mid_sweep(b, azimuth_timestamps(b), per_sweep)), T)
    return (deskewed.error / deskewed.num_inliers) / (raw.error / raw.num_inliers)


def test_real_kitti00_frames_give_no_evidence_for_deskew(real_kitti00):
    """The 7 real KITTI 00 HDL-64E scans (frames 0-5 and 15): the car drives straight (~0.25 deg
    per frame), so the check finds no turning pair and leaves them as given (configs/kitti.yaml).
    Nor do the straight pairs favour deskewing them, as published KITTI scans are reported to be
    compensated already: deskewed / as-given error per inlier, measured, 0.992 0.975 1.033 1.016
    0.997 for frames 0-1 ... 4-5 (geometric mean 1.002), 0.972 for 0-5, 1.212 for 5-15."""
    ds = get_dataset("kitti", real_kitti00, sequence="00")
    check = check_sweep_distortion(ds, load_config(None))
    assert not check.deskew and not check.ratios, check.summary()
    scans = deskew._Scans(ds, load_config(None))
    g = ds.gt_poses
    consecutive = [_pair_ratio(scans, ds[i].points, ds[i + 1].points, geometry.inv(g[i]) @ g[i + 1], 1)
                   for i in range(5)]
    assert np.exp(np.mean(np.log(consecutive))) > 1.0 - MARGIN, consecutive


def test_real_kitti_scans_do_not_fit_better_deskewed():
    """Published KITTI odometry scans are reported as motion-compensated already; 24 real pairs
    agree. SemanticKITTI frames 0, 3, 6, 9 of sequences 00-07 (shared/data/real), pairs 3 sweeps
    apart, measured deskewed / as-given error per inlier: geometric mean 1.022, 7 of 24 lower,
    0.952-1.121; on 01's curve (8 deg a pair, 30 m/s) 1.070 1.036 1.049; 04 1.099 1.121 1.107."""
    from slam.bench.real_data import REAL_DATA
    from slam.datasets.base import check_points
    from slam.datasets.kitti import read_bin
    from slam.datasets.poses_io import read_kitti_poses

    frames, poses = REAL_DATA / "semantickitti_frames", REAL_DATA / "kitti_poses"
    if not frames.is_dir() or not poses.is_dir():
        pytest.skip(f"real KITTI data absent ({REAL_DATA})")
    scans = deskew._Scans(None, load_config(None))
    ratios = []
    for seq in range(8):
        g = read_kitti_poses(poses / f"{seq:02d}.txt")  # the camera frame: a guess for the LiDAR's motion
        scan = {f: check_points(read_bin(frames / f"{seq:02d}/velodyne/{f:06d}.bin"), "scan")[0] for f in (0, 3, 6, 9)}
        for a, b in ((0, 3), (3, 6), (6, 9)):
            guess = np.eye(4)
            guess[0, 3] = np.linalg.norm(g[b][:3, 3] - g[a][:3, 3])  # forward (+x in the Velodyne frame)
            ratios.append(_pair_ratio(scans, scan[a], scan[b], guess, 3))
    mean = float(np.exp(np.mean(np.log(ratios))))
    assert mean > 1.0 - MARGIN and min(ratios) > 1.0 - 2 * MARGIN, ratios
