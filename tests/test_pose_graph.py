"""iSAM2 pose graph: the prior holds, one loop cuts the drift of a perturbed loop trajectory; bad
input is a GraphError naming the factor, and what GTSAM cannot solve is recovered or a GraphError,
never a GTSAM traceback."""
import logging

import gtsam
import numpy as np
import pytest

from slam import geometry as g
from slam.config import PoseGraphConfig
from slam.errors import GraphError
from slam.pose_graph import PoseGraph, odometry_information, sigmas_to_information


def _square_loop(n_side: int = 5, step: float = 2.0) -> list[np.ndarray]:
    poses, T = [np.eye(4)], np.eye(4)
    for i in range(1, 4 * n_side):
        turn = np.pi / 2 if i % n_side == 0 else 0.0
        T = T @ g.make(g.rot_z(turn), [step, 0, 0])
        poses.append(T.copy())
    return poses


def _drifting_graph(gt, bias_yaw=0.01, bias_x=0.05, kernel="cauchy") -> PoseGraph:
    graph = PoseGraph(robust_kernel=kernel, kernel_width=3.0, extra_iterations=10)
    graph.add_keyframe(0, gt[0])
    est = gt[0].copy()
    for i in range(1, len(gt)):
        rel = g.inv(gt[i - 1]) @ gt[i] @ g.make(g.rot_z(bias_yaw), [bias_x, 0, 0])
        est = est @ rel
        graph.add_keyframe(i, est)
        graph.add_odometry(i - 1, i, rel, sigmas_to_information(0.01, 0.05))
        graph.optimize()
    return graph


def _mean_error(graph, gt) -> float:
    est = graph.poses()
    return float(np.mean([np.linalg.norm(est[i][:3, 3] - gt[i][:3, 3]) for i in range(len(gt))]))


def test_odometry_only_graph_reproduces_the_chain():
    gt = _square_loop()
    graph = _drifting_graph(gt, 0.0, 0.0)
    assert _mean_error(graph, gt) < 1e-6
    assert np.allclose(graph.pose(0), np.eye(4), atol=1e-9)  # the prior fixes the first keyframe


def test_one_loop_cuts_drift():
    gt = _square_loop()
    graph = _drifting_graph(gt)
    before = _mean_error(graph, gt)
    last = len(gt) - 1
    graph.add_loop(0, last, g.inv(gt[0]) @ gt[last], sigmas_to_information(0.005, 0.02))
    graph.optimize()
    after = _mean_error(graph, gt)
    assert before > 0.3
    assert after < 0.5 * before
    assert np.allclose(graph.pose(0), np.eye(4), atol=1e-6)


def test_robust_kernel_limits_a_wrong_loop():
    gt = _square_loop()
    clean = _mean_error(_drifting_graph(gt), gt)
    graph = _drifting_graph(gt)
    wrong = g.make(g.rot_z(1.0), [15.0, -8.0, 0.0])  # far from the truth
    graph.add_loop(0, 10, wrong, sigmas_to_information(0.005, 0.02))
    graph.optimize()
    assert _mean_error(graph, gt) < clean + 1.0


def test_g2o_export(tmp_path):
    gt = _square_loop()
    graph = _drifting_graph(gt)
    graph.add_loop(0, len(gt) - 1, g.inv(gt[0]) @ gt[-1], sigmas_to_information(0.005, 0.02))
    graph.write_g2o(tmp_path / "graph.g2o")
    lines = (tmp_path / "graph.g2o").read_text().splitlines()
    assert sum(l.startswith("VERTEX_SE3:QUAT") for l in lines) == len(gt)
    assert sum(l.startswith("EDGE_SE3:QUAT") for l in lines) == len(gt)  # n-1 odometry + 1 loop


def test_unknown_kernel_rejected():
    with pytest.raises(ValueError, match="kernel"):
        PoseGraph(robust_kernel="nope", kernel_width=3.0, extra_iterations=10)


# --- healthy graphs: exactly what a plain iSAM2 gives ---------------------------------------------

def _plain_isam2(gt, loops, bias_yaw=0.01, bias_x=0.05):
    """_drifting_graph plus `loops` (match, query, T, information) solved with gtsam's iSAM2 directly."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    values.insert(0, gtsam.Pose3(gt[0]))
    factors.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(gt[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    est = gt[0].copy()
    for i in range(1, len(gt)):
        rel = g.inv(gt[i - 1]) @ gt[i] @ g.make(g.rot_z(bias_yaw), [bias_x, 0, 0])
        est = est @ rel
        values.insert(i, gtsam.Pose3(est))
        noise = gtsam.noiseModel.Gaussian.Information(sigmas_to_information(0.01, 0.05))
        factors.add(gtsam.BetweenFactorPose3(i - 1, i, gtsam.Pose3(rel), noise))
        isam.update(factors, values)
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(3.0)
    for match, query, T, info in loops:
        noise = gtsam.noiseModel.Robust.Create(kernel, gtsam.noiseModel.Gaussian.Information(info))
        factors.add(gtsam.BetweenFactorPose3(match, query, gtsam.Pose3(T), noise))
    isam.update(factors, values)
    for _ in range(10):
        isam.update()
    estimate = isam.calculateEstimate()
    return {k: estimate.atPose3(k).matrix() for k in estimate.keys()}


def test_healthy_graph_gives_the_plain_isam2_estimates(caplog):
    gt = _square_loop()
    loops = [(0, len(gt) - 1, g.inv(gt[0]) @ gt[-1], sigmas_to_information(0.005, 0.02)),
             (0, 10, g.make(g.rot_z(1.0), [15.0, -8.0, 0.0]), sigmas_to_information(0.005, 0.02))]  # a wrong one
    graph = _drifting_graph(gt)
    for loop in loops:
        graph.add_loop(*loop)
    with caplog.at_level(logging.WARNING, logger="slam.pose_graph"):
        assert graph.optimize() == []
    est, plain = graph.poses(), _plain_isam2(gt, loops)
    assert est.keys() == plain.keys()
    assert max(np.abs(est[k] - plain[k]).max() for k in est) < 1e-9
    assert graph.dropped_loops == {} and graph.num_loops == 2 and caplog.records == []


# --- bad input: GraphError naming the factor, nothing added ---------------------------------------

_BAD_INFORMATION = {
    "singular": (np.diag([1e4, 1e4, 1e4, 100.0, 100.0, 0.0]), "not positive definite"),
    "indefinite": (np.diag([1e4, 1e4, -1e4, 100.0, 100.0, 100.0]), "not positive definite"),
    "zero": (np.zeros((6, 6)), "not positive definite"),
    "nan": (np.where(np.eye(6) > 0, np.nan, 0.0), "not finite"),
    "inf": (np.diag([np.inf] * 6), "not finite"),
    "asymmetric": (np.eye(6) + np.triu(np.ones((6, 6)), 1), "not symmetric"),
    "shape": (np.eye(3), "shape"),
}


@pytest.mark.parametrize("kind", sorted(_BAD_INFORMATION))
def test_bad_loop_information_is_a_graph_error_naming_the_loop(kind):
    gt = _square_loop()
    graph = _drifting_graph(gt)
    info, problem = _BAD_INFORMATION[kind]
    with pytest.raises(GraphError, match=f"loop 12->3: information .*{problem}"):
        graph.add_loop(3, 12, g.inv(gt[3]) @ gt[12], info)
    assert graph.num_loops == 0
    assert graph.optimize() == [] and _mean_error(graph, gt) == _mean_error(_drifting_graph(gt), gt)


@pytest.mark.parametrize("kind", sorted(_BAD_INFORMATION))
def test_bad_odometry_information_is_a_graph_error_naming_the_edge(kind):
    graph = PoseGraph(robust_kernel="cauchy", kernel_width=3.0, extra_iterations=10)
    graph.add_keyframe(0, np.eye(4))
    graph.add_keyframe(1, g.make(t=[1.0, 0, 0]))
    info, problem = _BAD_INFORMATION[kind]
    with pytest.raises(GraphError, match=f"odometry 0->1: information .*{problem}"):
        graph.add_odometry(0, 1, g.make(t=[1.0, 0, 0]), info)
    graph.add_odometry(0, 1, g.make(t=[1.0, 0, 0]), sigmas_to_information(0.01, 0.05))  # nothing was added
    assert np.allclose(graph.poses()[1], g.make(t=[1.0, 0, 0]))


def test_bad_poses_and_missing_keyframes_are_graph_errors():
    graph = _drifting_graph(_square_loop())
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(GraphError, match="keyframe 50: pose is not finite"):
        graph.add_keyframe(50, nan)
    with pytest.raises(GraphError, match="keyframe 50: pose is not a rigid transform"):
        graph.add_keyframe(50, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(GraphError, match="keyframe 3: already in the graph"):
        graph.add_keyframe(3, np.eye(4))
    with pytest.raises(GraphError, match="loop 40->12: keyframe 40 is not in the graph"):
        graph.add_loop(12, 40, np.eye(4), np.eye(6))
    with pytest.raises(GraphError, match="loop 5->3: relative pose is not finite"):
        graph.add_loop(3, 5, nan, np.eye(6))
    with pytest.raises(GraphError, match="odometry 19->20: keyframe 20 is not in the graph"):
        graph.add_odometry(19, 20, np.eye(4), np.eye(6))
    with pytest.raises(GraphError, match="loop 40->12: keyframe 40 is not in the graph"):
        graph.loop_chi2(12, 40, np.eye(4), np.eye(6))
    with pytest.raises(GraphError, match="keyframe 40 is not in the graph"):
        graph.pose(40)
    assert len(graph) == 20 and graph.num_loops == 0 and graph.optimize() == []


# --- what GTSAM cannot solve ----------------------------------------------------------------------

def _fake_clock_run(n=281, lap=200, jump_scale=100.0):
    """The field case: keyframes 8.6 m apart on two laps of a ring, drifting odometry, a correct loop
    from every keyframe of the second lap; every odometry edge down-weighted as a jump
    (information / jump_sigma_scale^2), as a fake 10 Hz clock makes every step an 86 m/s jump."""
    rng = np.random.default_rng(0)
    gt, step = [np.eye(4)], g.make(g.rot_z(2 * np.pi / lap), [8.6, 0, 0])
    for _ in range(1, n):
        gt.append(gt[-1] @ step @ g.make(g.rot_z(rng.normal(0, 0.01)), [0, rng.normal(0, 0.3), rng.normal(0, 0.1)]))
    graph = PoseGraph(robust_kernel="cauchy", kernel_width=3.0, extra_iterations=10)
    graph.add_keyframe(0, gt[0])
    odometry = [gt[0]]
    for i in range(1, n):
        rel = g.inv(gt[i - 1]) @ gt[i] @ g.make(g.rot_z(0.003), [0.05, 0, 0])
        odometry.append(odometry[-1] @ rel)
        graph.add_keyframe(i, graph.pose(i - 1) @ rel)
        graph.add_odometry(i - 1, i, rel, odometry_information(PoseGraphConfig(), rel) / jump_scale**2)
        if i >= lap:
            graph.add_loop(i - lap, i, g.inv(gt[i - lap]) @ gt[i], sigmas_to_information(0.002, 0.05))
        graph.optimize()
    return graph, gt, odometry


def test_fake_clock_odometry_is_strengthened_and_keeps_every_loop(caplog, tmp_path):
    with caplog.at_level(logging.WARNING, logger="slam.pose_graph"):
        graph, gt, odometry = _fake_clock_run()
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("iSAM2 failed (Indeterminate linear system") for m in messages), \
        "the case no longer provokes GTSAM's IndeterminantLinearSystemException: find another"
    strengthened = [m for m in messages if "odometry edges are too weak" in m]
    assert len(strengthened) == 1 and "times.txt" in strengthened[0]
    assert graph.dropped_loops == {} and graph.num_loops == len(gt) - 200
    est = graph.poses()
    error = np.mean([np.linalg.norm(est[i][:3, 3] - gt[i][:3, 3]) for i in range(len(gt))])
    drift = np.mean([np.linalg.norm(odometry[i][:3, 3] - gt[i][:3, 3]) for i in range(len(gt))])
    assert error < 0.1 * drift  # the loops still correct the drift
    # strengthened by a factor, shape kept (rotation ~3300 times stiffer than translation, as stated)
    graph.write_g2o(tmp_path / "graph.g2o")
    stated = np.diag(odometry_information(PoseGraphConfig(), g.inv(gt[0]) @ gt[1]))
    for line in (tmp_path / "graph.g2o").read_text().splitlines():
        fields = line.split()
        if fields[0] == "EDGE_SE3:QUAT" and int(fields[2]) == int(fields[1]) + 1:
            diagonal = np.array(fields[10:], dtype=float)[[0, 6, 11, 15, 18, 20]]  # g2o: translation first
            assert diagonal[3] / diagonal[0] == pytest.approx(stated[0] / stated[3], rel=1e-3)


def test_the_same_run_with_real_stamps_needs_no_recovery(caplog):
    with caplog.at_level(logging.WARNING, logger="slam.pose_graph"):
        graph, gt, _ = _fake_clock_run(jump_scale=1.0)
    assert caplog.records == [] and graph.dropped_loops == {} and graph.num_loops == len(gt) - 200


def _chain(n=30, rot_sigma=0.004, trans_sigma=0.2):
    graph = PoseGraph(robust_kernel="cauchy", kernel_width=3.0, extra_iterations=10)
    poses = [np.eye(4)]
    graph.add_keyframe(0, poses[0])
    for i in range(1, n):
        rel = g.make(g.rot_z(0.01), [8.6, 0, 0])
        poses.append(poses[-1] @ rel)
        graph.add_keyframe(i, poses[-1])
        graph.add_odometry(i - 1, i, rel, sigmas_to_information(rot_sigma, trans_sigma))
        graph.optimize()
    return graph, poses


def test_a_loop_gtsam_cannot_solve_is_dropped_and_reported(caplog, tmp_path):
    graph, poses = _chain()
    before = graph.poses()
    good = graph.add_loop(0, 29, g.inv(poses[0]) @ poses[29], sigmas_to_information(0.01, 0.1))
    # overconfident and degenerate: information 1e12 along three mixed rotation/translation axes
    V = np.linalg.qr(np.random.default_rng(0).normal(size=(6, 6)))[0]
    bad_info = (V * [1e12, 1e12, 1e12, 1.0, 1.0, 1.0]) @ V.T
    bad = graph.add_loop(1, 3, g.inv(poses[1]) @ poses[3], 0.5 * (bad_info + bad_info.T))
    with caplog.at_level(logging.WARNING, logger="slam.pose_graph"):
        assert graph.optimize() == [bad]
    messages = [r.getMessage() for r in caplog.records]
    assert messages[0].startswith("iSAM2 failed (Indeterminate linear system")
    assert sum(m.startswith("loop 3->1 left out of the pose graph") for m in messages) == 1
    assert list(graph.dropped_loops) == [bad] and "could not be solved" in graph.dropped_loops[bad]
    assert graph.num_loops == 1
    after = graph.poses()
    assert max(np.abs(after[k] - before[k]).max() for k in after) < 1e-6  # the good loop agrees with the chain
    graph.remove_loop(bad)  # out already: a no-op
    graph.remove_loop(good)
    assert graph.num_loops == 0 and graph.optimize() == []
    graph.write_g2o(tmp_path / "graph.g2o")
    assert sum(l.startswith("EDGE_SE3:QUAT") for l in (tmp_path / "graph.g2o").read_text().splitlines()) == 29


def test_an_unanchored_graph_is_a_graph_error():
    graph = PoseGraph(robust_kernel="cauchy", kernel_width=3.0, extra_iterations=10, anchor_first=False)
    graph.add_keyframe(0, np.eye(4))
    graph.add_keyframe(1, g.make(t=[1.0, 0, 0]))
    graph.add_odometry(0, 1, g.make(t=[1.0, 0, 0]), sigmas_to_information(0.01, 0.05))
    with pytest.raises(GraphError, match="cannot be solved .*not be anchored") as raised:
        graph.optimize()
    assert "\n" not in str(raised.value)
    with pytest.raises(GraphError, match="cannot be solved"):
        graph.poses()  # again a GraphError, not a GTSAM traceback
    assert np.allclose(graph.pose(1), g.make(t=[1.0, 0, 0]))  # the initial guess, as before a solve


def test_odometry_gtsam_cannot_solve_is_a_graph_error_not_a_traceback():
    # a long chain whose rotation is no stiffer than its translation (0.01 rad, 0.01 m): GTSAM
    # finds it indeterminate after ~90 keyframes; no loop to leave out, no edge weaker than another
    with pytest.raises(GraphError, match="cannot be solved .*times.txt"):
        _chain(n=120, rot_sigma=0.01, trans_sigma=0.01)


def test_loops_wait_for_loop_every_keyframes_and_poses_take_them_at_once():
    """loop_every: an added loop leaves iSAM2 (and `pose`) untouched until that many keyframes have
    come since loops last went in; `poses` puts the held ones in at once; a held loop removed
    never reaches iSAM2; the estimate, once in, is the one of a loop added at once."""
    gt = _square_loop(6)
    loop_info = sigmas_to_information(0.005, 0.02)
    first = len(gt) - 6  # the loop at keyframe 18 of 24

    def run(loop_every, remove=False):
        graph = PoseGraph("cauchy", 3.0, extra_iterations=10, loop_every=loop_every)
        est = gt[0].copy()
        graph.add_keyframe(0, est)
        seen = []
        for i in range(1, len(gt)):
            rel = g.inv(gt[i - 1]) @ gt[i] @ g.make(g.rot_z(0.01), [0.05, 0, 0])
            est = est @ rel
            graph.add_keyframe(i, est)
            graph.add_odometry(i - 1, i, rel, sigmas_to_information(0.01, 0.05))
            if i == first:
                handle = graph.add_loop(0, i, g.inv(gt[0]) @ gt[i], loop_info)
                if remove:
                    graph.remove_loop(handle)
            graph.optimize()
            if i >= first:
                seen.append(graph.pose(first)[:3, 3].copy())
        return graph, seen

    at_once, seen_now = run(1)
    held, seen_held = run(100)  # more keyframes than the run has: held until `poses`
    odometry, seen_odom = run(100, remove=True)
    assert np.allclose(seen_held[0], seen_odom[0]) and np.allclose(seen_held[-1], seen_odom[-1])
    assert not np.allclose(seen_now[0], seen_odom[0], atol=0.05)
    assert held.num_loops == 1 and odometry.num_loops == 0
    assert _mean_error(held, gt) == pytest.approx(_mean_error(at_once, gt), abs=1e-3)
    assert _mean_error(odometry, gt) > 2 * _mean_error(held, gt)
