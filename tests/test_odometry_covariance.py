"""Keyframe edges from the odometry's own covariance (pose_graph.odometry_covariance): the VGICP
Hessian sees a corridor's free direction, covariances grow along the edge, the fixed model is the
fallback (and says so), the config checks its keys, and the bench's odometry NEES is chi2(6) for
errors drawn from the edges' covariances."""
import logging

import gtsam
import numpy as np
import pytest

from slam import geometry
from slam.bench.odometry_nees import edge_errors, fit_odometry_inflation, summarize_edges
from slam.config import load_config
from slam.datasets.base import Frame
from slam.datasets.poses_io import write_kitti
from slam.errors import ConfigError
from slam.odometry.edges import EdgeCovariance, OdometryEdge, read_edges, write_edges
from slam.odometry.external import compound_covariance
from slam.odometry.kinds import VgicpOdometry
from slam.pipeline import SlamPipeline
from slam.pose_graph import odometry_information
from verification.verifier import translation_conditioning

NOISE_M = 0.01


def _plane(rng, n, origin, u, v, extent_u, extent_v):
    a, b = rng.uniform(-1, 1, (2, n, 1))
    return origin + a * extent_u * np.asarray(u, float) + b * extent_v * np.asarray(v, float)


def corridor(rng, n=6000):
    """Two walls at y = +-3 m and a floor, 80 m long in x: nothing fixes x."""
    x, y, z = np.eye(3)
    parts = [_plane(rng, n, [0, 3, 0.5], x, z, 40, 2), _plane(rng, n, [0, -3, 0.5], x, z, 40, 2),
             _plane(rng, n, [0, 0, -1.5], x, y, 40, 3)]
    return np.concatenate(parts) + rng.normal(0, NOISE_M, (3 * n, 3))


def room(rng, n=4000):
    """The corridor closed by walls at x = +-8 m and cut to them: every direction is fixed."""
    x, y, z = np.eye(3)
    walls = [_plane(rng, n, [0, 3, 0.5], x, z, 8, 2), _plane(rng, n, [0, -3, 0.5], x, z, 8, 2),
             _plane(rng, n, [8, 0, 0.5], y, z, 3, 2), _plane(rng, n, [-8, 0, 0.5], y, z, 3, 2),
             _plane(rng, n, [0, 0, -1.5], x, y, 8, 3)]
    return np.concatenate(walls) + rng.normal(0, NOISE_M, (5 * n, 3))


def _step_covariance(scene: np.ndarray, rng) -> tuple[np.ndarray, object]:
    """VGICP odometry's covariance of a second scan of `scene` (a new noise draw) 0.3 m further in x."""
    cfg = load_config(None, data={"deskew": False, "max_range": 60.0}, odometry={"voxel_size": 0.5})
    model = VgicpOdometry(cfg.data, cfg.odometry)
    first = model.register(scene, None)
    assert first.covariance is None  # the first scan is registered to nothing
    moved = scene + rng.normal(0, NOISE_M, scene.shape) - [0.3, 0.0, 0.0]
    out = model.register(moved, None)
    assert out.covariance is not None
    return out.covariance, out


def test_a_corridor_gives_a_larger_sigma_along_it_than_across():
    """Catches: the Hessian read translation-first (x would be a rotation axis), or its residual
    scale dropped (the sigmas would not be metres)."""
    rng = np.random.default_rng(0)
    C_corr, _ = _step_covariance(corridor(rng), rng)
    C_room, _ = _step_covariance(room(rng), rng)
    sig_corr, sig_room = np.sqrt(np.diag(C_corr)[3:]), np.sqrt(np.diag(C_room)[3:])
    assert sig_corr[0] > 8 * max(sig_corr[1], sig_corr[2]), sig_corr  # along x much looser than across
    assert sig_corr[0] > 3 * sig_room[0], (sig_corr, sig_room)  # closing the ends fixes x
    assert sig_room.max() < 3 * sig_room.min(), sig_room
    # metres: a few points' worth of a 1 cm noise, not unit-free weights
    assert 1e-5 < sig_room.min() < NOISE_M, sig_room
    # the verifier's conditioning test sees the same degeneracy in the inverse
    H_corr, H_room = np.linalg.inv(C_corr), np.linalg.inv(C_room)
    assert translation_conditioning(H_corr) < 0.1 * translation_conditioning(H_room)


def test_the_edge_covariance_grows_with_its_length():
    """Compounded with the adjoint: more steps, larger; the heading's uncertainty spreads sideways
    faster than the steps add up (a plain sum would grow linearly)."""
    step = geometry.make(np.eye(3), [1.0, 0.0, 0.0])
    cov = np.diag([1e-6, 1e-6, 1e-5, 1e-4, 1e-4, 1e-4])
    edge, traces, lateral = EdgeCovariance(), [], []
    for _ in range(6):
        edge.add(step, cov)
        traces.append(np.trace(edge.covariance[3:, 3:]))
        lateral.append(edge.covariance[4, 4])
    assert np.all(np.diff(traces) > 0)
    assert lateral[-1] > 6 * cov[4, 4] * 1.5  # beyond the sum of the lateral variances
    expected = np.zeros((6, 6))
    for _ in range(6):
        expected = compound_covariance(expected, step, cov)
    np.testing.assert_allclose(np.linalg.inv(edge.information()), expected, rtol=1e-6)
    edge.add(step, None)  # one step without a covariance: the edge has none
    assert edge.information() is None
    edge.reset()
    assert edge.information() is None and edge.complete


def _box_frames(rng, n=30, step_m=0.25):
    """A closed box seen from a sensor driving along x (scans in the sensor frame)."""
    scene = room(rng, 3000) * [1.5, 1.0, 1.0]
    frames, poses = [], []
    for k in range(n):
        T = geometry.make(np.eye(3), [step_m * k - 4.0, 0.0, 0.0])
        pts = geometry.transform_points(geometry.inv(T), scene + rng.normal(0, NOISE_M, scene.shape))
        frames.append(Frame(k, pts))
        poses.append(T)
    return frames


def _run(frames, **pose_graph):
    config = load_config(loop_closure={"enabled": False}, local_map={"kind": "scan"},
                         data={"deskew": False, "max_range": 60.0}, keyframes={"distance_m": 2.0},
                         odometry={"voxel_size": 1.0, **pose_graph.pop("odometry", {})}, pose_graph=pose_graph)
    pipeline = SlamPipeline(config)
    for k, f in enumerate(frames):
        pipeline.process_scan(k, f, 0.1 * k)
    pipeline.close()
    assert len(pipeline.odometry_edges) >= 2
    return pipeline


@pytest.fixture(scope="module")
def box_frames():
    return _box_frames(np.random.default_rng(4))


def test_vgicp_edges_come_from_the_registration_and_scale_with_the_inflation(box_frames):
    reg = _run(box_frames, odometry_covariance_inflation=10.0)
    reg2 = _run(box_frames, odometry_covariance_inflation=20.0)
    model = _run(box_frames, odometry_covariance="model")
    assert [e.source for e in reg.odometry_edges] == ["registration"] * len(reg.odometry_edges)
    for a, b, m, (_, _, T, info) in zip(reg.odometry_edges, reg2.odometry_edges, model.odometry_edges, reg._edges):
        scale = np.abs(a.information).max()
        np.testing.assert_allclose(b.information, a.information / 2, rtol=1e-5, atol=1e-6 * scale)  # linear in the inflation
        np.testing.assert_allclose(info, a.information)  # what the graph got
        assert m.source == "model"
        np.testing.assert_allclose(m.information, odometry_information(model.config.pose_graph, T))
        assert not np.allclose(a.information, m.information, rtol=0.5)


KISS_DRIFT = {"kind": "kiss-icp", "kiss_icp_drift_rot_deg_per_sqrt_m": 0.017, "kiss_icp_drift_trans_m_per_sqrt_m": 0.03}


def test_kiss_icp_takes_the_fixed_model_and_says_so(box_frames, caplog):
    with caplog.at_level(logging.INFO, logger="slam.pipeline"):
        kiss = _run(box_frames, odometry={"kind": "kiss-icp"})
    assert {e.source for e in kiss.odometry_edges} == {"model"}
    for e, (_, _, T, info) in zip(kiss.odometry_edges, kiss._edges):
        np.testing.assert_allclose(info, odometry_information(kiss.config.pose_graph, T))
    said = [r for r in caplog.records if "fixed pose_graph.odom_* model" in r.getMessage()]
    assert len(said) == 1 and "kiss-icp" in said[0].getMessage()


def test_kiss_icp_drift_model_gives_a_random_walk_and_says_so(box_frames, caplog):
    """With odometry.kiss_icp_drift_* set, KISS-ICP's edges get sigma = rate * sqrt(distance), not
    the fixed model, and the log says which; odometry_covariance "model" still means the fixed model."""
    with caplog.at_level(logging.INFO, logger="slam.pipeline"):
        kiss = _run(box_frames, odometry=dict(KISS_DRIFT))
    assert {e.source for e in kiss.odometry_edges} == {"drift"}
    for e, (_, _, T, info) in zip(kiss.odometry_edges, kiss._edges):
        root = np.sqrt(max(np.linalg.norm(T[:3, 3]), 0.5))
        sigmas = np.r_[[np.radians(0.017) * root] * 3, [0.03 * root] * 3]
        np.testing.assert_allclose(np.diag(info) ** -0.5, sigmas)
        np.testing.assert_allclose(e.information, info)
        assert not np.allclose(info, odometry_information(kiss.config.pose_graph, T), rtol=0.5)
    said = [r for r in caplog.records if "kiss_icp_drift" in r.getMessage()]
    assert len(said) == 1 and "kiss-icp" in said[0].getMessage()
    model = _run(box_frames, odometry=dict(KISS_DRIFT), odometry_covariance="model")
    assert {e.source for e in model.odometry_edges} == {"model"}
    with pytest.raises(ConfigError, match="go together"):
        load_config(odometry={"kind": "kiss-icp", "kiss_icp_drift_rot_deg_per_sqrt_m": 0.017})


def test_a_skipped_scan_puts_its_edge_on_the_fixed_model(box_frames):
    config = load_config(loop_closure={"enabled": False}, local_map={"kind": "scan"},
                         data={"deskew": False, "max_range": 60.0}, odometry={"voxel_size": 1.0})
    pipeline = SlamPipeline(config)
    for k, f in enumerate(box_frames):
        if k == 5:
            assert pipeline.skip_scan(k)
        else:
            pipeline.process_scan(k, f, 0.1 * k)
    pipeline.close()
    edges = pipeline.odometry_edges
    across = [e for e in edges if e.from_scan < 5 <= e.to_scan]
    assert len(across) == 1 and across[0].source == "model"
    assert {e.source for e in edges if e is not across[0]} == {"registration"}


@pytest.mark.parametrize("override", [{"odometry_covariance": "hessian"}, {"odometry_covariance_inflation": 0.0},
                                      {"odometry_covariance_inflaton": 2.0}])
def test_config_rejects_bad_odometry_covariance_keys(override):
    with pytest.raises(ConfigError):
        load_config(pose_graph=override)


def test_default_is_the_registration():
    assert load_config().pose_graph.odometry_covariance == "registration"


def test_bench_odometry_nees_is_chi2_for_errors_drawn_from_the_edges_covariance(tmp_path):
    """Catches: the error taken the other way round (T_true^-1 T_odom, or in the world frame) or
    translation-first, and the information inverted twice."""
    rng = np.random.default_rng(7)
    n = 1500
    A = rng.normal(size=(6, 6)) * [0.002] * 3 + np.eye(6) * 0.01
    A[:3] *= 0.05  # rotation (rad) much tighter than translation (m), and correlated with it
    C = A @ A.T
    step = geometry.make(geometry.rot_z(0.2), [2.0, 0.3, 0.0])
    odom, gt = [np.eye(4)], [np.eye(4)]
    edges = []
    for k in range(n):
        xi = rng.multivariate_normal(np.zeros(6), C)
        odom.append(odom[-1] @ step)
        gt.append(gt[-1] @ step @ gtsam.Pose3.Expmap(xi).matrix())  # GTSAM's right perturbation
        edges.append(OdometryEdge(k, k + 1, np.linalg.inv(C), "registration"))
    # the odometry's world frame differs from the ground truth's: relative poses do not care
    odom = geometry.make(np.eye(3), [5.0, 1.0, 0.0]) @ np.stack(odom)
    write_kitti(tmp_path / "odometry_kitti.txt", odom)
    write_edges(tmp_path / "odometry_edges.csv", edges)
    assert read_edges(tmp_path / "odometry_edges.csv")[3].source == "registration"
    errors = edge_errors(tmp_path, np.stack(gt), lambda p: p, {})
    stats = summarize_edges(errors)
    assert stats["edges"] == n
    assert 5.4 < stats["mean"] < 6.6 and 4.7 < stats["median"] < 6.0, stats
    assert fit_odometry_inflation(errors, 10.0) == pytest.approx(10.0 * stats["mean"] / 6)
    # the fixed model for 2 m edges (sigma 9 cm, 0.09 deg) is far looser than C here
    assert stats["fixed_mean"] < 1.0
