"""The drift model of an external odometry without covariances (odometry.external.drift_*): a random
walk whose keyframe edges get sigma = rate * sqrt(distance); the fixed pose_graph.odom_* model when
it is off; the poses' own covariances when they have them."""
from __future__ import annotations

import numpy as np
import pytest

from slam import geometry
from slam.config import load_config
from slam.datasets.base import Frame
from slam.errors import ConfigError
from slam.odometry.external import compound_covariance
from slam.pipeline import SlamPipeline
from slam.pose_graph import drift_information, external_edge_information, odometry_information


def forward(d: float) -> np.ndarray:
    return geometry.make(t=np.array([d, 0.0, 0.0]))


def test_drift_sigmas_grow_with_the_root_of_the_distance() -> None:
    ext = load_config(odometry={"external": {"drift_rot_deg_per_sqrt_m": 0.02, "drift_trans_m_per_sqrt_m": 0.1}}).odometry.external
    sig = lambda d: np.diag(drift_information(ext, forward(d))) ** -0.5  # noqa: E731
    np.testing.assert_allclose(sig(8.0), 2 * sig(2.0))  # sqrt, not linear (the fixed model's floor + rate * d)
    np.testing.assert_allclose(sig(2.0), np.r_[[np.radians(0.02) * np.sqrt(2)] * 3, [0.1 * np.sqrt(2)] * 3])
    np.testing.assert_allclose(sig(0.01), sig(ext.drift_min_distance_m))  # a stop is not infinitely sure


ALOAM = {"drift_rot_deg_per_sqrt_m": 0.01, "drift_trans_m_per_sqrt_m": 0.1}  # the rates fitted for A-LOAM


def test_a_drift_edge_is_the_same_however_the_keyframes_split_it() -> None:
    """A random walk: two 1 m edges compound to the 2 m edge's noise (the fixed model's would not)."""
    config = load_config(odometry={"external": ALOAM})
    ext, pg = config.odometry.external, config.pose_graph
    cov = lambda info: np.linalg.inv(info)  # noqa: E731
    halves = compound_covariance(cov(drift_information(ext, forward(1.0))), forward(1.0),
                                 cov(drift_information(ext, forward(1.0))))
    np.testing.assert_allclose(np.diag(halves), np.diag(cov(drift_information(ext, forward(2.0)))), rtol=0.02)
    fixed = compound_covariance(cov(odometry_information(pg, forward(1.0))), forward(1.0),
                                cov(odometry_information(pg, forward(1.0))))
    assert not np.allclose(np.diag(fixed), np.diag(cov(odometry_information(pg, forward(2.0)))), rtol=0.2)


def _edges(covariance, **external):
    config = load_config(loop_closure={"enabled": False}, local_map={"kind": "scan"},
                         keyframes={"distance_m": 2.0, "angle_deg": 170.0}, odometry={"external": external})
    pipeline = SlamPipeline(config)
    points = np.random.default_rng(0).uniform(-10, 10, (200, 3))
    T = np.eye(4)
    for k in range(13):
        pipeline.process_pose(k, Frame(k, points), 0.1 * k, T, covariance)
        T = T @ geometry.make(R=geometry.rot_z(0.01), t=np.array([0.5, 0.02, 0.0]))
    pipeline.close()
    assert len(pipeline.odometry_edges) >= 2
    return config, pipeline


def test_pipeline_puts_poses_without_covariance_on_the_drift_model() -> None:
    config, pipeline = _edges(None, **ALOAM)
    for e, (_, _, T, info) in zip(pipeline.odometry_edges, pipeline._edges):
        assert e.source == "drift"
        np.testing.assert_allclose(info, drift_information(config.odometry.external, T))
        np.testing.assert_allclose(e.information, info)
        assert not np.allclose(info, odometry_information(config.pose_graph, T), rtol=0.5)


def test_drift_model_off_falls_back_to_the_fixed_model() -> None:
    assert load_config().odometry.external.drift_rot_deg_per_sqrt_m is None  # off by default
    config, pipeline = _edges(None, drift_rot_deg_per_sqrt_m=None)
    assert external_edge_information(config, np.eye(4))[1] == "model"
    for e, (_, _, T, info) in zip(pipeline.odometry_edges, pipeline._edges):
        assert e.source == "model"
        np.testing.assert_allclose(info, odometry_information(config.pose_graph, T))


def test_poses_with_covariances_keep_their_own() -> None:
    _, pipeline = _edges(np.diag([1e-6] * 3 + [1e-4] * 3))
    assert {e.source for e in pipeline.odometry_edges} == {"external"}


@pytest.mark.parametrize("bad", [{"drift_rot_deg_per_sqrt_m": 0.0}, {"drift_trans_m_per_sqrt_m": -0.1},
                                 {"drift_min_distance_m": 0.0}])
def test_drift_model_rejects_non_positive_rates(bad) -> None:
    with pytest.raises(ConfigError):
        load_config(odometry={"external": bad})
