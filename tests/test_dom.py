"""The dynamic occupancy map: log-odds updates, free space, motion update, recentring, export."""
from __future__ import annotations

import numpy as np
import pytest

from loopclosure.semantics.attributes import DYNAMIC, GROUND, STRUCTURE, attributes_from_labels, labels_from_attributes
from slam.config import DomConfig, LocalMapConfig, load_config
from slam.local_maps.dom import DynamicOccupancyMap, RangeImage, retain_factor
from slam.local_maps.builders import AccumulatedLocalMap, DomLocalMap, get_local_map

STILL = dict(max_retain=1.0, prune_log_odds=0.0)  # no forgetting: log-odds add up exactly


def dom_map(**values) -> DynamicOccupancyMap:
    """The map with DomConfig's values (it has no defaults of its own), these ones changed."""
    return DynamicOccupancyMap(**{**DomConfig().model_dump(), **values})


def leaf_points(centre, n=10, spread=0.05, seed=0):
    return np.asarray(centre) + spread * np.random.default_rng(seed).uniform(-1, 1, (n, 3))


# ------------------------------------------------------------------ street scene (ray-cast)
def street_scene(car_y: float | None):
    """Ground, a wall 20 m ahead and, unless car_y is None, a car 10 m ahead at lateral car_y."""
    from slam.simulation.mesh import BUILDING, CAR, ROAD, MeshBuilder
    from slam.simulation.sensor import LabelledScene

    b = MeshBuilder()
    b.add("box", (0.0, 0.0, -1.83), (80.0, 80.0, 0.1), ROAD)
    b.add("box", (20.0, 0.0, -1.73), (0.5, 40.0, 6.0), BUILDING)
    if car_y is not None:
        b.add("box", (10.0, car_y, -1.73), (4.5, 1.8, 1.5), CAR, np.pi / 2, 1)
    return LabelledScene([b.build()])


def cast(scene, rng):
    """A 32-beam, 720-column scan from the origin (sensor frame = world frame)."""
    from slam.simulation import SimParams
    from slam.simulation.sensor import Lidar

    p = SimParams(num_beams=32, azimuth_steps=720, motion_distortion=False, dropout=0.0, fov_up_deg=2.0,
                  fov_split_deg=-8.0, fov_down_deg=-20.0)
    s = Lidar(p).scan(scene, lambda t: np.repeat(np.eye(4)[None], len(t), axis=0), 0.0, rng)
    return s.points.astype(np.float64), s.labels


def in_car_corridor(points, ys=(-6.0, 6.0)):
    """Points where the car was: x 9..11, y in ys, from 0.4 m above the road up to its roof. Lower
    leaves share their rays with the road at grazing incidence (a beam through them lands on the
    road 1-2 m behind), within the free-space margin, so they are left to decay."""
    return ((points[:, 0] > 8.8) & (points[:, 0] < 11.2) & (points[:, 1] > ys[0]) & (points[:, 1] < ys[1])
            & (points[:, 2] > -1.33) & (points[:, 2] < -0.2))


def test_a_car_driving_through_vanishes_once_its_space_is_seen_free():
    rng = np.random.default_rng(0)
    dom = dom_map(leaf_size=0.3, max_points=None)
    acc = AccumulatedLocalMap(window_m=100.0, max_scans=100, voxel_size=0.3, max_range=60.0)
    car_track = np.linspace(-6.0, 6.0, 13)  # the car crosses the street, 1 m per scan
    for y in car_track:
        points, labels = cast(street_scene(y), rng)
        dom.update(np.eye(4), points, attributes_from_labels(labels), sigma=0.2)
        acc.add_scan(np.eye(4), points, labels)
    seen = dom.export(np.eye(4))
    assert np.count_nonzero(in_car_corridor(seen.points, (-6, 3.5))) > 20  # the car was mapped while there
    for _ in range(10):  # the car has gone: the street behind it is seen through its old place
        points, labels = cast(street_scene(None), rng)
        dom.update(np.eye(4), points, attributes_from_labels(labels), sigma=0.2)
        acc.add_scan(np.eye(4), points, labels)
    out = dom.export(np.eye(4))
    accumulated = acc.build(np.eye(4), acc.travelled)
    assert np.count_nonzero(in_car_corridor(accumulated.points)) > 100  # plain accumulation keeps the trail
    assert np.count_nonzero(in_car_corridor(out.points)) == 0
    # car votes survive only in the road-level leaves under its bumper
    assert not np.any((out.attributes == DYNAMIC) & (out.points[:, 2] > -1.33))
    # the static street stays: wall face and road in front of it
    wall = (out.points[:, 0] > 19.0) & (out.points[:, 0] < 20.5) & (np.abs(out.points[:, 1]) < 5)
    road = (out.points[:, 2] < -1.6) & (out.points[:, 0] > 5) & (out.points[:, 0] < 15)
    assert np.count_nonzero(wall) > 100 and np.count_nonzero(road) > 100
    assert np.mean(out.attributes[wall] == STRUCTURE) > 0.9 and np.mean(out.attributes[road] == GROUND) > 0.9


def test_larger_motion_uncertainty_lowers_every_leafs_confidence():
    rng = np.random.default_rng(1)
    scans = [cast(street_scene(-2.0), rng)[0] for _ in range(4)]
    maps = {}
    for sigma in (0.1, 0.8):
        dom = dom_map(leaf_size=0.3, max_points=None, prune_log_odds=0.0)
        for p in scans + [np.zeros((0, 3))]:  # the last step: a motion update and no returns
            dom.update(np.eye(4), p, sigma=sigma)
        live = dom._alive[: dom._n]
        keys = np.stack([dom._kx, dom._ky, dom._kz], axis=1)[: dom._n][live]
        maps[sigma] = {tuple(k): v for k, v in zip(keys.tolist(), dom.log_odds())}
    calm, shaky = maps[0.1], maps[0.8]
    assert calm.keys() == shaky.keys() and len(calm) > 1000
    assert all(abs(shaky[k]) < abs(calm[k]) for k in calm)  # occupied and free leaves both fade
    assert retain_factor(0.8, 0.97, 1.0) < retain_factor(0.1, 0.97, 1.0) < 0.97


# ------------------------------------------------------------------ unit behaviour
def test_one_hit_per_leaf_per_scan_and_the_clamp():
    dom = dom_map(leaf_size=0.5, max_points=None, **STILL)
    pts = leaf_points([5.25, 0.25, 0.25], n=50)
    dom.update(np.eye(4), pts)
    assert dom.num_leaves == 1 and dom.log_odds()[0] == pytest.approx(0.85)
    for _ in range(10):
        dom.update(np.eye(4), pts)
    assert dom.log_odds()[0] == pytest.approx(3.5)  # clamp_max
    out = dom.export(np.eye(4))
    assert len(out.points) == 1 and out.attributes is None
    assert np.allclose(out.points[0], pts.mean(axis=0), atol=0.05)  # the mean of its points, not the leaf corner
    assert out.probability[0] == pytest.approx(1 / (1 + np.exp(-3.5)), rel=1e-5)


def test_a_leaf_seen_through_loses_log_odds_per_scan():
    dom = dom_map(leaf_size=0.3, max_points=None, image_rows=8, image_cols=64,
                  free_margin_m=0.3, free_margin_fraction=0.0, **STILL)
    near = leaf_points([5.25, 0.15, 0.15], n=20, spread=0.02)
    dom.update(np.eye(4), near)
    far = near * 3.0  # a wall behind it along the same rays (15.75, 0.45, 0.45): mid-leaf again
    for k in range(1, 4):
        dom.update(np.eye(4), far)
        near, wall = sorted(dom.log_odds())  # one leaf each
        assert near == pytest.approx(0.85 - 0.4 * k) and wall == pytest.approx(0.85 * k)
    assert len(dom.export(np.eye(4)).points) == 1  # only the wall is left occupied


def test_no_return_means_unknown_not_free():
    dom = dom_map(leaf_size=0.3, max_points=None, image_rows=8, image_cols=64, **STILL)
    dom.update(np.eye(4), leaf_points([5.25, 0.15, 0.15], n=20, spread=0.02))
    behind = leaf_points([-8.25, 0.15, 0.15], n=20, spread=0.02)  # returns only in the opposite direction
    dom.update(np.eye(4), behind)
    assert sorted(dom.log_odds()) == pytest.approx([0.85, 0.85])


def test_the_map_follows_the_robot_and_drops_what_leaves_the_extent():
    dom = dom_map(leaf_size=0.5, extent_m=20.0, max_points=None, **STILL)
    dom.update(np.eye(4), leaf_points([3.25, 0.25, 0.25]))
    T = np.eye(4)
    T[0, 3] = 30.0  # the first leaf is now 27 m behind
    dom.update(T, leaf_points([3.25, 0.25, 0.25], seed=2))
    out = dom.export(np.eye(4))
    assert len(out.points) == 1 and out.points[0, 0] == pytest.approx(33.25, abs=0.1)
    for k in range(1, 80):  # drive on far beyond the index size: the ring buffer wraps many times
        T[0, 3] = 30.0 + 3.0 * k
        dom.update(T, leaf_points([3.25, 0.25, 0.25], seed=k))
    xs = np.sort(dom.export(np.eye(4)).points[:, 0])
    assert xs.min() > T[0, 3] - 20.0 and xs.max() == pytest.approx(T[0, 3] + 3.25, abs=0.1)
    assert dom.num_leaves == len(xs) <= 14


def test_decayed_leaves_leave_the_export_then_the_store():
    dom = dom_map(leaf_size=0.5, max_points=None, max_retain=0.8, sigma_ref_m=1.0, occupancy_threshold=0.6)
    dom.update(np.eye(4), leaf_points([4.25, 0.25, 0.25]))
    assert len(dom.export(np.eye(4)).points) == 1
    for _ in range(4):
        dom.update(np.eye(4), leaf_points([4.25, 3.25, 0.25], seed=5))  # elsewhere; 0.85 * 0.8^4 < logit(0.6)
    assert [p[1] for p in dom.export(np.eye(4)).points] == pytest.approx([3.25], abs=0.1)
    for _ in range(20):
        dom.update(np.eye(4), leaf_points([4.25, 3.25, 0.25], seed=5))
    assert dom.num_leaves == 1


def test_majority_vote_of_attributes():
    dom = dom_map(leaf_size=0.5, max_points=None, **STILL)
    pts = leaf_points([6.2, 0.2, 0.2], n=4)
    for attr in (STRUCTURE, STRUCTURE, GROUND):
        dom.update(np.eye(4), pts, np.full(len(pts), attr, np.uint8))
    assert dom.export(np.eye(4)).attributes.tolist() == [STRUCTURE]
    assert attributes_from_labels(labels_from_attributes(np.arange(5, dtype=np.uint8))).tolist() == [0, 1, 2, 3, 4]


def test_range_image_keeps_the_nearest_return_per_pixel():
    pts = np.array([[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 7.0, 1.0], [0.0, 7.0, -1.0]])
    img = RangeImage(pts, rows=4, cols=16)
    r, nearest = img.nearest(np.array([2.0, 0.0]), np.array([0.0, -3.0]), np.array([0.0, 0.0]))
    assert r.tolist() == pytest.approx([2.0, 3.0]) and nearest[0] == pytest.approx(5.0) and np.isinf(nearest[1])


def test_export_is_in_the_requested_frame_and_cropped():
    dom = dom_map(leaf_size=0.3, max_points=None, **STILL)
    dom.update(np.eye(4), np.array([[5.0, 0.0, 0.0], [40.0, 0.0, 0.0]]) + 0.1)
    T = np.eye(4)
    T[:3, 3] = [5.0, 0.0, 0.0]
    out = dom.export(T, max_range=10.0)
    assert out.points.shape == (1, 3) and out.points[0] == pytest.approx([0.1, 0.1, 0.1])


# ------------------------------------------------------------------ config and builders
def test_local_map_kinds_from_config():
    assert isinstance(get_local_map(LocalMapConfig(kind="dom")), DomLocalMap)
    assert isinstance(get_local_map(LocalMapConfig(kind="accumulate")), AccumulatedLocalMap)
    cfg = load_config(local_map={"kind": "dom", "dom": {"leaf_size": 0.4, "max_retain": 0.9}})
    builder = get_local_map(cfg.local_map)
    assert builder.map.leaf == 0.4 and builder.map.max_retain == 0.9
    with pytest.raises(Exception, match="occupancy_threshold"):
        load_config(local_map={"dom": {"occupancy_threshold": 0.4}})


def test_dom_builder_gives_keyframe_maps_with_labels_back():
    rng = np.random.default_rng(3)
    builder = DomLocalMap(LocalMapConfig(kind="dom", window_m=2.0))
    points, labels = cast(street_scene(-2.0), rng)
    for k in range(4):
        T = np.eye(4)
        T[0, 3] = 0.5 * k
        builder.add_scan(T, points - T[:3, 3], labels, sigma=0.3)  # a static street seen while moving
    assert builder.ready(0.0) and not builder.ready(1.0)
    m = builder.build(np.eye(4), 0.0)
    assert len(m.points) > 1000 and m.labels is not None
    attrs = attributes_from_labels(m.labels)
    assert set(np.unique(attrs)) <= {GROUND, STRUCTURE, DYNAMIC}
    assert np.mean(attrs == DYNAMIC) > 0.01  # the parked car is still there: it never moved


def test_an_accumulated_map_carries_its_keyframes_own_scan_as_its_view():
    """The view the segmenter's porosity test needs: the scan taken at the keyframe, in its frame,
    not the merged window; a DOM map has none (an empty segmenter view: no test)."""
    rng = np.random.default_rng(4)
    builder = AccumulatedLocalMap(window_m=2.0, max_scans=10, voxel_size=0.3, max_range=60.0)
    scans = []
    for k in range(5):
        T = np.eye(4)
        T[0, 3] = 0.5 * k
        scans.append(rng.uniform(-20, 20, (3000, 3)).astype(np.float32))
        builder.add_scan(T, scans[-1], None)
    T_kf = np.eye(4)
    T_kf[0, 3] = 1.0  # the third scan, at 1 m of travel
    m = builder.build(T_kf, 1.0)
    assert len(m.points) > len(m.view)
    kept = scans[2][(scans[2] ** 2).sum(1) < 60.0**2]
    own = {tuple(p) for p in np.round(m.view, 3)}
    assert own <= {tuple(p) for p in np.round(kept, 3)} and len(own) > 0.5 * len(kept)
    dom = DomLocalMap(LocalMapConfig(kind="dom", window_m=2.0))
    points, labels = cast(street_scene(None), rng)
    for k in range(4):
        T = np.eye(4)
        T[0, 3] = 0.5 * k
        dom.add_scan(T, points - T[:3, 3], labels, sigma=0.3)
    d = dom.build(np.eye(4), 0.0)
    assert d.view is None and d.segmenter_view().shape == (0, 3)
