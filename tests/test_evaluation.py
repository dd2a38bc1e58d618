"""Tests of slam.evaluation.trajectory (trajectory metrics), slam.evaluation.loops and slam.evaluation.files (pose files)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam import geometry
from slam.bench.real_data import KITTI_POSES
from slam.errors import DataError, SlamError
from slam.evaluation.trajectory import ate, evaluate_trajectories, kitti_relative_error, rpe
from slam.evaluation.files import associate, evaluate_files, read_poses, write_kitti, write_tum
from slam.evaluation.loops import (QueryRecord, accepted_loop_errors, count_wrong_loops, has_eligible_positive,
                               loop_precision_recall)

REAL = KITTI_POSES


def planar_path(xy: np.ndarray) -> np.ndarray:
    """(N,4,4) poses at the (N,2) positions, heading along the path."""
    d = np.gradient(xy, axis=0)
    poses = np.stack([geometry.make(geometry.rot_z(np.arctan2(dy, dx))) for dx, dy in d])
    poses[:, :2, 3] = xy
    return poses


def segment_counts(n: int, frames_per_segment: np.ndarray, step: int = 10) -> np.ndarray:
    """How many devkit segments (start every step frames, end frame < n) fit per length."""
    return np.array([len(range(0, n - int(k), step)) for k in frames_per_segment])


def straight(n: int, step: float = 1.0) -> np.ndarray:
    return planar_path(np.column_stack([np.arange(n) * step, np.zeros(n)]))


@pytest.fixture
def curved() -> np.ndarray:
    """~1.2 km gently curving path, 1 m apart, with a little height change."""
    s = np.arange(1200.0)
    poses = planar_path(np.column_stack([s, 60.0 * np.sin(s / 150.0)]))
    poses[:, 2, 3] = 2.0 * np.sin(s / 300.0)
    return poses


def rigid() -> np.ndarray:
    return geometry.make(Rotation.from_euler("zyx", [40, 10, -5], degrees=True).as_matrix(), [5.0, -3.0, 1.0])


def test_identical_trajectories_have_zero_error(curved):
    a, r, k = ate(curved, curved), rpe(curved, curved), kitti_relative_error(curved, curved)
    assert a.trans.rmse < 1e-9 and a.rot.rmse < 1e-6
    assert r.trans.rmse < 1e-9 and r.rot.max < 1e-6
    assert k is not None and k.t_err_pct < 1e-9 and k.r_err_deg_per_100m < 1e-6


def test_rigidly_moved_trajectory_aligns_to_zero_and_inputs_are_untouched(curved):
    moved = rigid() @ curved
    before = moved.copy()
    assert ate(curved, moved).trans.rmse < 1e-6
    np.testing.assert_array_equal(moved, before)  # evo aligns in place: we must align a copy
    assert rpe(curved, moved).trans.rmse < 1e-6
    assert kitti_relative_error(curved, moved).t_err_pct < 1e-6


def test_planted_offset_gives_hand_computed_ate():
    # +1,-1,-1,+1 metres in z on a planar zigzag (y = 0,1,0,1): zero mean and zero correlation
    # with x and y, so the best rigid alignment is the identity and every pose is off by 1 m.
    gt = planar_path(np.column_stack([np.arange(400.0), np.tile([0.0, 1.0, 0.0, 1.0], 100)]))
    est = gt.copy()
    est[:, 2, 3] += np.tile([1.0, -1.0, -1.0, 1.0], 100)
    a = ate(gt, est)
    assert a.trans.rmse == pytest.approx(1.0, abs=1e-6)
    assert a.trans.mean == pytest.approx(1.0, abs=1e-6) and a.trans.max == pytest.approx(1.0, abs=1e-6)
    # a constant 1 m lateral offset is absorbed by the alignment
    shifted = gt.copy()
    shifted[:, 1, 3] += 1.0
    assert ate(gt, shifted).trans.rmse < 1e-6


def test_collinear_trajectory_falls_back_to_first_pose_alignment():
    gt = straight(50)
    a = ate(gt, rigid() @ gt)
    assert a.trans.rmse < 1e-9 and "first-pose" in a.protocol


def test_rpe_of_stretched_steps():
    gt, est = straight(50), straight(50, step=1.1)
    r = rpe(gt, est)
    assert r.trans.rmse == pytest.approx(0.1) and r.trans.count == 49 and r.rot.max < 1e-6
    r10 = rpe(gt, est, delta=10, unit="metres")
    assert r10.trans.mean == pytest.approx(1.0)
    with pytest.raises(SlamError):
        rpe(gt, est, delta=100, unit="metres")


def test_kitti_error_of_one_percent_scale_drift_straight():
    gt = straight(1201, step=0.5)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    k = kitti_relative_error(gt, est)
    # a segment of length L ends at the first frame beyond L: chord L + 0.5 m, error 1% of the chord
    lengths = np.arange(100.0, 900.0, 100.0)
    counts = segment_counts(1201, 2 * lengths + 1)
    per_length = 1.0 * (lengths + 0.5) / lengths
    expected = np.sum(counts * per_length) / counts.sum()
    assert k.t_err_pct == pytest.approx(expected, rel=1e-9)
    assert k.n_segments == counts.sum()
    assert k.r_err_deg_per_100m < 1e-6
    assert k.per_length[100.0][0] == pytest.approx(per_length[0])


def test_kitti_error_of_one_percent_scale_drift_curved(curved):
    est = curved.copy()
    est[:, :3, 3] *= 1.01
    k = kitti_relative_error(curved, est)
    assert 0.95 < k.t_err_pct <= 1.01  # chord a little shorter than path on the curve
    assert k.r_err_deg_per_100m < 1e-6


def test_kitti_error_of_known_heading_drift():
    # the estimate turns 1e-4 rad more per frame (1 m); a segment of L m spans L + 1 frames
    gt = straight(1001)
    est = gt.copy()
    est[:, :3, :3] = np.stack([geometry.rot_z(y) for y in 1e-4 * np.arange(1001)])
    k = kitti_relative_error(gt, est)
    lengths = np.arange(100.0, 900.0, 100.0)
    counts = segment_counts(1001, lengths + 1)
    expected = np.sum(counts * np.degrees(1e-4 * (lengths + 1) / lengths) * 100) / counts.sum()
    assert k.r_err_deg_per_100m == pytest.approx(expected, rel=1e-6)


def test_kitti_error_none_below_100m():
    gt = straight(90)
    assert kitti_relative_error(gt, gt) is None
    out = evaluate_trajectories(gt, gt)
    assert out["after"]["kitti_t_err_pct"] is None and out["after"]["rpe_100m_trans_m"] is None


def test_evaluate_trajectories_before_and_after(curved):
    odo = curved.copy()
    odo[:, :3, 3] *= 1.02
    est = curved.copy()
    est[:, :3, 3] *= 1.002
    out = json.loads(json.dumps(evaluate_trajectories(curved, est, odometry=odo)))
    assert "SE(3)" in out["protocol"] and "no scale" in out["protocol"]
    for key in ("ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "kitti_t_err_pct", "kitti_r_err_deg_per_100m"):
        assert key in out["after"] and key in out["before"]
    assert out["before"]["kitti_t_err_pct"] == pytest.approx(10 * out["after"]["kitti_t_err_pct"], rel=1e-6)
    assert out["before"]["ate_rmse_m"] > 5 * out["after"]["ate_rmse_m"]
    with pytest.raises(SlamError):
        evaluate_trajectories(curved, curved[:-1])


def _loop_world() -> np.ndarray:
    xyz = [(0, 0, 0), (100, 0, 0), (200, 0, 0), (300, 0, 0), (400, 0, 0),
           (1, 0, 0), (100, 50, 0), (210, 0, 0), (300, 2, 0), (400, 0, 30), (500, 0, 0)]
    return np.stack([geometry.make(t=np.array(p, float)) for p in xyz])


def test_loop_precision_recall_on_planted_records():
    gt = _loop_world()
    records = [QueryRecord(5, 0, 0.1, True),   # 1 m: true
               QueryRecord(6, 1, 0.2, True),   # 50 m: false
               QueryRecord(7, 2, 0.3, False),  # 10 m: ignored
               QueryRecord(8, 3, 0.4, True),   # 2 m: true
               QueryRecord(9, 4, 0.5, False),  # 30 m: false
               QueryRecord(10, -1, np.inf, False)]  # nothing eligible
    pr = loop_precision_recall(records, gt)
    np.testing.assert_allclose(pr.thresholds, [0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(pr.precision, [1, 0.5, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(pr.recall, [1 / 3, 1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert pr.f1_max == pytest.approx(2 / 3) and pr.threshold_at_f1_max == pytest.approx(0.4)
    assert (pr.n_queries, pr.n_positive, pr.n_true, pr.n_false, pr.n_ignored) == (6, 3, 2, 2, 1)
    json.dumps(pr.summary())


def test_loop_precision_recall_ties_and_empty():
    gt = _loop_world()
    pr = loop_precision_recall([QueryRecord(5, 0, 0.3, True), QueryRecord(6, 1, 0.3, True)], gt)
    assert pr.thresholds.tolist() == [0.3] and pr.precision[0] == pytest.approx(0.5)
    none = loop_precision_recall([QueryRecord(10, -1, np.inf, False)], gt)
    assert none.f1_max == 0.0 and none.threshold_at_f1_max is None and none.thresholds.size == 0


def test_has_eligible_positive():
    gt = _loop_world()
    assert has_eligible_positive(5, [0, 1, 2], gt)
    assert not has_eligible_positive(5, [1, 2], gt)
    assert not has_eligible_positive(5, [], gt)


def test_accepted_loop_errors_and_wrong_loop_count():
    gt = np.stack([geometry.make(geometry.rot_z(0.3), [10.0, 5.0, 0.0]),
                   geometry.make(geometry.rot_z(-1.0), [12.0, 3.0, 0.5])])
    T_true = geometry.inv(gt[0]) @ gt[1]  # query 1 in match 0
    off_t = T_true @ geometry.make(t=[2.0, 0.0, 0.0])
    off_r = T_true @ geometry.make(geometry.rot_z(np.radians(10)))
    small = T_true @ geometry.make(geometry.rot_z(np.radians(2)), [0.5, 0.0, 0.0])
    errs = accepted_loop_errors([(1, 0, T_true), (1, 0, off_t), (1, 0, off_r), (1, 0, small)], gt)
    np.testing.assert_allclose(errs[0], (0.0, 0.0), atol=1e-6)
    assert errs[1][0] == pytest.approx(2.0) and errs[2][1] == pytest.approx(10.0)
    assert count_wrong_loops(errs) == 2
    assert count_wrong_loops(errs, max_trans_m=0.1, max_rot_deg=1.0) == 3
    assert count_wrong_loops(errs, max_trans_m=5.0, max_rot_deg=20.0) == 0


def test_kitti_and_tum_round_trip(tmp_path, curved):
    write_kitti(tmp_path / "a" / "p.txt", curved)
    poses, stamps = read_poses(tmp_path / "a" / "p.txt")
    assert stamps is None and np.allclose(poses, curved, atol=1e-6)
    t = 0.1 * np.arange(len(curved)) + 1e9
    write_tum(tmp_path / "p_tum.txt", t, curved)
    poses, stamps = read_poses(tmp_path / "p_tum.txt")
    assert np.allclose(poses, curved, atol=1e-6) and np.allclose(stamps, t, atol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "p_tum.txt"]  # no temp files left


@pytest.mark.parametrize("content, where", [
    ("1 2 3 4 5 6 7\n", "line 1: 7 columns"),
    ("# header\n" + "0 1 0 0 0 0 0 1\n" * 2 + "0 1 0 0 0 0 1\n", "line 4: 7 columns"),
    ("0 1 0 0 0 0 0 1\n0 1 x 0 0 0 0 1\n", "line 2: non-numeric"),
    ("\n# nothing\n", "no poses"),
])
def test_reader_errors_name_file_and_line(tmp_path, content, where):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(DataError) as info:
        read_poses(path)
    assert "bad.txt" in str(info.value) and where in str(info.value)


def test_reader_missing_file(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_poses(tmp_path / "nope.txt")


def test_evaluate_files_lengths_and_association(tmp_path, curved):
    write_kitti(tmp_path / "gt.txt", curved)
    write_kitti(tmp_path / "short.txt", curved[:-5])
    with pytest.raises(DataError) as info:
        evaluate_files(tmp_path / "gt.txt", tmp_path / "short.txt")
    assert "1195" in str(info.value) and "1200" in str(info.value)
    t = 0.1 * np.arange(len(curved))
    write_tum(tmp_path / "gt_tum.txt", t, curved)
    write_tum(tmp_path / "est_tum.txt", t[::2] + 0.005, rigid() @ curved[::2])
    i_gt, i_est = associate(t, t[::2] + 0.005)
    assert len(i_gt) == 600 and np.array_equal(i_gt, 2 * i_est)
    out = json.loads(json.dumps(evaluate_files(tmp_path / "gt_tum.txt", tmp_path / "est_tum.txt")))
    assert out["n_associated"] == 600 and out["after"]["ate_rmse_m"] < 1e-5


@pytest.mark.skipif(not (REAL / "00.txt").is_file(), reason="shared real KITTI poses not present")
def test_kitti_devkit_numbers_on_real_imls_sequence_05():
    # kitti-odom-eval's result.txt for IMLS-SLAM on 05: 0.319 %, 0.134 deg/100 m, ATE 1.789 m
    out = evaluate_files(REAL / "05.txt", REAL / "estimated" / "longruidong_IMLS" / "05.txt")["after"]
    assert out["kitti_t_err_pct"] == pytest.approx(0.319, abs=5e-4)
    assert out["kitti_r_err_deg_per_100m"] == pytest.approx(0.134, abs=1e-3)
    assert out["ate_rmse_m"] == pytest.approx(1.789, abs=5e-3)
