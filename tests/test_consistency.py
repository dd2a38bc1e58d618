"""Loop consistency: graph covariance, the Mahalanobis gate, GNC's group check, outlier injection."""
import numpy as np
import pytest

from slam import geometry as g
from slam.config import ConsistencyConfig
from slam.consistency import GATE_REASON, GROUP_REASON, LoopConsistency
from slam.keyframes import Keyframe
from slam.loops import LoopRecord
from slam.pose_graph import PoseGraph, sigmas_to_information
from verification.types import VerificationResult

ROT, TRANS = np.radians(0.1), 0.05  # odometry sigmas per 2 m step
ICP = sigmas_to_information(0.002, 0.01)


def _route(n=240, step=2.0):
    """A drive that turns left and right; keyframes every `step` metres."""
    poses, T = [np.eye(4)], np.eye(4)
    for i in range(1, n):
        T = T @ g.make(g.rot_z(0.03 if (i // 40) % 2 else -0.015), [step, 0, 0])
        poses.append(T.copy())
    return np.array(poses)


def _graph(gt, drift_yaw=0.0):
    """Odometry-only graph; each step biased by drift_yaw (rad) so the estimate drifts."""
    graph = PoseGraph("cauchy", 1.0, extra_iterations=3)
    est = gt[0].copy()
    graph.add_keyframe(0, est)
    info = sigmas_to_information(ROT, TRANS)
    for i in range(1, len(gt)):
        rel = g.inv(gt[i - 1]) @ gt[i] @ g.make(g.rot_z(drift_yaw))
        est = est @ rel
        graph.add_keyframe(i, est)
        graph.add_odometry(i - 1, i, rel, info)
    graph.optimize()
    return graph


def _loop(gt, q, m, error=None, qid=None):
    T = g.inv(gt[m]) @ gt[q] @ (np.eye(4) if error is None else error)
    result = VerificationResult(True, T, ICP.copy(), 0.9, 0.1, 0.8, "accepted")
    return LoopRecord(q, m, q, m, 0.1, result)


def test_relative_covariance_matches_monte_carlo_of_the_chain():
    gt = _route(120)
    graph = _graph(gt)
    C = graph.relative_covariance(10, 110)
    import gtsam
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(300):
        T = np.eye(4)
        for i in range(10, 110):
            xi = rng.normal(size=6) * np.r_[[ROT] * 3, [TRANS] * 3]
            T = T @ g.inv(gt[i]) @ gt[i + 1] @ gtsam.Pose3.Expmap(xi).matrix()
        errors.append(gtsam.Pose3.Logmap(gtsam.Pose3(g.inv(g.inv(gt[10]) @ gt[110]) @ T)))
    mc = np.std(errors, axis=0)
    assert np.allclose(np.sqrt(np.diag(C)), mc, rtol=0.2)
    # the prior on keyframe 0 does not enter: a later window of the same length is as uncertain
    assert np.allclose(np.sqrt(np.diag(graph.relative_covariance(0, 100)))[3:].max(), np.sqrt(np.diag(C))[3:].max(), rtol=0.5)
    assert np.sqrt(np.diag(graph.relative_covariance(10, 20)))[3:].max() < 0.3 * np.sqrt(np.diag(C))[3:].max()


def test_gate_rejects_a_slide_on_a_short_chain_but_accepts_a_drifted_true_loop():
    gt = _route()
    graph = _graph(gt, drift_yaw=np.radians(0.02))  # ~3 m of drift by the end
    gate = LoopConsistency(ConsistencyConfig(group_check="none"))
    slide = _loop(gt, 60, 50, error=g.make(t=[4.0, 0, 0]))  # 4 m along track over a 20 m chain
    true_far = _loop(gt, 239, 0)  # the graph is metres off here, but so uncertain that it fits
    assert np.linalg.norm(graph.pose(239)[:3, 3] - gt[239][:3, 3]) > 2.0
    assert not gate.admit(graph, slide)
    assert GATE_REASON in slide.result.reason and not slide.result.accepted
    assert gate.admit(graph, true_far) and true_far.result.accepted
    assert slide.chi2 > gate.threshold > true_far.chi2


def test_group_check_removes_wrong_loops_and_readmits_gated_true_ones():
    gt = _route()
    graph = _graph(gt, drift_yaw=np.radians(0.02))
    cons = LoopConsistency(ConsistencyConfig(group_every_keyframes=1))
    rng = np.random.default_rng(1)
    true = [_loop(gt, q, q - 150) for q in range(170, 240, 6)]
    wrong = [_loop(gt, q, q - 150, error=g.make(g.rot_z(rng.uniform(-3, 3)), [*rng.uniform(-8, 8, 2), 0]))
             for q in range(173, 240, 12)]
    # wrong loops first: the graph has no correction yet, the first ones may pass the gate
    for rec in wrong[:2] + true + wrong[2:]:
        cons.offer(graph, rec)
        graph.optimize()
    cons.group_check(graph)
    assert all(r.result.accepted and r.handle is not None for r in true)
    assert not any(r.result.accepted or r.handle is not None for r in wrong)
    assert any(GROUP_REASON in r.result.reason for r in wrong) or all(GATE_REASON in r.result.reason for r in wrong)
    reference = _graph(gt, drift_yaw=np.radians(0.02))  # the same graph with the true loops only
    for r in true:
        reference.add_loop(r.match, r.query, r.result.T_match_query, r.result.information)
    def error(pg):
        est = pg.poses()  # converged (between relinearizations pose() is the linear solution)
        return np.mean([np.linalg.norm(est[i][:3, 3] - gt[i][:3, 3]) for i in range(len(gt))])
    odometry = error(_graph(gt, drift_yaw=np.radians(0.02)))
    assert error(graph) == pytest.approx(error(reference), rel=0.05)
    assert error(graph) < 0.5 * odometry


def test_injection_keeps_the_asked_share_of_wrong_loops():
    cons = LoopConsistency(ConsistencyConfig(inject_outliers=0.5, inject_seed=3))
    kfs = [Keyframe(i, i * 10, float(i), np.eye(4)) for i in range(100)]
    template = _loop(_route(100), 99, 10)
    graph = _graph(_route(100))
    cons.config = cons.config.model_copy(update={"enabled": False})
    injected = []
    for q in range(60, 100, 4):
        cons.admit(graph, _loop(_route(100), q, q - 55))
        injected += cons.inject(kfs[q], kfs, 50, template)
    assert len(injected) == 10  # as many as the 10 real loops
    assert all(r.injected and r.match <= r.query - 50 for r in injected)
    assert len({(r.query, r.match) for r in injected}) > 5
    assert all(np.linalg.norm(r.result.T_match_query[:3, 3]) <= 10 * np.sqrt(2) + 1 for r in injected)


def test_injected_wrong_loops_do_not_reach_the_map(tmp_path):
    """A short run with half of the loops offered to the graph planted wrong: none stays in the
    graph, loops.csv marks them, and the trajectory matches the clean run's."""
    import csv
    import json

    from slam.config import load_config
    from slam.datasets import get_dataset
    from slam.runner import run_sequence
    from slam.simulation import SimParams, simulate

    simulate(tmp_path / "w", seed=3, params=SimParams(num_scans=30, num_beams=16, azimuth_steps=400))
    dataset = get_dataset("kitti", tmp_path / "w", sequence="00")
    # the test is about the checks, not the descriptor: scan-context with its distance gate opened, so
    # that this 30-scan 16-beam straight drive (keyframes 12 m apart, distances 0.64-0.69) sends its
    # candidates to ICP whatever a descriptor's threshold says about such a world
    close = {"exclusion_keyframes": 3, "exclusion_seconds": 0.5, "descriptor": "scan-context",
             "max_descriptor_distance": 0.75}
    raw = {"azimuth_timestamps": "always"}  # raw sweeps, said (30 straight scans: the check cannot tell)
    clean = run_sequence(dataset, load_config(None, loop_closure=close, data=raw), tmp_path / "clean", progress=False)
    dirty = run_sequence(dataset, load_config(None, loop_closure=close, data=raw, consistency={"inject_outliers": 0.5}),
                         tmp_path / "dirty", progress=False)
    rows = list(csv.DictReader(open(tmp_path / "dirty" / "loops.csv")))
    injected = [r for r in rows if r["reason"].startswith("injected")]
    assert clean.loops_accepted > 0 and len(injected) >= clean.loops_accepted - 1
    assert not any(r["accepted"] == "1" for r in injected)
    assert all("inconsistent" in r["reason"] or "disagrees" in r["reason"] for r in injected)
    stats = json.loads((tmp_path / "dirty" / "metrics.json").read_text())["loops"]["consistency"]
    assert stats["injected"] == len(injected) and stats["injected_in_graph"] == 0
    a = np.loadtxt(tmp_path / "clean" / "poses_kitti.txt")[:, 3::4]
    b = np.loadtxt(tmp_path / "dirty" / "poses_kitti.txt")[:, 3::4]
    assert np.abs(a - b).max() < 0.05


def test_a_loop_the_graph_drops_is_marked_rejected():
    gt = _route(40)
    graph = _graph(gt)
    cons = LoopConsistency(ConsistencyConfig(enabled=False, group_check="none"))
    good = _loop(gt, 39, 0)
    bad = _loop(gt, 3, 1)
    # overconfident and degenerate: GTSAM cannot solve the system with it, the graph drops it
    V = np.linalg.qr(np.random.default_rng(0).normal(size=(6, 6)))[0]
    info = (V * [1e12, 1e12, 1e12, 1.0, 1.0, 1.0]) @ V.T
    bad.result.information = 0.5 * (info + info.T)
    assert cons.offer(graph, good) and cons.offer(graph, bad)
    graph.optimize()
    cons.settle(graph)
    assert good.handle is not None and good.result.accepted
    assert bad.handle is None and not bad.result.accepted and "dropped by the pose graph" in bad.result.reason
    assert cons.summary()["real_out_of_graph"] == 1


def test_group_check_is_local_on_a_long_graph_and_still_sorts_the_loops(monkeypatch):
    """On a graph over twice the window the group check solves only the part near the new loops
    (gnc_weights with keys); it still keeps the wrong loops out and the true ones in."""
    gt = _route(420)
    graph = _graph(gt, drift_yaw=np.radians(0.02))
    cons = LoopConsistency(ConsistencyConfig(group_every_keyframes=1))
    seen = []
    gnc = graph.gnc_weights
    monkeypatch.setattr(graph, "gnc_weights", lambda loops, p, keys=None: seen.append(keys) or gnc(loops, p, keys))
    rng = np.random.default_rng(2)
    true = [_loop(gt, q, q - 150) for q in range(350, 410, 6)]
    wrong = [_loop(gt, q, q - 150, error=g.make(g.rot_z(rng.uniform(-3, 3)), [*rng.uniform(-8, 8, 2), 0]))
             for q in range(353, 410, 12)]
    for rec in wrong[:2] + true + wrong[2:]:
        cons.offer(graph, rec)
        graph.optimize()
        cons.group_check(graph)
    assert seen and all(k is not None and len(k) < len(gt) / 2 for k in seen)
    assert all(r.result.accepted and r.handle is not None for r in true)
    assert not any(r.result.accepted or r.handle is not None for r in wrong)
    cons.group_check(graph, everything=True)  # the end of a run: every loop, the whole graph
    assert seen[-1] is None and all(r.handle is not None for r in true)


def _growing_graph(gt, drift_yaw=0.0):
    """An odometry graph that `extend(n)` grows to n keyframes (each step biased by drift_yaw)."""
    graph = PoseGraph("cauchy", 1.0, extra_iterations=3)
    graph.add_keyframe(0, gt[0].copy())
    info, state = sigmas_to_information(ROT, TRANS), {"est": gt[0].copy()}

    def extend(n):
        for i in range(len(graph), n):
            rel = g.inv(gt[i - 1]) @ gt[i] @ g.make(g.rot_z(drift_yaw))
            state["est"] = state["est"] @ rel
            graph.add_keyframe(i, state["est"])
            graph.add_odometry(i - 1, i, rel, info)
        graph.optimize()
    return graph, extend


def test_group_check_during_a_run_does_not_grow_with_the_map(monkeypatch):
    """As the map grows from 200 to 900 keyframes, each group check during the run solves GNC on
    the keyframes near its fresh loops only: a key set no larger than two windows around the one
    fresh loop's keyframes, the same at 900 keyframes as at 200 (a global check: keys None)."""
    gt = _route(900)
    graph, extend = _growing_graph(gt, drift_yaw=np.radians(0.01))
    window = 25
    cons = LoopConsistency(ConsistencyConfig(group_every_keyframes=1, group_window_keyframes=window))
    seen = []
    gnc = graph.gnc_weights
    monkeypatch.setattr(graph, "gnc_weights",
                        lambda loops, p, keys=None: seen.append((len(graph), keys, len(loops))) or gnc(loops, p, keys))
    for q in range(200, 900, 35):
        extend(q + 1)
        cons.offer(graph, _loop(gt, q, q - 150))
        graph.optimize()
        cons.group_check(graph)
    assert len(seen) == 20 and all(keys is not None for _, keys, _ in seen)
    assert all(len(keys) <= 2 * (2 * window + 1) for _, keys, _ in seen)
    early = [len(keys) for size, keys, _ in seen if size < 400]
    late = [len(keys) for size, keys, _ in seen if size > 700]
    assert early and late and max(late) <= max(early)
    assert all(n <= 3 for _, _, n in seen)  # the fresh loop and the ones near it, not all 20
    cons.group_check(graph, everything=True)  # the end of the run: global
    assert seen[-1][1] is None and seen[-1][2] == 20


def test_a_wrong_loop_far_from_the_fresh_ones_is_caught_at_the_end():
    """A wrong loop (a 4 m slide) that nothing contradicted when it was fresh enters the graph;
    the true loops that later contradict it are over a window away from it, so no check during
    the run looks at it again and it stays in. The end-of-run check (global) takes it out and
    keeps every true loop in the graph."""
    gt = _route(320)
    graph, extend = _growing_graph(gt, drift_yaw=np.radians(0.02))
    cons = LoopConsistency(ConsistencyConfig(enabled=False, group_every_keyframes=1, group_window_keyframes=25))
    extend(231)
    wrong = _loop(gt, 230, 80, error=g.make(t=[4.0, 0, 0]))
    cons.offer(graph, wrong)
    graph.optimize()
    cons.group_check(graph)
    assert wrong.handle is not None  # alone, it contradicts nothing
    true = [_loop(gt, q, q - 150) for q in (*range(170, 201, 6), *range(260, 320, 6))]
    assert all(min(abs(r.query - 230), abs(r.match - 80)) > 25 for r in true)
    for rec in true:
        extend(rec.query + 1)
        cons.offer(graph, rec)
        graph.optimize()
        cons.group_check(graph)
    assert wrong.handle is not None  # never in a check during the run again
    cons.group_check(graph, everything=True)
    assert wrong.handle is None and not wrong.result.accepted and GROUP_REASON in wrong.result.reason
    assert all(r.handle is not None and r.result.accepted for r in true)
