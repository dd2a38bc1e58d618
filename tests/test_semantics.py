"""Semantic attributes: the SemanticKITTI table, the three segmenters and the range-image projection."""
from pathlib import Path

import numpy as np
import pytest

from loopclosure.semantics import (DYNAMIC, GROUND, OBJECT, STRUCTURE, UNKNOWN, attributes_from_labels,
                                   available_segmenters, get_segmenter)
from slam.errors import ConfigError, DataError
from slam.simulation import SimParams, simulate

NO_VIEW = np.zeros((0, 3), np.float32)  # a cloud that is not one sweep, with no keyframe scan for it

# One town block with every parking slot taken, so that parked cars stand beside the road.
SCENE = SimParams(blocks_x=1, blocks_y=1, margin_trees=10, car_occupancy=1.0, parking_side_probability=1.0,
                  car_persistent_fraction=1.0)


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> tuple[np.ndarray, np.ndarray]:
    """A full-resolution synthetic scan (points (N,3) sensor frame, SemanticKITTI labels (N,))."""
    from slam.training.labelled import LabelledSequence

    seq = LabelledSequence(simulate(tmp_path_factory.mktemp("sim"), seed=7, num_scans=2, params=SCENE))
    cloud = seq.scan(1)
    return cloud.points, cloud.labels


def iou(truth: np.ndarray, pred: np.ndarray, attribute: int) -> float:
    return np.count_nonzero((truth == attribute) & (pred == attribute)) / np.count_nonzero(
        (truth == attribute) | (pred == attribute))


def test_semantickitti_ids_map_to_attributes():
    ids = np.array([40, 44, 48, 49, 60, 72, 50, 52, 51, 70, 71, 80, 81, 99, 10, 18, 30, 252, 254, 259, 0, 1, 258 + 2,
                    999, 65535])
    expected = [GROUND] * 6 + [STRUCTURE] * 2 + [OBJECT] * 6 + [DYNAMIC] * 6 + [UNKNOWN] * 5
    assert attributes_from_labels(ids).tolist() == expected
    # the instance id in the upper 16 bits does not change the class
    words = (np.array([10, 40, 252], dtype=np.uint32) | (np.uint32(7) << 16))
    assert attributes_from_labels(words).tolist() == [DYNAMIC, GROUND, DYNAMIC]
    assert attributes_from_labels(np.zeros(0, np.uint32)).dtype == np.uint8


def test_labels_segmenter_needs_matching_labels():
    seg = get_segmenter("labels")
    points = np.zeros((3, 3))
    with pytest.raises(ConfigError, match="labels"):
        seg.segment(points)
    with pytest.raises(ValueError):
        seg.segment(points, np.array([40, 50]))
    assert seg.segment(points, np.array([40, 50, 10])).tolist() == [GROUND, STRUCTURE, DYNAMIC]


def test_registry_lists_the_three_sources_and_rejects_others():
    assert {"labels", "geometric", "learned"} <= set(available_segmenters())
    with pytest.raises(ConfigError, match="geometric"):
        get_segmenter("squeezeseg")


def test_geometric_segmenter_finds_ground_and_parked_cars(scan):
    points, labels = scan
    truth, pred = attributes_from_labels(labels), get_segmenter("geometric").segment(points)
    assert pred.shape == truth.shape and pred.dtype == np.uint8
    assert iou(truth, pred, GROUND) > 0.9
    # the car with the most points is found as a car, and what is called a car mostly is one
    cars = labels >> 16
    biggest = np.bincount(cars[truth == DYNAMIC]).argmax()
    assert np.mean(pred[cars == biggest] == DYNAMIC) > 0.8
    assert np.mean(truth[pred == DYNAMIC] == DYNAMIC) > 0.8
    assert iou(truth, pred, STRUCTURE) > 0.5


def test_geometric_segmenter_estimates_the_reference_sensor_and_keeps_its_output(scan):
    """On the simulator's 64-beam sensor (1.73 m, +2 degrees) the estimates land near the reference
    values, which are then used exactly: the output is the one the PSE-Match weights were trained on."""
    from loopclosure.semantics.geometric import GeometricSegmenter

    points, _ = scan
    estimating = GeometricSegmenter()
    fixed = GeometricSegmenter(sensor_height_m=1.73, vertical_fov_deg=(-24.8, 2.0), level_tilt_deg=None)
    assert np.array_equal(estimating.segment(points), fixed.segment(points))
    assert abs(estimating.sensor.height_estimate - 1.73) < 0.1
    assert abs(estimating.sensor.fov_estimate[1] - 2.0) < 0.5 and abs(estimating.sensor.fov_estimate[0] + 24.8) < 1.0
    assert estimating.state.height_m == 1.73 and estimating.state.fov_deg == (-24.8, 2.0)


def test_geometric_segmenter_on_a_local_map_without_a_sensor_pattern():
    """A cloud without scan rings (as a voxelised local map): flat ground, a wall, a pole, a car box."""
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-40, 40, (60_000, 2)), -1.73 + 0.01 * rng.standard_normal(60_000)])
    wall = np.column_stack([np.full(6000, 15.0), rng.uniform(-10, 10, 6000), rng.uniform(-1.73, 6.0, 6000)])
    a = rng.uniform(0, 2 * np.pi, 800)
    pole = np.column_stack([-6 + 0.1 * np.cos(a), 5 + 0.1 * np.sin(a), rng.uniform(-1.73, 5.0, 800)])
    u = rng.uniform(-0.5, 0.5, (4000, 3))  # a 4.5 x 1.8 x 1.3 m box 0.25 m above the ground
    face = rng.integers(3, size=4000)
    u[np.arange(4000), face] = np.sign(u[np.arange(4000), face]) * 0.5
    car = u * [4.5, 1.8, 1.3] + [8.0, -5.0, -1.73 + 0.25 + 0.65]
    points = np.vstack([ground, wall, pole, car])
    truth = np.repeat([GROUND, STRUCTURE, OBJECT, DYNAMIC], [len(ground), len(wall), len(pole), len(car)])
    pred = get_segmenter("geometric").segment(points, view=NO_VIEW)  # not one sweep: the ground shows through walls
    assert iou(truth, pred, GROUND) > 0.95
    assert np.mean(pred[truth == DYNAMIC] == DYNAMIC) > 0.8
    assert np.mean(pred[(truth == STRUCTURE) & (points[:, 2] > -1.4)] == STRUCTURE) > 0.9
    assert np.mean(pred[(truth == OBJECT) & (points[:, 2] > -1.4)] == OBJECT) > 0.9


def test_geometric_segmenter_tells_a_hedge_from_a_facade():
    """A facade (a vertical plane) and a hedge (points filling a 2 m deep box) of the same length
    and height: both pass the wall rules, only the facade is flat, so only it stays STRUCTURE."""
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-30, 30, (40_000, 2)), -1.73 + 0.01 * rng.standard_normal(40_000)])
    facade = np.column_stack([np.full(8000, 12.0), rng.uniform(-12, -2, 8000), rng.uniform(-1.73, 3.0, 8000)])
    hedge = np.column_stack([rng.uniform(11.0, 13.0, 8000), rng.uniform(2, 12, 8000), rng.uniform(-1.73, 3.0, 8000)])
    points = np.vstack([ground, facade, hedge])
    is_facade = np.repeat([False, True, False], [len(ground), len(facade), len(hedge)])
    is_hedge = np.repeat([False, False, True], [len(ground), len(facade), len(hedge)])
    up = points[:, 2] > -1.4
    flat_test = get_segmenter("geometric", wall_normal_z=0.3).segment(points, view=NO_VIEW)
    assert np.mean(flat_test[is_facade & up] == STRUCTURE) > 0.9
    assert np.mean(flat_test[is_hedge & up] == OBJECT) > 0.9
    rules_only = get_segmenter("geometric").segment(points, view=NO_VIEW)  # the default: without the test
    assert np.mean(rules_only[is_hedge & up] == STRUCTURE) > 0.9


def test_rough_ground_test_takes_low_bushes_out_of_the_ground():
    """Low bushes (points scattered up to 0.3 m over a 4 x 4 m patch), which Patchwork++ takes for
    ground, and a kerb (a 0.12 m step) on a flat road: with the rough-ground test (the default)
    the bushes leave the ground, the road and the kerb stay; without it the bushes are ground."""
    rng = np.random.default_rng(3)
    road = np.column_stack([rng.uniform(-30, 30, (60_000, 2)), -1.73 + 0.01 * rng.standard_normal(60_000)])
    kerb = road[:, 1] > 6.0
    road[kerb, 2] += 0.12
    bush = np.column_stack([rng.uniform(10, 14, 3000), rng.uniform(-14, -10, 3000), -1.73 + rng.uniform(0, 0.3, 3000)])
    road = road[~((road[:, 0] > 10) & (road[:, 0] < 14) & (road[:, 1] > -14) & (road[:, 1] < -10))]  # under it
    points = np.vstack([road, bush]).astype(np.float32)
    is_bush = np.arange(len(points)) >= len(road)
    tested = get_segmenter("geometric").segment(points, view=NO_VIEW)
    assert np.mean(tested[is_bush] != GROUND) > 0.8
    assert np.mean(tested[~is_bush] == GROUND) > 0.98
    off = get_segmenter("geometric", ground_roughness=None).segment(points, view=NO_VIEW)
    assert np.mean(off[is_bush] == GROUND) > 0.5


def _sweep_through_a_fence(beams: int, fov: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sweep of `beams` x 1024 from 1.73 m up: ground, a 4.5 m fence (a hedge, a screen) at
    x = 10 that every other beam passes through (to a wall 15 m behind it), a solid 6 m facade at
    x = -12. (points, is_fence, is_facade)."""
    el = np.radians(np.linspace(*fov, beams))[:, None]
    az = np.radians(np.linspace(-180, 180, 1024, endpoint=False))[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1).reshape(-1, 3)
    passes = np.repeat(np.arange(beams) % 2 == 1, 1024)
    best = np.full(len(d), np.inf)
    kind = np.zeros(len(d), int)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 2] < 0, -1.73 / d[:, 2], np.inf)  # ground
        best = np.minimum(best, t)
        for k, (x, y0, y1, top) in enumerate([(10.0, 2.0, 12.0, 2.77), (-12.0, -10.0, 10.0, 4.27),
                                              (25.0, -20.0, 20.0, 4.27)], start=1):
            t = x / d[:, 0]
            p = t[:, None] * d
            hit = (t > 0) & (p[:, 1] >= y0) & (p[:, 1] <= y1) & (p[:, 2] <= top) & (p[:, 2] > -1.73)
            if k == 1:
                hit &= ~passes
            closer = hit & (t < best)
            best[closer], kind[closer] = t[closer], k
    keep = best < 60
    return best[keep, None] * d[keep], (kind == 1)[keep], (kind == 2)[keep]


@pytest.mark.parametrize("beams, fov", [(64, (-24.8, 2.0)), (32, (-30.67, 10.67))])  # HDL-64E, HDL-32E
def test_porosity_tells_a_fence_the_beams_pass_from_a_facade_that_stops_them(beams, fov):
    """A fence that half the beams pass through and a solid facade, both long and high: by their
    rules both are walls; as one sweep (its own view, the default) only the facade stays
    STRUCTURE (the beams looked at above and below follow the sensor's beam spacing); with an
    empty view (a map with no keyframe scan) there is no porosity test."""
    from loopclosure.semantics.geometric import porosity

    points, is_fence, is_facade = _sweep_through_a_fence(beams, fov)
    share = porosity(points, points)
    assert share[is_fence].mean() > 0.3 and share[is_facade].mean() < 0.01
    up = points[:, 2] > -1.4
    seg = get_segmenter("geometric")
    rules_only = seg.segment(points, view=NO_VIEW)
    assert np.mean(rules_only[is_fence & up] == STRUCTURE) > 0.9
    tested = seg.segment(points)
    assert np.mean(tested[is_fence & up] == OBJECT) > 0.9
    assert np.mean(tested[is_facade & up] == STRUCTURE) > 0.9
    assert np.array_equal(seg.segment(points, view=points.copy()), tested)  # the same sweep, passed as the view
    off = get_segmenter("geometric", porous_share=None).segment(points)
    assert np.array_equal(off, rules_only)


def test_learned_segmenter_ships_small_weights_and_beats_all_ground(scan):
    from loopclosure.semantics.learned import DEFAULT_WEIGHTS

    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 1_000_000
    points, labels = scan
    truth, pred = attributes_from_labels(labels), get_segmenter("learned").segment(points)
    assert pred.shape == truth.shape and pred.dtype == np.uint8
    assert iou(truth, pred, GROUND) > 0.8
    miou = np.mean([iou(truth, pred, a) for a in (GROUND, STRUCTURE, OBJECT, DYNAMIC)])
    all_ground = np.mean([iou(truth, np.zeros_like(truth), a) for a in (GROUND, STRUCTURE, OBJECT, DYNAMIC)])
    assert miou > all_ground + 0.3
    assert iou(truth, pred, DYNAMIC) > 0.5


def test_learned_segmenter_without_usable_weights_says_how_to_train(tmp_path: Path):
    with pytest.raises(DataError, match="train-segmenter"):
        get_segmenter("learned", weights=tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="train-segmenter"):
        get_segmenter("learned", weights=tmp_path / "junk.pt")


def test_range_image_keeps_near_and_far_points_of_a_pixel():
    from loopclosure.semantics.range_image import RangeImageSpec, point_classes, project

    spec = RangeImageSpec()
    points = np.array([[5.0, 0.0, -0.5], [16.0, 0.0, -1.6], [20.0, 0.0, -2.0], [0.0, 8.0, 0.0]])
    ri = project(points, spec)
    assert ri.pixel[0] == ri.pixel[1] == ri.pixel[2] != ri.pixel[3]
    assert ri.layer.tolist() == [0, 1, 1, 0]  # 16 m is nearer the far (20 m) than the near (5 m) point
    near = ri.image[:3].reshape(3, -1)[:, ri.pixel[0]]
    assert near[0] * 30.0 == pytest.approx(np.linalg.norm(points[0]), rel=1e-5) and near[2] == 1.0
    classes = np.zeros((2, spec.height, spec.width), np.uint8)
    classes[1] = 3
    assert point_classes(ri, classes).tolist() == [0, 3, 3, 0]
