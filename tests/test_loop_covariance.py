"""The loop covariance is metric and means what it says: ICP's predicted covariance against a
Monte-Carlo of planted noise, degeneracy whatever the scale, one matrix for the checks and the graph."""
from __future__ import annotations

import numpy as np
import pytest

from slam import geometry as g
from slam.config import ConsistencyConfig, VerificationConfig, load_config
from slam.errors import ConfigError
from slam.consistency import LoopConsistency
from slam.pose_graph import PoseGraph
from test_consistency import _graph, _loop, _route
from verification.registration import Registration, RegistrationOutput
from verification.verifier import get_verifier, registration_covariance, translation_conditioning


def _plane(origin, u, v, lu, lv, spacing):
    a, b = np.meshgrid(np.arange(0, lu, spacing), np.arange(0, lv, spacing))
    return np.asarray(origin, float) + np.outer(a.ravel(), u) + np.outer(b.ravel(), v)


def _street(spacing: float = 0.5) -> np.ndarray:
    """Surface points of a floor, two street walls and three boxes turned to other headings."""
    parts = [_plane([-20, -20, 0], [1, 0, 0], [0, 1, 0], 40, 40, spacing),
             _plane([-20, -8, 0.1], [1, 0, 0], [0, 0, 1], 40, 6, spacing),
             _plane([-20, 9, 0.1], [1, 0, 0], [0, 0, 1], 40, 5, spacing)]
    for cx, cy, yaw in ((-10, 3, 0.3), (6, -3, -0.5), (14, 4, 1.0)):
        ux, uy = np.array([np.cos(yaw), np.sin(yaw), 0]), np.array([-np.sin(yaw), np.cos(yaw), 0])
        for d in (ux, uy):
            parts.append(_plane([cx, cy, 0.1], d, [0, 0, 1], 3, 3, spacing))
    return np.concatenate(parts)


def _corridor(closed: bool, spacing: float = 0.4) -> np.ndarray:
    """Two long parallel walls and a floor (ICP cannot fix the position along them); `closed` adds
    cross walls."""
    parts = [_plane([-30, -3, 0], [1, 0, 0], [0, 0, 1], 60, 4, spacing),
             _plane([-30, 3, 0], [1, 0, 0], [0, 0, 1], 60, 4, spacing),
             _plane([-30, -3, 0], [1, 0, 0], [0, 1, 0], 60, 6, spacing)]
    if closed:
        parts += [_plane([-9, -3, 0], [0, 1, 0], [0, 0, 1], 6, 4, spacing),
                  _plane([11, -3, 0], [0, 1, 0], [0, 0, 1], 6, 4, spacing)]
    return np.concatenate(parts)


def _fine(scale: float, kind: str = "GICP") -> Registration:
    """The verifier's final ICP stage alone, on clouds kept as they are (no downsampling to speak of)."""
    return Registration(voxel_size=0.01 * scale, max_correspondence_distance=1.0 * scale,
                        coarse_correspondence_distances=(), registration_type=kind,
                        coarse_registration_type="PLANE_ICP", coarse_voxel_size=None, num_threads=2,
                        coarse_min_inlier_fraction=0.0, fine_first_fraction=0.0)


def _log_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    omega, v = g.se3_log(g.inv(T_est) @ T_true)
    return np.r_[omega, v]


@pytest.mark.parametrize("kind", ["GICP", "ICP"])
@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_predicted_covariance_matches_monte_carlo(kind, scale):
    """The same surface points seen twice with independent 2 cm noise (times `scale`, points and
    noise alike): the covariance ICP predicts (residual variance times the inverse Hessian) is the
    spread of its estimates, axis by axis within a factor of 2, and its NEES is chi2(6)'s. Metres
    and radians: at 10x the scale translation sigmas grow 10x, rotation sigmas stay."""
    rng = np.random.default_rng(7)
    points = _street() * scale
    T = g.make(g.rot_z(0.05), np.array([0.6, -0.3, 0.05]) * scale)
    reg, sigma = _fine(scale, kind), 0.02 * scale
    errors, predicted = [], []
    for _ in range(12):
        source = g.transform_points(g.inv(T), points + rng.normal(0, sigma, points.shape))
        target = points + rng.normal(0, sigma, points.shape)
        out = reg.align(source, target, T)
        assert out.converged
        errors.append(_log_error(out.T, T))
        predicted.append(registration_covariance(out))
    E, P = np.array(errors), np.mean(predicted, axis=0)
    mc_sd, pred_sd = np.sqrt(np.mean(E**2, axis=0)), np.sqrt(np.diag(P))
    assert np.all((pred_sd > mc_sd / 2) & (pred_sd < mc_sd * 2)), (mc_sd, pred_sd)
    nees = np.mean([e @ np.linalg.solve(C, e) for e, C in zip(errors, predicted)])
    assert 3.0 < nees < 12.0, nees
    # the units: translation sigmas of the order of sigma / sqrt(points), in metres, rotation unit-free
    assert pred_sd[3:].max() < sigma and pred_sd[3:].min() > sigma / np.sqrt(len(points)) / 10
    assert 1e-6 < pred_sd[:3].min() and pred_sd[:3].max() < 1e-3


def test_covariance_scales_with_the_noise():
    """Three times the noise, nine times the predicted variance (the residuals, not a constant)."""
    rng = np.random.default_rng(3)
    points = _street()
    T = g.make(g.rot_z(0.05), [0.6, -0.3, 0.05])
    covs = []
    for sigma in (0.01, 0.03):
        out = _fine(1.0).align(g.transform_points(g.inv(T), points + rng.normal(0, sigma, points.shape)),
                               points + rng.normal(0, sigma, points.shape), T)
        covs.append(np.diag(registration_covariance(out)))
    assert np.allclose(covs[1] / covs[0], 9.0, rtol=0.3), covs[1] / covs[0]


def test_verifier_covariance_is_inflated_registration_covariance_plus_floor():
    """What the loop gets: k times the registration's covariance plus the stated metric floor (a
    variance per axis), its inverse the information, whatever the Hessian's scale."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    H = A @ A.T + 6 * np.eye(6)
    verifier = get_verifier(covariance_inflation=50.0, covariance_inflation_exponent=0.0, covariance_floor_m=0.02,
                            covariance_floor_deg=0.1)
    floor = np.diag([np.radians(0.1) ** 2] * 3 + [0.02**2] * 3)
    for weight in (1.0, 1e4):  # residual weights of another scale: error and Hessian scale alike
        out = RegistrationOutput(np.eye(4), True, H * weight, num_inliers=1000, error=300.0 * weight, residual_dim=1)
        unit = registration_covariance(out)
        np.testing.assert_allclose(unit, (2 * 300.0 / (1000 - 6)) * np.linalg.inv(H), rtol=1e-9)
        np.testing.assert_allclose(verifier.covariance(out), 50.0 * unit + floor, rtol=1e-9)
        np.testing.assert_allclose(verifier.information(out) @ verifier.covariance(out), np.eye(6), atol=1e-8)
    singular = RegistrationOutput(np.eye(4), True, np.diag([1.0, 1, 1, 1, 1, 0]), 1000, 300.0)
    assert registration_covariance(singular) is None and not verifier.information(singular).any()



def test_inflation_grows_with_the_registrations_own_translation_sigma():
    """With an exponent b, a registration whose covariance is 4x (sigma 2x) is inflated 2^b x more:
    the loop's covariance is k (s / ref)^b C + floor, s = C's translation sigma per axis, and the
    information is its inverse. At s = ref the inflation is k itself."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    H = (A @ A.T + 6 * np.eye(6)) * 1e6
    k, b, ref = 300.0, 2.5, 0.001
    verifier = get_verifier(covariance_inflation=k, covariance_inflation_exponent=b, covariance_reference_m=ref,
                            covariance_floor_m=0.005, covariance_floor_deg=0.01)
    floor = np.diag([np.radians(0.01) ** 2] * 3 + [0.005**2] * 3)
    outs = [RegistrationOutput(np.eye(4), True, H, num_inliers=1000, error=e, residual_dim=1) for e in (300.0, 1200.0)]
    C0, C1 = (registration_covariance(o) for o in outs)
    np.testing.assert_allclose(C1, 4 * C0, rtol=1e-9)
    f0, f1 = verifier.inflation(C0), verifier.inflation(C1)
    assert f1 / f0 == pytest.approx(2.0**b, rel=1e-9)
    s0 = np.sqrt(np.trace(C0[3:, 3:]) / 3)
    assert f0 == pytest.approx(k * (s0 / ref) ** b, rel=1e-9)
    for out, C, f in zip(outs, (C0, C1), (f0, f1)):
        np.testing.assert_allclose(verifier.covariance(out), f * C + floor, rtol=1e-9)
        np.testing.assert_allclose(verifier.information(out) @ verifier.covariance(out), np.eye(6), atol=1e-6)
    at_ref = np.diag([1e-6] * 3 + [ref**2] * 3)
    assert verifier.inflation(at_ref) == pytest.approx(k, rel=1e-9)
    flat = get_verifier(covariance_inflation=k, covariance_inflation_exponent=0.0)
    assert flat.inflation(C0) == flat.inflation(C1) == k


def test_nees_bench_recovers_the_registration_covariance_and_fits_the_model():
    """The bench undoes the verifier's inflation exactly (any exponent), and fitting loops whose
    errors are drawn from k (s / ref)^b C + floor gives back b and k."""
    from slam.bench.nees import fit_inflation_model, unscale

    rng = np.random.default_rng(3)
    k, b, ref = 800.0, 2.0, 0.001
    verifier = get_verifier(covariance_inflation=k, covariance_inflation_exponent=b, covariance_reference_m=ref)
    floor = verifier.floor
    unit, errors = [], []
    for _ in range(400):
        A = rng.normal(size=(6, 6))
        C = (A @ A.T + 3 * np.eye(6)) * 1e-7 * np.exp(rng.uniform(-2.5, 2.5))  # sigmas ~0.1-3 mm, 1e-4 rad
        D = verifier.inflation(C) * C
        np.testing.assert_allclose(unscale(D, k, b, ref), C, rtol=1e-9)
        unit.append(C)
        errors.append(rng.multivariate_normal(np.zeros(6), D + floor))
    k_fit, b_fit = fit_inflation_model(errors, unit, floor, ref)
    assert b_fit == pytest.approx(b, abs=0.25)
    assert k_fit == pytest.approx(k, rel=0.35)
    k_flat, b_flat = fit_inflation_model(errors, [verifier.inflation(C) * C for C in unit], floor, ref)
    assert b_flat < 0.25  # the errors already match the inflated covariances: nothing left to grow


def test_nees_bench_undoes_the_external_covariance_scale_of_a_run_on_an_external_odometry(tmp_path):
    """A run on an external odometry (metrics.json names it) with maps at its poses wrote
    external_covariance_scale times the covariance; the bench recovers the same registration
    covariance C from every run."""
    import json

    import yaml
    from slam.bench.nees import LoopError, registration_covariances
    from slam.config import VerificationConfig

    C = np.diag([1e-7, 2e-7, 1.5e-7, 4e-6, 3e-6, 5e-6])
    for external, refined in ((False, False), (True, False), (True, True)):
        # refined maps (odometry.external.refine_maps) take no scale
        verifier = get_verifier(external=external and not refined, external_covariance_scale=3.0)
        run = tmp_path / f"{external}{refined}"
        run.mkdir()
        ver = {**VerificationConfig().model_dump(mode="json"), "external_covariance_scale": 3.0}
        (run / "config.yaml").write_text(yaml.safe_dump({"verification": ver,
                                                         "odometry": {"external": {"refine_maps": refined}}}))
        (run / "metrics.json").write_text(json.dumps({"odometry": {"source": "poses.txt"}} if external else {}))
        sigma = verifier.scale * (verifier.inflation(C) * C + verifier.floor)
        recovered = registration_covariances(run, [LoopError(1, 0, np.zeros(6), sigma)])[0]
        np.testing.assert_allclose(recovered, C, rtol=1e-6)


def _conditioning(closed: bool, scale: float, noise: float, seed: int = 1) -> float:
    rng = np.random.default_rng(seed)
    T = g.make(g.rot_z(0.02), np.array([0.5, 0.2, 0.0]) * scale)
    points = _corridor(closed) * scale
    out = _fine(scale).align(g.transform_points(g.inv(T), points + rng.normal(0, noise * scale, points.shape)),
                             points + rng.normal(0, noise * scale, points.shape), T)
    return translation_conditioning(out.H)


@pytest.mark.parametrize("scale, noise", [(0.1, 0.01), (1.0, 0.02), (10.0, 0.01)])
def test_degeneracy_is_seen_in_a_corridor_at_any_scale(scale, noise):
    """Translation conditioning of the Hessian, before inflation and floor: a corridor (walls and a
    floor, nothing across) is degenerate under the default bound at any size of the scene and of its
    noise; the same corridor with cross walls is not, with the ratio it has at 1x and 1 cm."""
    bound = VerificationConfig().min_information_ratio
    corridor, closed = _conditioning(False, scale, noise), _conditioning(True, scale, noise)
    assert corridor < bound < closed, (corridor, closed)
    assert closed == pytest.approx(_conditioning(True, 1.0, 0.01), rel=0.2)


def test_corridor_loop_rejected_by_the_verifier_as_degenerate():
    """Through the whole verifier (default config): the corridor loop is rejected as degenerate,
    the closed one accepted with a covariance at least the floor on every axis."""
    from loopclosure.types import LocalMap
    from verification.initial_guess import initial_guesses

    rng = np.random.default_rng(2)
    T = g.make(g.rot_z(0.02), [0.5, 0.2, 0.0])
    cfg = VerificationConfig()
    for closed in (False, True):
        points = _corridor(closed, spacing=0.2) + rng.normal(0, 0.01, (len(_corridor(closed, spacing=0.2)), 3))
        query, match = LocalMap(g.transform_points(g.inv(T), points)), LocalMap(points)
        res = get_verifier(cfg, min_structure_fitness=0.0).verify(query, match, initial_guesses(T))
        assert res.reason.startswith("degenerate") == (not closed), res.reason
        if closed:
            assert res.accepted
            sd = np.sqrt(np.diag(np.linalg.inv(res.information)))
            assert np.all(sd[3:] >= cfg.covariance_floor_m * (1 - 1e-6))
            assert np.all(sd[:3] >= np.radians(cfg.covariance_floor_deg) * (1 - 1e-6))


class _Spy(PoseGraph):
    """Records the matrix every loop check and loop factor is given."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.seen: list[tuple[str, np.ndarray]] = []

    def loop_chi2(self, match, query, T, covariance):
        self.seen.append(("gate", np.linalg.inv(covariance)))
        return super().loop_chi2(match, query, T, covariance)

    def gnc_weights(self, loops, probability, keys=None):
        self.seen += [("gnc", info) for *_, info in loops]
        return super().gnc_weights(loops, probability, keys=keys)

    def add_loop(self, match, query, T, information):
        self.seen.append(("graph", np.asarray(information)))
        return super().add_loop(match, query, T, information)


def test_gate_group_check_and_graph_weigh_a_loop_with_the_same_matrix():
    gt = _route(120)
    graph = _graph(gt)
    spy = _Spy("cauchy", 1.0, extra_iterations=3)
    # the same odometry chain in the spy
    for i in range(len(gt)):
        spy.add_keyframe(i, graph.pose(i))
        if i:
            spy.add_odometry(i - 1, i, g.inv(gt[i - 1]) @ gt[i], np.diag([1 / np.radians(0.1) ** 2] * 3 + [400.0] * 3))
    spy.optimize()
    cons = LoopConsistency(ConsistencyConfig(group_every_keyframes=1))
    rec = _loop(gt, 110, 5)
    info = np.diag([1e5, 1e5, 2e5, 900.0, 400.0, 2500.0])  # a loop's own, anisotropic
    rec.result.information = info.copy()
    assert cons.offer(spy, rec)
    cons.group_check(spy)
    kinds = [k for k, _ in spy.seen]
    assert {"gate", "graph", "gnc"} <= set(kinds)
    for kind, M in spy.seen:
        np.testing.assert_allclose(M, info, rtol=1e-9, err_msg=kind)


def test_the_old_mixed_unit_keys_are_gone():
    for section, key in (("verification", "information_scale"), ("verification", "max_information"),
                         ("verification", "min_information"), ("consistency", "loop_sigma_m"),
                         ("consistency", "loop_sigma_deg")):
        with pytest.raises(ConfigError):
            load_config(None, **{section: {key: 1.0}})


def test_bench_error_is_gtsams_between_factor_residual():
    """The NEES bench's error, Log(T_measured^-1 T_true) rotation first, is the residual GTSAM's
    loop factor sees at the true poses."""
    import gtsam

    from slam.bench.nees import se3_error

    rng = np.random.default_rng(4)
    for _ in range(5):
        T_meas = gtsam.Pose3.Expmap(rng.normal(size=6)).matrix()
        T_true = T_meas @ gtsam.Pose3.Expmap(rng.normal(scale=0.05, size=6)).matrix()
        factor = gtsam.BetweenFactorPose3(0, 1, gtsam.Pose3(T_meas), gtsam.noiseModel.Unit.Create(6))
        values = gtsam.Values()
        values.insert(0, gtsam.Pose3())
        values.insert(1, gtsam.Pose3(T_true))
        residual = factor.unwhitenedError(values)
        np.testing.assert_allclose(se3_error(T_meas, T_true), residual, atol=1e-6)


def test_far_off_cluster_does_not_drag_the_group_check():
    """Loops as confident as ICP's (2 cm, 0.02 deg): 12 true ones, and 10 wrong ones that agree
    with each other, one 70 m block over (aliasing). The gate holds the cluster back far off; the
    group check keeps the true loops and lets none of the cluster in."""
    gt = _route()
    graph = _graph(gt, drift_yaw=np.radians(0.02))
    cons = LoopConsistency(ConsistencyConfig(group_every_keyframes=1))
    tight = np.diag([1 / np.radians(0.02) ** 2] * 3 + [1 / 0.02**2] * 3)
    true = [_loop(gt, q, q - 150) for q in range(170, 240, 6)]
    cluster = [_loop(gt, q, q - 150, error=g.make(t=[70.0, 0.0, 0.0])) for q in range(173, 233, 6)]
    for rec in true + cluster:
        rec.result.information = tight.copy()
    for rec in cluster[:3] + true + cluster[3:]:
        cons.offer(graph, rec)
        graph.optimize()
    cons.group_check(graph)
    assert all(r.result.accepted and r.handle is not None for r in true), [r.result.reason for r in true]
    assert not any(r.result.accepted or r.handle is not None for r in cluster)
