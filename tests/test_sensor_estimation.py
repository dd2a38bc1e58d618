"""The geometric segmenter's sensor: mount height and field of view from the config or the clouds.

The scene: flat ground h m below the sensor, a facade, a side wall, a long low hedge and two poles,
seen by a forward-looking sensor with a circular 70 degree view (a Livox Avia, held low and
pitched down) or by a spinning one: ray-cast here, so every point's surface is known.
"""
import numpy as np
import pytest

from loopclosure.semantics import GROUND, OBJECT, STRUCTURE
from loopclosure.semantics.geometric import GeometricSegmenter
from loopclosure.semantics.sensor import (REFERENCE_FOV_DEG, REFERENCE_HEIGHT_M, SensorModel, elevation_band,
                                          fit_ground_plane, levelling_rotation)

HEDGE = 3  # the scene's own label for the hedge: OBJECT, though long and reaching the ground


def _rays_cone(n: int, half_angle_deg: float, rng) -> np.ndarray:
    """(n,3) unit directions uniform in a cone about +x (a non-repetitive pattern's footprint)."""
    cos_max = np.cos(np.radians(half_angle_deg))
    c = rng.uniform(cos_max, 1.0, n)
    a = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - c * c)
    return np.column_stack([c, s * np.cos(a), s * np.sin(a)])


def _rays_spinning(beams: int, low_deg: float, high_deg: float, columns: int = 1024) -> np.ndarray:
    el = np.radians(np.linspace(low_deg, high_deg, beams))[:, None]
    az = np.linspace(-np.pi, np.pi, columns, endpoint=False)[None]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.repeat(np.sin(el), columns, 1)], -1)
    return d.reshape(-1, 3)


def scene(rays: np.ndarray, height: float, pitch_deg: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points (N,3) in the sensor frame, labels (N,): GROUND, STRUCTURE, OBJECT or HEDGE) of the rays
    (sensor frame) from a sensor `height` m above flat ground, pitched down by pitch_deg."""
    p = np.radians(pitch_deg)  # sensor frame -> level frame: a turn about y that points +x down
    turn = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    d = rays @ turn.T
    t = np.full(len(d), np.inf)
    lab = np.zeros(len(d), np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        def plane(axis, value, lo, hi, top, label):  # a vertical rectangle: axis = value, the other in lo..hi
            tt = value / d[:, axis]
            hit = (tt > 0) & (np.abs(d[:, 1 - axis] * tt - (lo + hi) / 2) <= (hi - lo) / 2)
            z = d[:, 2] * tt
            hit &= (z >= -height) & (z <= top - height)
            better = hit & (tt < t)
            t[better], lab[better] = tt[better], label

        tg = -height / d[:, 2]
        g = (d[:, 2] < 0) & (tg < 40)
        t[g], lab[g] = tg[g], GROUND
        plane(0, 14.0, -10.0, 10.0, 8.0, STRUCTURE)  # facade ahead, 8 m
        plane(1, 7.0, 2.0, 14.0, 6.0, STRUCTURE)  # side wall on the left
        plane(1, -4.5, 3.0, 10.0, 1.5, HEDGE)  # a 7 m long, 1.5 m high hedge on the right
        for cx, cy in ((6.0, 3.0), (9.0, -2.5)):  # poles, 0.15 m radius, 4.5 m
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = -2 * (d[:, 0] * cx + d[:, 1] * cy)
            c = cx * cx + cy * cy - 0.15**2
            tt = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
            z = d[:, 2] * tt
            hit = (tt > 0) & (z >= -height) & (z <= 4.5 - height) & (tt < t)
            t[hit], lab[hit] = tt[hit], OBJECT
    keep = np.isfinite(t)
    rng = np.random.default_rng(seed)
    r = t[keep] + 0.01 * rng.standard_normal(np.count_nonzero(keep))
    return (rays[keep] * r[:, None]).astype(np.float32), lab[keep]


@pytest.fixture(scope="module")
def livox() -> tuple[np.ndarray, np.ndarray]:
    """A Livox-like sensor 1.1 m above the ground, pitched down 12 degrees: 40k points."""
    return scene(_rays_cone(60_000, 35.0, np.random.default_rng(1)), height=1.1, pitch_deg=12.0)


def test_ground_plane_and_field_of_view_of_a_low_tilted_narrow_sensor(livox):
    points, lab = livox
    plane = fit_ground_plane(points)
    assert plane is not None
    assert abs(plane.height - 1.1) < 0.1
    assert abs(plane.tilt_deg - 12.0) < 1.0
    level = points @ levelling_rotation(plane.normal).T
    assert np.median(level[lab == GROUND, 2]) == pytest.approx(-1.1, abs=0.05)
    low, high = elevation_band(points)  # in the sensor's own frame: the cone's top edge; its
    assert abs(high - 35.0) < 2.0 and low < -15.0  # bottom edge sees the ground nearer than 2 m: left out


def test_segmenter_estimates_the_sensor_and_finds_the_ground(livox):
    points, lab = livox
    seg = GeometricSegmenter(porous_share=None)  # the wall rules alone: the estimates must get the hedge
    pred = seg.segment(points)
    assert abs(seg.state.height_m - 1.1) < 0.1 and seg.state.height_estimated
    assert seg.state.fov_deg[1] == pytest.approx(35.0, abs=2.0) and seg.state.fov_estimated
    assert np.mean(pred[lab == GROUND] == GROUND) > 0.95
    assert np.mean(pred[lab != GROUND] == GROUND) < 0.1
    high = points @ levelling_rotation(seg.state.plane.normal).T[:, 2] > -1.1 + 0.5
    assert np.mean(pred[(lab == STRUCTURE) & high] == STRUCTURE) > 0.8
    # the hedge seen from 1.1 m reaches high in a 2-degree view (it would be a wall) but not in a 35-degree one
    assert np.mean(pred[(lab == HEDGE) & high] == OBJECT) > 0.8


def test_fixed_reference_constants_get_the_narrow_sensor_wrong(livox):
    """The reference values (1.73 m, +2 degrees, no levelling) on the same scene: the test above
    needs the estimates (for the wall rules; the porosity test, off here, would catch the hedge
    the beams pass through whatever the sensor values)."""
    points, lab = livox
    seg = GeometricSegmenter(sensor_height_m=REFERENCE_HEIGHT_M, vertical_fov_deg=REFERENCE_FOV_DEG,
                             level_tilt_deg=None, porous_share=None)
    pred = seg.segment(points)
    high = points @ levelling_rotation(fit_ground_plane(points).normal).T[:, 2] > -1.1 + 0.5
    assert np.mean(pred[(lab == HEDGE) & high] == OBJECT) < 0.5


def test_spinning_sensor_at_another_height():
    """A 32-beam +10/-30 degree sensor (HDL-32E) 2.4 m up, level: height and top of the view."""
    points, lab = scene(_rays_spinning(32, -30.0, 10.0), height=2.4)
    seg = GeometricSegmenter()
    pred = seg.segment(points)
    assert abs(seg.state.height_m - 2.4) < 0.1
    assert seg.state.fov_deg[1] == pytest.approx(10.0, abs=1.0)
    assert np.mean(pred[lab == GROUND] == GROUND) > 0.95


def test_config_values_override_the_estimates(livox):
    points, _ = livox
    seg = GeometricSegmenter(sensor_height_m=1.5, vertical_fov_deg=(-20.0, 20.0))
    seg.segment(points)
    assert seg.state.height_m == 1.5 and seg.state.fov_deg == (-20.0, 20.0)
    assert not seg.state.height_estimated and not seg.state.fov_estimated
    with pytest.raises(ValueError):
        GeometricSegmenter(vertical_fov_deg=(10.0, -10.0))


def test_config_fields_reach_the_segmenter():
    from slam.config import LoopClosureConfig, PseMatchConfig
    from slam.errors import ConfigError
    from slam.loop_closer import descriptor_params
    from loopclosure.descriptors.pse_match import PSEMatch

    config = LoopClosureConfig(descriptor="pse-match", pse_match=PseMatchConfig(sensor_height_m=1.2, vertical_fov_deg=[-35, 35],
                                                        level_tilt_deg=None))
    desc = PSEMatch(**descriptor_params(config))
    seg = desc._segmenter("geometric")
    assert seg.sensor.height_m == 1.2 and seg.sensor.fov_deg == (-35.0, 35.0) and seg.level_tilt_deg is None
    assert PseMatchConfig().sensor_height_m is None and PseMatchConfig().vertical_fov_deg is None
    with pytest.raises(ConfigError, match="vertical_fov_deg"):
        PSEMatch(vertical_fov_deg=(5.0, -5.0))


def _ground_disc(height: float, rng) -> np.ndarray:
    xy = rng.uniform(-14, 14, (4000, 2))
    return np.column_stack([xy, -height + 0.01 * rng.standard_normal(len(xy))])


def test_running_estimate_is_a_median_and_keeps_the_reference_near_it():
    rng = np.random.default_rng(3)
    model = SensorModel()
    assert model.height_m == REFERENCE_HEIGHT_M  # nothing seen yet
    for h in (1.2, 1.25, 0.4, 1.22):  # one cloud's floor is a table top
        model.update(_ground_disc(h, rng))
    assert model.height_estimate == pytest.approx(1.21, abs=0.03)
    near = SensorModel()
    for h in (1.66, 1.70, 1.78):
        state = near.update(_ground_disc(h, rng))
    assert near.height_estimate == pytest.approx(1.70, abs=0.03)
    assert state.height_m == REFERENCE_HEIGHT_M and not state.height_estimated  # the weights' reference, exactly
