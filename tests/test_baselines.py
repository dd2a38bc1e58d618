"""Baseline descriptors M2DP and Fast Histogram: shapes, invariances, empty maps, bad params, config."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import wasserstein_distance

from loopclosure.descriptors import available, get_descriptor
from loopclosure.types import LocalMap
from slam.config import LoopClosureConfig
from slam.errors import ConfigError

NAMES = ["m2dp", "fast-histogram"]


def structured_cloud(seed: int, num_boxes: int = 6) -> np.ndarray:
    """(N,3) sensor-frame points, about 12k: ground disc at z=-1.73 and the walls of random boxes."""
    rng = np.random.default_rng(seed)
    r, a = 40.0 * np.sqrt(rng.uniform(0, 1, 4000)), rng.uniform(0, 2 * np.pi, 4000)
    parts = [np.column_stack([r * np.cos(a), r * np.sin(a), np.full(a.size, -1.73)])]
    for _ in range(num_boxes):
        centre = rng.uniform(-30, 30, 2)
        size = rng.uniform([3, 3, 3], [15, 15, 12])
        u = rng.uniform(-0.5, 0.5, (1400, 3)) * size
        side = rng.integers(0, 4, len(u))  # snap one horizontal coordinate to a wall
        u[:, 0] = np.where(side == 0, -size[0] / 2, np.where(side == 1, size[0] / 2, u[:, 0]))
        u[:, 1] = np.where(side == 2, -size[1] / 2, np.where(side == 3, size[1] / 2, u[:, 1]))
        parts.append(u + [centre[0], centre[1], size[2] / 2 - 1.73])
    return np.concatenate(parts)


def rotate_z(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


@pytest.fixture(scope="module")
def cloud() -> np.ndarray:
    return structured_cloud(0)


@pytest.mark.parametrize("name,size", [("m2dp", 4 * 16 + 8 * 16), ("fast-histogram", 80)])
def test_shape_dtype_finite(cloud, name, size):
    assert name in available()
    d = get_descriptor(name).describe(LocalMap(points=cloud))
    for arr in (d.vector, d.key):
        assert arr.shape == (size,) and arr.dtype == np.float32 and np.isfinite(arr).all()
    assert np.abs(d.vector).sum() > 0


def test_m2dp_unit_norm_and_sign(cloud):
    v = get_descriptor("m2dp").describe(LocalMap(points=cloud)).vector
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    assert v.min() >= -1e-6  # A >= 0, so the sign-fixed singular vectors are non-negative


@pytest.fixture(scope="module")
def other_cloud() -> np.ndarray:
    return structured_cloud(1)


@pytest.mark.parametrize("yaw", [0.4, 1.9, -2.7, np.pi])
def test_m2dp_yaw_invariant_and_discriminative(cloud, other_cloud, yaw):
    m2dp = get_descriptor("m2dp")
    ref = m2dp.describe(LocalMap(points=cloud))
    turned = m2dp.describe(LocalMap(points=rotate_z(cloud, yaw)[::-1]))  # order must not matter either
    other = m2dp.describe(LocalMap(points=other_cloud))
    d_same, yaw_est = m2dp.distance(turned, ref)
    d_other, _ = m2dp.distance(other, ref)
    assert yaw_est is None
    assert d_other > 0.1
    assert d_same < 0.05 * d_other


@pytest.mark.parametrize("yaw", [0.4, 1.9, -2.7, np.pi])
def test_fast_histogram_exactly_yaw_invariant(cloud, yaw):
    fh = get_descriptor("fast-histogram")
    ref = fh.describe(LocalMap(points=cloud))
    turned = fh.describe(LocalMap(points=rotate_z(cloud, yaw)))
    assert np.array_equal(ref.vector, turned.vector) and np.array_equal(ref.extra, turned.extra)
    assert fh.distance(turned, ref) == (0.0, None)


def test_fast_histogram_wasserstein(cloud, other_cloud):
    fh = get_descriptor("fast-histogram")
    a = fh.describe(LocalMap(points=cloud))
    b = fh.describe(LocalMap(points=other_cloud))
    shifted = fh.describe(LocalMap(points=cloud * 1.2))  # every range x1.2: a pure shift of mass outwards
    assert a.extra.sum() == pytest.approx(1.0)
    centres = (np.arange(fh.num_bins) + 0.5) * fh.bin_width
    for q in (b, shifted):
        d, yaw = fh.distance(q, a)
        assert yaw is None and d > 0.1
        assert d == pytest.approx(wasserstein_distance(centres, centres, q.extra, a.extra), rel=1e-9)
        euclid = float(np.linalg.norm(q.vector - a.vector))
        assert d <= euclid * (1 + 1e-5) <= np.sqrt(fh.num_bins) * d * (1 + 1e-5)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.ones((50, 3)), np.full((500, 3), np.nan)])
def test_empty_map_gives_zeros(cloud, name, points):
    desc = get_descriptor(name)
    empty = desc.describe(LocalMap(points=points))
    assert not empty.vector.any() and not empty.key.any()
    full = desc.describe(LocalMap(points=cloud))
    assert np.isfinite(desc.distance(empty, full)[0]) and desc.distance(empty, full)[0] > 0


@pytest.mark.parametrize("name,params", [
    ("m2dp", {"num_rings": 0}), ("m2dp", {"num_azimuths": 0}), ("m2dp", {"num_sectors": -1}),
    ("m2dp", {"min_points": 0}), ("fast-histogram", {"num_bins": 0}), ("fast-histogram", {"max_range": -1.0}),
    ("fast-histogram", {"max_range": float("nan")}),
])
def test_bad_params_raise(name, params):
    with pytest.raises(ConfigError):
        get_descriptor(name, **params)


@pytest.mark.parametrize("name", NAMES)
def test_config_section_matches_defaults(cloud, name):
    config = LoopClosureConfig(descriptor=name)
    section = getattr(config, name.replace("-", "_")).model_dump()
    from_config = get_descriptor(name, **section).describe(LocalMap(points=cloud))
    default = get_descriptor(name).describe(LocalMap(points=cloud))
    assert np.array_equal(from_config.vector, default.vector)
    assert LoopClosureConfig().descriptor == "pse-match-sc"  # the baselines alone are opt-in
