"""iSAM2 pose graph: the prior holds, one loop cuts the drift of a perturbed loop trajectory."""
import numpy as np
import pytest

from slam import geometry as g
from slam.pose_graph import PoseGraph, sigmas_to_information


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
