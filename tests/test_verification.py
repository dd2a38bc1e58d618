"""Verification: ICP recovers planted transforms, wrong matches are rejected, reverse revisits close."""
from __future__ import annotations

import numpy as np
import pytest

from loopclosure.descriptors import get_descriptor
from loopclosure.types import LocalMap
from slam.geometry import inv, make, pose_error, rot_z
from test_scan_context import local_map, make_scene
from verification.acceptance import Acceptance, AcceptanceMetrics
from verification.initial_guess import CHAIN, chain_guess, graph_guess, initial_guesses
from verification.registration import Registration
from verification.verifier import Verifier, get_verifier, verifier_params

# What these tests were written against: no degeneracy gate (the config's bound is tested on its own).
PLAIN_INFORMATION = dict(min_information_ratio=0.0)


def verifier_with(registration: Registration, **params) -> Verifier:
    """get_verifier(**PLAIN_INFORMATION, **params) with `registration` as its ICP stage."""
    kwargs = verifier_params(**{**PLAIN_INFORMATION, **params})
    return Verifier(registration, Acceptance(**kwargs[Acceptance]), **kwargs[Verifier])


@pytest.fixture(scope="module")
def world() -> np.ndarray:
    return make_scene(0)


@pytest.fixture(scope="module")
def match_map(world) -> LocalMap:
    return local_map(world, np.eye(4))


@pytest.mark.parametrize("t, yaw_deg", [([1.5, -0.8, 0.1], 15.0), ([-1.0, 1.7, 0.0], -20.0)])
def test_icp_recovers_planted_transform(world, match_map, t, yaw_deg):
    T_true = make(rot_z(np.radians(yaw_deg)), t)  # T_match_query
    out = get_verifier().registration.align(local_map(world, T_true).points, match_map.points, np.eye(4))
    dt, dr = pose_error(T_true, out.T)
    assert out.converged and dt < 0.05 and dr < 0.5, (dt, dr)


def test_hessian_is_rotation_first(world, match_map):
    """Point-to-point ICP has unit per-point weights: the translation block is num_inliers * I."""
    T_true = make(rot_z(0.1), [0.5, 0.2, 0.0])
    out = get_verifier(registration_type="ICP").registration.align(local_map(world, T_true).points, match_map.points,
                                                                   T_true)
    np.testing.assert_allclose(out.H[3:, 3:], out.num_inliers * np.eye(3), rtol=1e-6, atol=1e-6)
    assert np.trace(out.H[:3, :3]) > 10 * np.trace(out.H[3:, 3:])  # lever arms of metres scale rotation


def test_accepted_with_sane_information(world, match_map):
    T_true = make(rot_z(np.radians(10.0)), [1.0, 0.5, 0.0])
    verifier = get_verifier(**{**PLAIN_INFORMATION, "covariance_floor_m": 0.02, "covariance_floor_deg": 0.1})
    res = verifier.verify(local_map(world, T_true), match_map, initial_guesses(graph_guess(T_true, np.eye(4))))
    assert res.accepted and res.reason == "accepted" and res.initial_guess == "graph"
    assert res.fitness > 0.9 and res.rmse < 0.2 and res.overlap > 0.9
    info = res.information
    np.testing.assert_allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0
    sd = np.sqrt(np.diag(np.linalg.inv(info)))  # metres and radians, never under the floor
    assert np.all(sd[3:] >= 0.02 * (1 - 1e-6)) and np.all(sd[:3] >= np.radians(0.1) * (1 - 1e-6))
    assert sd[3:].max() < 0.5 and sd[:3].max() < np.radians(2.0)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_wrong_match_rejected_with_reason(match_map, seed):
    other = local_map(make_scene(seed), np.eye(4))
    res = get_verifier(**PLAIN_INFORMATION).verify(other, match_map, initial_guesses(np.eye(4), yaw=0.5))
    assert not res.accepted
    assert res.reason.startswith(("fitness", "rmse", "overlap", "structure fitness")), res.reason
    assert not res.information.any()
    assert set(res.extra["guesses"]) == {"graph", "graph+yaw", "descriptor"}
    assert res.extra["structure_fitness"] < 0.2  # the ground alone matches; walls and poles do not


def test_acceptance_reasons():
    acc = get_verifier(min_fitness=0.3, max_rmse=0.3, min_overlap=0.4, min_structure_fitness=0.4,
                       min_points=10).acceptance
    good = dict(fitness=0.9, rmse=0.1, overlap=0.9, num_source=500, num_target=500, structure_fitness=0.8, num_structure=100)
    assert acc.check(AcceptanceMetrics(**good)) == (True, "accepted")
    for change, reason in [({"fitness": 0.21}, "fitness 0.21 < 0.3"), ({"rmse": 0.456}, "rmse 0.456 > 0.3"),
                           ({"overlap": 0.2}, "overlap 0.20 < 0.4"), ({"num_source": 5}, "too few points (5, 500 < 10)"),
                           ({"structure_fitness": 0.1}, "structure fitness 0.10 < 0.4")]:
        assert acc.check(AcceptanceMetrics(**{**good, **change})) == (False, reason)
    assert acc.check(AcceptanceMetrics(**{**good, "structure_fitness": float("nan")}))[0]  # no normals: gate off


def test_reverse_revisit_needs_descriptor_yaw(world, match_map):
    T_true = make(rot_z(np.pi + 0.05), [1.2, -0.6, 0.0])  # driving the other way, 1.3 m aside
    query_map = local_map(world, T_true)
    T_world_query = make(rot_z(0.3), [4.0, 1.0, 0.0])  # drifted graph: heading 170 deg off
    verifier = get_verifier(**PLAIN_INFORMATION)
    graph_only = verifier.verify(query_map, match_map, initial_guesses(graph_guess(T_world_query, np.eye(4))))
    assert not graph_only.accepted

    sc = get_descriptor("scan-context", max_range=50.0)
    _, yaw = sc.distance(sc.describe(query_map), sc.describe(match_map))
    guesses = initial_guesses(graph_guess(T_world_query, np.eye(4)), yaw=yaw)
    res = verifier.verify(query_map, match_map, guesses)
    assert res.accepted and res.initial_guess in ("graph+yaw", "descriptor")
    dt, dr = pose_error(T_true, res.T_match_query)
    assert dt < 0.05 and dr < 0.5, (dt, dr)


def test_too_few_points_and_max_correction(world, match_map):
    few = LocalMap(points=match_map.points[:50])
    res = get_verifier(**PLAIN_INFORMATION).verify(few, match_map, [("identity", np.eye(4))])
    assert not res.accepted and res.reason.startswith("too few points")
    T_true = make(rot_z(0.2), [1.5, 0.0, 0.0])
    strict = get_verifier(max_correction_m=0.5, **PLAIN_INFORMATION)
    res = strict.verify(local_map(world, T_true), match_map, [("identity", np.eye(4))])
    assert not res.accepted and res.reason.startswith("correction 1.5")


def test_initial_guesses():
    T_wq, T_wm = make(rot_z(0.4), [3.0, 1.0, 0.0]), make(rot_z(-0.2), [1.0, 2.0, 0.5])
    guesses = dict(initial_guesses(graph_guess(T_wq, T_wm), yaw=2.0))
    np.testing.assert_allclose(guesses["graph"], inv(T_wm) @ T_wq)
    np.testing.assert_allclose(T_wm @ guesses["graph"], T_wq)
    np.testing.assert_allclose(guesses["graph+yaw"][:3, 3], guesses["graph"][:3, 3])
    np.testing.assert_allclose(guesses["descriptor"], make(rot_z(2.0)))
    assert [n for n, _ in initial_guesses()] == ["identity"]
    assert [n for n, _ in initial_guesses(graph_guess(T_wq, T_wm))] == ["graph"]
    assert [n for n, _ in initial_guesses(None, 0.3)] == ["descriptor"]


def test_get_verifier_from_config_section():
    class Section:  # stands in for a pydantic section
        def model_dump(self) -> dict:
            return {"voxel_size": 0.4, "min_fitness": 0.6, "num_threads": 1, "max_correction_m": 3.0}

    v = get_verifier(Section(), min_fitness=0.7)
    assert v.registration.voxel_size == 0.4 and v.acceptance.min_fitness == 0.7 and v.max_correction_m == 3.0
    from slam.errors import ConfigError

    with pytest.raises(ConfigError, match="min_fitnes"):
        get_verifier(min_fitnes=0.5)


def test_guesses_skip_descriptor_starts_that_repeat_the_graph():
    from slam.geometry import make, rot_z

    near = make(rot_z(0.02), [1.0, 0.0, 0.0])
    assert [n for n, _ in initial_guesses(near, yaw=0.0)] == ["graph"]
    far = make(rot_z(0.02), [6.0, 0.0, 0.0])
    assert [n for n, _ in initial_guesses(far, yaw=0.0)] == ["graph", "descriptor"]
    assert [n for n, _ in initial_guesses(near, yaw=np.pi)] == ["graph", "graph+yaw", "descriptor"]


def test_degenerate_registration_is_rejected():
    """Two long parallel walls and a floor: ICP cannot fix the position along them, so a loop
    there is rejected as degenerate, not trusted; the same walls with cross walls pass."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-40, 40, 20000)
    corridor = np.c_[x, np.where(rng.random(20000) < 0.5, -3.0, 3.0), rng.uniform(0, 4, 20000)]
    floor = np.c_[rng.uniform(-40, 40, 8000), rng.uniform(-3, 3, 8000), np.zeros(8000)]
    walls = np.r_[corridor, floor] + rng.normal(0, 0.01, (28000, 3))
    cross = np.c_[np.where(rng.random(6000) < 0.5, -10.0, 12.0), rng.uniform(-3, 3, 6000), rng.uniform(0, 4, 6000)]
    T = make(rot_z(0.02), [0.5, 0.2, 0.0])
    for points, degenerate in ((walls, True), (np.r_[walls, cross], False)):
        query, match = LocalMap((points - T[:3, 3]) @ T[:3, :3]), LocalMap(points)  # T_match_query = T
        from slam.config import VerificationConfig
        defaults = VerificationConfig()  # the bound the Hessian's translation conditioning is held to
        res = get_verifier(defaults, min_structure_fitness=0.0).verify(query, match, initial_guesses(T))
        assert defaults.min_information_ratio > 0
        assert res.reason.startswith("degenerate") == degenerate, res.reason
        off = get_verifier(defaults, min_information_ratio=0.0, min_structure_fitness=0.0).verify(
            query, match, initial_guesses(T))
        assert off.accepted, off.reason


def test_chain_guess_carries_an_accepted_loop_over_the_drift():
    """The graph's poses of the query side drifted 3 m / 8 deg from the match side's; the loop
    (q', m') measured the true relative pose. The chained guess of the next pair (q, m) is
    exact, the graph's own guess is off by the drift."""
    rng = np.random.default_rng(0)
    true = {k: make(rot_z(rng.uniform(-3, 3)), rng.uniform(-20, 20, 3)) for k in ("q0", "q", "m0", "m")}
    drift = make(rot_z(np.radians(8.0)), [3.0, -1.0, 0.2])
    graph = {k: (drift @ T if k.startswith("q") else T) for k, T in true.items()}
    loop = inv(true["m0"]) @ true["q0"]
    T = chain_guess(loop, graph["q0"], graph["m0"], graph["q"], graph["m"])
    want = inv(true["m"]) @ true["q"]
    dt, dr = pose_error(want, T)
    assert dt < 1e-9 and dr < 1e-7
    assert pose_error(want, graph_guess(graph["q"], graph["m"]))[0] > 1.0
    names = [n for n, _ in initial_guesses(graph_guess(graph["q"], graph["m"]), yaw=0.3, chained=T)]
    assert names[0] == CHAIN and "graph" in names
    G = graph_guess(graph["q"], graph["m"])  # the graph agrees with the chain: it is the start, not tried twice
    assert [n for n, _ in initial_guesses(G, yaw=0.3, chained=G)] == [CHAIN, "graph+yaw", "descriptor"]


class _StageSpy(Registration):
    """Records the `coarse` flag of every alignment."""

    def __init__(self, **kw):
        super().__init__(**verifier_params(**kw)[Registration])
        self.calls: list[bool] = []

    def align_prepared(self, source, target, T_init, coarse=True):
        self.calls.append(coarse)
        return super().align_prepared(source, target, T_init, coarse=coarse)


def test_a_chained_guess_runs_the_final_stage_alone(world, match_map):
    T_true = make(rot_z(np.radians(12.0)), [1.2, -0.6, 0.0])
    query = local_map(world, T_true)
    near = make(rot_z(np.radians(12.3)), [1.25, -0.58, 0.0])  # a loop's carried-over pose: centimetres off
    for name, coarse in ((CHAIN, [False]), ("graph", [True])):
        spy = _StageSpy()
        res = verifier_with(spy).verify(query, match_map, [(name, near)])
        assert res.accepted and res.initial_guess == name
        assert spy.calls == coarse, (name, spy.calls)
        assert pose_error(T_true, res.T_match_query)[0] < 0.05
    spy = _StageSpy(fine_first_fraction=0.0)  # off
    verifier_with(spy).verify(query, match_map, [(CHAIN, near)])
    assert spy.calls == [True]


def test_a_chained_guess_that_fails_falls_back_to_the_others(world, match_map):
    """A chain from a wrong loop (6 m, 60 deg off) fails, alone and with the coarse stages (the
    ground overlaps anywhere, so GICP alone may be tried first); then the graph's guess runs."""
    T_true = make(rot_z(np.radians(-10.0)), [0.8, 1.0, 0.0])
    spy = _StageSpy()
    res = verifier_with(spy).verify(local_map(world, T_true), match_map,
                               [(CHAIN, make(rot_z(np.radians(60.0)), [6.0, -5.0, 0.0])), ("graph", T_true)])
    assert res.accepted and res.initial_guess == "graph"
    assert spy.calls[-2:] == [True, True], spy.calls
    assert res.extra["guesses"][CHAIN]["reason"] != "accepted"


def test_a_loop_whose_sweeps_disagree_with_its_maps_is_rejected(world):
    """A local map merged at slipping odometry poses is off against its keyframe's own sweep (here
    the whole query map by 0.6 m along x, its sweep exact): the maps' ICP measures the map's pose,
    the sweeps put the query 0.6 m from it, beyond view_check_m: rejected. Within the bound, or
    with maps that have no sweep, the loop keeps the maps' pose and its covariance."""
    T_true = make(rot_z(np.radians(8.0)), [2.0, 1.0, 0.0])  # T_match_query
    slip = make(np.eye(3), [0.6, 0.0, 0.0])
    sweep = lambda T: local_map(world, T, radius=30.0).points  # noqa: E731
    match = LocalMap(points=local_map(world, np.eye(4)).points, view=sweep(np.eye(4)))
    query = LocalMap(points=local_map(world, T_true @ slip).points, view=sweep(T_true))
    guesses = initial_guesses(graph_guess(T_true, np.eye(4)))

    def verify(query_map=query, **params):
        return verifier_with(get_verifier().registration, **params).verify(query_map, match, guesses)

    apart = verify(view_check_m=0.4)
    assert not apart.accepted and "sweeps" in apart.reason and not apart.information.any()
    assert apart.extra["sweeps_apart_m"] == pytest.approx(0.6, abs=0.05)
    within, unchecked = verify(view_check_m=1.0), verify(view_check_m=None)
    assert within.accepted and unchecked.accepted and unchecked.extra["sweeps_apart_m"] is None
    np.testing.assert_allclose(within.T_match_query, unchecked.T_match_query, atol=1e-3)  # the maps' pose
    assert pose_error(T_true, within.T_match_query)[0] > 0.5
    no_view = verify(LocalMap(points=query.points), view_check_m=0.4)
    assert no_view.accepted and no_view.extra["sweeps_apart_m"] is None


def test_maps_of_an_external_odometry_get_the_external_covariance_scale(world, match_map):
    """external: the maps were merged at an external odometry's poses, so the loop's covariance
    (the one the gate, the group check and the graph use) is external_covariance_scale times ours."""
    from slam.config import load_config
    from slam.loop_closer import LoopCloser
    from slam.timing import StageTimer

    T_true = make(rot_z(np.radians(5.0)), [1.0, 0.5, 0.0])
    query, guesses = local_map(world, T_true), initial_guesses(graph_guess(T_true, np.eye(4)))
    ours = verifier_with(get_verifier().registration).verify(query, match_map, guesses)
    theirs = verifier_with(get_verifier().registration, external=True, external_covariance_scale=3.0).verify(
        query, match_map, guesses)
    assert ours.accepted and theirs.accepted
    np.testing.assert_allclose(theirs.information * 3.0, ours.information, rtol=0.05,
                               atol=0.01 * np.abs(ours.information).max())  # ICP reruns: threads, tiny jitter
    config = load_config()
    assert LoopCloser(config.loop_closure, config.verification, StageTimer(), external=True).verifier.scale == \
        config.verification.external_covariance_scale
    assert LoopCloser(config.loop_closure, config.verification, StageTimer()).verifier.scale == 1.0
