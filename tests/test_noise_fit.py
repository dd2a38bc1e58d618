"""The graph's noise scales fitted from its loops (slam.noise_fit, PoseGraph.calibrate): planted
stated-noise errors are found, wrong loops are left out of the fit, the graph is solved with them."""
from functools import reduce

import numpy as np
from scipy.spatial.transform import Rotation

from slam import geometry as g
from slam.noise_fit import NoiseScales, chain_covariances, fit_chain_loops, fit_scales
from slam.odometry.covariance import compound_covariance
from slam.pose_graph import PoseGraph, sigmas_to_information

ROT, TRANS, LOOP_ROT, LOOP_TRANS = np.radians(0.05), 0.02, np.radians(0.02), 0.01  # true sigmas


def _pose(omega, t) -> np.ndarray:
    return g.make(Rotation.from_rotvec(omega).as_matrix(), np.asarray(t, float))


def _noise(rng, rot, trans, n=None):
    """One random pose (or n, stacked) with these sigmas per axis."""
    if n is None:
        return _pose(rng.normal(0, rot, 3), rng.normal(0, trans, 3))
    T = np.repeat(np.eye(4)[None], n, 0)
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, rot, (n, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(0, trans, (n, 3))
    return T


# 2 m forward, turning left and right in a slow weave (so rotation noise grows into position)
_WEAVE = np.stack([_pose(np.array([0.0, 0.0, 0.05 * np.sin(k / 7.0)]), np.array([2.0, 0.0, 0.0])) for k in range(80)])


def _step(k: int) -> np.ndarray:
    return _WEAVE[k]


def test_chain_covariances_match_compounding_step_by_step():
    rng = np.random.default_rng(0)
    steps = np.stack([_step(k) @ _noise(rng, 0.01, 0.1) for k in range(40)])
    covariances = []
    for _ in steps:
        M = rng.normal(size=(6, 6))
        C = M @ M.T * 1e-4
        C[:3, 3:] = C[3:, :3] = 0.0  # block diagonal: the parts then sum to the chain's covariance
        covariances.append(C)
    covariances = np.stack(covariances)
    rot, trans = chain_covariances(steps, covariances, np.array([[3, 31], [0, 40]]))
    for n, (a, b) in enumerate([(3, 31), (0, 40)]):
        C = np.zeros((6, 6))
        for k in range(a, b):
            C = compound_covariance(C, steps[k], covariances[k])
        np.testing.assert_allclose(rot[n] + trans[n], C, rtol=1e-6, atol=1e-12)
    assert np.abs(rot[0][3:, 3:]).max() > 10 * np.abs(trans[0][:3, :3]).max()  # heading noise grows into position


def _independent_loops(rng, n_loops, stated_rot, stated_trans, wrong=0):
    """Each loop on its own noisy chain of 20-80 steps (so the composite likelihood is the true one):
    residuals and covariance parts under the stated per-step sigmas."""
    out = []
    for n in range(n_loops):
        truth = _WEAVE[:rng.integers(20, 80)]
        odo = truth @ _noise(rng, ROT, TRANS, len(truth))
        T_true, T_odo = reduce(np.matmul, truth), reduce(np.matmul, odo)
        T_loop = T_true @ _noise(rng, LOOP_ROT, LOOP_TRANS)
        if n < wrong:
            T_loop = T_loop @ _pose(np.zeros(3), np.array([4.0, 1.0, 0.0]))
        stated = np.diag([stated_rot**2] * 3 + [stated_trans**2] * 3)
        rot, trans = chain_covariances(odo, np.repeat(stated[None], len(odo), 0), np.array([[0, len(odo)]]))
        omega, v = g.se3_log(g.inv(T_odo) @ T_loop)
        out.append((np.r_[omega, v], rot[0], trans[0], np.diag([LOOP_ROT**2] * 3 + [LOOP_TRANS**2] * 3)))
    return [np.stack(x) for x in zip(*out)]


def test_fit_finds_planted_stated_noise_errors():
    """Stated rotation noise 3x the true sigma (9x the variance), translation 0.5x (0.25x): the fit
    gives 1/9 and 4 back."""
    rng = np.random.default_rng(1)
    scales = fit_scales(*_independent_loops(rng, 300, 3 * ROT, 0.5 * TRANS), fit_translation=True)
    assert 1 / 9 / 1.4 < scales.rotation < 1 / 9 * 1.4
    assert 4 / 1.6 < scales.translation < 4 * 1.6
    assert scales.outliers == 0 and 4.0 < scales.chi2_median < 7.0


def test_by_default_the_translation_noise_stays_as_stated():
    rng = np.random.default_rng(5)
    loops = _independent_loops(rng, 300, 3 * ROT, TRANS)
    scales = fit_scales(*loops)
    assert scales.translation == 1.0
    assert 1 / 9 / 1.4 < scales.rotation < 1 / 9 * 1.4
    assert 4.0 < scales.chi2_median < 7.0


def test_wrong_loops_are_left_out_of_the_fit():
    rng = np.random.default_rng(2)
    scales = fit_scales(*_independent_loops(rng, 200, ROT, TRANS, wrong=15))
    assert scales.outliers >= 15 and scales.loops <= 185
    assert 1 / 1.4 < scales.rotation < 1.4 and 1 / 1.6 < scales.translation < 1.6


def _graph_with_loops(rng, stated_rot):
    """A weaving drive of 240 keyframes that passes its start area every 60 keyframes, odometry
    noisy at the true sigmas but stated with rotation sigma stated_rot, true loops between passes."""
    truth = [np.eye(4)]
    for k in range(240):
        truth.append(truth[-1] @ _pose(np.array([0.0, 0.0, 2 * np.pi / 60]), np.array([2.0, 0.0, 0.0])))
    graph = PoseGraph("cauchy", 3.0, extra_iterations=10)
    odo = [truth[0]]
    graph.add_keyframe(0, odo[0])
    for k in range(1, len(truth)):
        step = g.inv(truth[k - 1]) @ truth[k] @ _noise(rng, ROT, TRANS)
        odo.append(odo[-1] @ step)
        graph.add_keyframe(k, odo[-1])
        graph.add_odometry(k - 1, k, step, sigmas_to_information(stated_rot, TRANS))
    loop_rot, loop_trans = 5 * ROT, 5 * TRANS  # loops about as uncertain as the chains between them (identifiable)
    loop_info = sigmas_to_information(loop_rot, loop_trans)
    for q in range(60, len(truth), 3):
        for m in range(q % 60, q - 59, 60):
            graph.add_loop(m, q, g.inv(truth[m]) @ truth[q] @ _noise(rng, loop_rot, loop_trans), loop_info)
    graph.optimize()
    return graph, truth


def _error(graph, truth) -> float:
    poses = graph.poses()
    return float(np.mean([np.linalg.norm(poses[k][:3, 3] - truth[k][:3, 3]) for k in poses]))


def test_calibrate_finds_a_too_loose_rotation_and_solves_with_it():
    rng = np.random.default_rng(3)
    graph, truth = _graph_with_loops(rng, stated_rot=5 * ROT)
    before = _error(graph, truth)
    scales = graph.calibrate(10, fit_chain_loops)
    assert scales is not None and scales.applied and scales.loops >= 100
    assert scales.rotation < 0.2  # the true variance is 1/25 of the stated
    assert 0.3 < scales.translation < 3.0
    assert _error(graph, truth) < before
    graph.add_keyframe(len(truth), truth[-1])  # later edges get the same scales
    graph.add_odometry(len(truth) - 1, len(truth), np.eye(4), sigmas_to_information(5 * ROT, TRANS))
    info = graph._odometry[max(graph._odometry)][3]
    np.testing.assert_allclose(info[0, 0], (5 * ROT) ** -2 / scales.rotation, rtol=1e-9)


def test_a_fit_whose_model_does_not_describe_the_loops_is_not_used():
    fitted = dict(rotation=0.2, translation=1.0, loop=2.0, loops=50, outliers=0)
    assert NoiseScales(**fitted, chi2_median=5.5).misfit() is None
    assert "median chi2" in NoiseScales(**fitted, chi2_median=1.1).misfit()  # a heavy tail set the scales
    assert "median chi2" in NoiseScales(**fitted, chi2_median=14.0).misfit()
    assert "rotation" in NoiseScales(**{**fitted, "rotation": 1e-3}, chi2_median=5.5).misfit()
    assert "rotation" in NoiseScales(**{**fitted, "rotation": 1e3}, chi2_median=5.5).misfit()
    assert "loop" in NoiseScales(**{**fitted, "loop": 1e-3}, chi2_median=5.5).misfit()  # loops 1000x stiffer
    # loops 1000x looser: their own noise is negligible next to the chain's, the fit stands
    assert NoiseScales(**{**fitted, "loop": 1e3}, chi2_median=5.5).misfit() is None
    rng = np.random.default_rng(6)
    graph, truth = _graph_with_loops(rng, stated_rot=5 * ROT)
    before = graph.poses()
    scales = graph.calibrate(10, lambda *chain: NoiseScales(**fitted, chi2_median=1.1))
    assert scales is not None and not scales.applied
    after = graph.poses()
    assert all(np.allclose(after[k], before[k]) for k in before)  # the graph kept its stated noise
    assert NoiseScales.from_dict(scales.as_dict()) == scales


def test_calibrate_needs_enough_loops():
    rng = np.random.default_rng(4)
    graph, truth = _graph_with_loops(rng, stated_rot=ROT)
    assert graph.calibrate(10_000, fit_chain_loops) is None
