"""Scan Context: yaw recovery sign, place discrimination, ring-key invariance."""
from __future__ import annotations

import numpy as np
import pytest

from loopclosure.descriptors import available, get_descriptor
from loopclosure.types import LocalMap
from slam.geometry import inv, make, rot_z, transform_points


def make_scene(seed: int, half_size: float = 50.0) -> np.ndarray:
    """(N,3) world points: ground at z=-1.73, random boxes (buildings) and cylinders (poles)."""
    rng = np.random.default_rng(seed)
    g = np.arange(-half_size, half_size, 1.0)
    gx, gy = np.meshgrid(g, g)
    parts = [np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.73)])]
    for _ in range(25):
        c = rng.uniform(-half_size, half_size, 2)
        size = rng.uniform([2, 2, 2], [10, 10, 12])
        n = int(40 * size[:2].sum() * size[2] / 10)
        u = rng.uniform(-0.5, 0.5, (n, 3)) * size
        side = rng.integers(0, 4, n)  # snap one coordinate to a wall
        u[side == 0, 0] = -size[0] / 2
        u[side == 1, 0] = size[0] / 2
        u[side == 2, 1] = -size[1] / 2
        u[side == 3, 1] = size[1] / 2
        parts.append(np.column_stack([u[:, 0] + c[0], u[:, 1] + c[1], u[:, 2] + size[2] / 2 - 1.73]))
    for _ in range(20):
        c, r, h = rng.uniform(-half_size, half_size, 2), rng.uniform(0.2, 0.5), rng.uniform(3, 7)
        a, z = rng.uniform(0, 2 * np.pi, 200), rng.uniform(-1.73, h - 1.73, 200)
        parts.append(np.column_stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a), z]))
    return np.concatenate(parts)


def local_map(world: np.ndarray, T_world_sensor: np.ndarray, radius: float = 50.0) -> LocalMap:
    """The scene seen from a sensor pose: points within `radius` m, in the sensor frame."""
    pts = transform_points(inv(T_world_sensor), world)
    return LocalMap(points=pts[np.hypot(pts[:, 0], pts[:, 1]) < radius])


@pytest.fixture(scope="module")
def scene() -> np.ndarray:
    return make_scene(0)


@pytest.fixture(scope="module")
def sc():
    return get_descriptor("scan-context", max_range=50.0)


def test_registered():
    assert "scan-context" in available()


@pytest.mark.parametrize("yaw_deg", [0.0, 25.0, -40.0, 90.0, -120.0, 177.0, 180.0, -178.0])
def test_yaw_recovered_with_sign(scene, sc, yaw_deg):
    yaw = np.radians(yaw_deg)
    match = sc.describe(local_map(scene, np.eye(4)))
    query = sc.describe(local_map(scene, make(rot_z(yaw))))
    dist, est = sc.distance(query, match)
    err = np.angle(np.exp(1j * (est - yaw)))
    assert abs(err) <= sc.sector_width + 1e-9, (yaw_deg, np.degrees(est))
    assert dist < 0.25  # half-sector offsets blur the cells; a different place is > 0.5
    # swapping the roles gives the opposite heading
    _, back = sc.distance(match, query)
    assert abs(np.angle(np.exp(1j * (back + yaw)))) <= sc.sector_width + 1e-9


def test_same_place_nearer_than_other_place(scene, sc):
    match = sc.describe(local_map(scene, np.eye(4)))
    revisit = sc.describe(local_map(scene, make(rot_z(2.0), [0.7, -0.5, 0.0])))
    d_same, yaw = sc.distance(revisit, match)
    assert abs(yaw - 2.0) <= sc.sector_width
    v_same = np.linalg.norm(revisit.vector - match.vector)
    for seed in (1, 2, 3):
        elsewhere = sc.describe(local_map(make_scene(seed), np.eye(4)))
        d_other, _ = sc.distance(elsewhere, match)
        assert d_same < 0.3 < 0.5 < d_other
        # the yaw-invariant vector ranks them the same way
        assert v_same < np.linalg.norm(elsewhere.vector - match.vector)


def test_ring_key_and_vector_rotation_invariant(scene, sc):
    a = sc.describe(local_map(scene, np.eye(4)))
    # a turn by whole sectors permutes columns exactly
    b = sc.describe(local_map(scene, make(rot_z(13 * sc.sector_width + 1e-6))))
    assert a.key.dtype == np.float32 and a.vector.dtype == np.float32
    assert a.key.shape == (sc.num_rings,)
    assert a.extra.shape == (sc.num_rings, sc.num_sectors)
    np.testing.assert_allclose(a.key, b.key, atol=0.05)
    assert np.linalg.norm(a.vector - b.vector) < 0.05 * np.linalg.norm(a.vector)
    assert a.key.max() > 0.5  # the test can fail: keys are not trivially zero


def test_empty_map_is_far(sc, scene):
    empty = sc.describe(LocalMap(points=np.zeros((5, 3))))
    full = sc.describe(local_map(scene, np.eye(4)))
    assert not empty.extra.any()
    assert sc.distance(empty, full)[0] == 1.0


def test_shifted_origin_matrix_matches_the_translated_points(scene):
    """Each virtual origin's matrix, drawn from the 0.5 m grid, is (nearly) the exact matrix of
    the points seen from that origin, ahead (+s) and behind (-s) along x."""
    sc = get_descriptor("scan-context", max_range=50.0, shifts_m=(3.0, 7.0))
    plain = get_descriptor("scan-context", max_range=50.0)
    points = local_map(scene, np.eye(4), radius=70.0).points
    shifted = sc.shifted_matrices(points)
    assert shifted.shape == (4, sc.num_rings, sc.num_sectors)
    for k, dx in enumerate((3.0, -3.0, 7.0, -7.0)):
        exact = plain.matrix(points - np.array([dx, 0.0, 0.0], np.float32))
        assert plain.column_distances(exact, shifted[k]).min() < 0.1, dx  # a turn by half a sector: 0.25
        # a wrong origin (the other side) is far worse
        other = plain.matrix(points + np.array([dx, 0.0, 0.0], np.float32))
        assert plain.column_distances(other, shifted[k]).min() > 2 * plain.column_distances(exact, shifted[k]).min()


def test_lateral_origins_match_the_translated_points_and_a_revisit_on_the_other_lane():
    """Origins across the heading (lateral_m) come after the ones along it; each lateral matrix is
    (nearly) the exact one of the points seen from (0, +-s); a reverse revisit 3 m to the side
    compares far better with them, and its origin along the heading reads 0."""
    world = make_scene(4)
    sc = get_descriptor("scan-context", max_range=50.0, shifts_m=(6.0,), lateral_m=(3.0,))
    plain = get_descriptor("scan-context", max_range=50.0)
    np.testing.assert_array_equal(sc.origins_m, [[0, 0], [6, 0], [-6, 0], [0, 3], [0, -3]])
    points = local_map(world, np.eye(4), radius=70.0).points
    shifted = sc.shifted_matrices(points)
    assert shifted.shape == (4, sc.num_rings, sc.num_sectors)
    for k, dy in ((2, 3.0), (3, -3.0)):
        exact = plain.matrix(points - np.array([0.0, dy, 0.0], np.float32))
        assert plain.column_distances(exact, shifted[k]).min() < 0.1, dy
    along = get_descriptor("scan-context", max_range=50.0, shifts_m=(6.0,))
    match = sc.describe(local_map(world, np.eye(4), radius=70.0))
    query = local_map(world, make(rot_z(np.pi), [0.0, 3.0, 0.0]))
    d_lat, _, offset = sc.distance_along(sc.describe(query), match)
    d_along = along.distance(along.describe(query), along.describe(local_map(world, np.eye(4), radius=70.0)))[0]
    assert d_lat < 0.7 * d_along and offset == 0.0
    assert d_lat == pytest.approx(sc.distance(sc.describe(query), match)[0])


@pytest.mark.parametrize("ahead_m", [6.0, -8.0])
def test_shifts_find_a_place_passed_further_along_the_heading(scene, ahead_m):
    """A revisit 6-8 m along the match's heading (turned, as on the way back): with shifts its
    distance drops to near that of a revisit at the same spot, without them it stays high; a
    description without shifts keeps the plain (R, S) matrix."""
    plain = get_descriptor("scan-context", max_range=50.0)
    sc = get_descriptor("scan-context", max_range=50.0, shifts_m=(3.0, 6.0, 9.0))
    m_plain, m_shift = (d.describe(local_map(scene, np.eye(4), radius=70.0)) for d in (plain, sc))
    assert m_plain.extra.shape == (plain.num_rings, plain.num_sectors)
    assert m_shift.extra.shape == (7, sc.num_rings, sc.num_sectors)
    pose = make(rot_z(np.radians(170.0)), [ahead_m, 0.0, 0.0])
    d_plain, yaw_plain = plain.distance(plain.describe(local_map(scene, pose)), m_plain)
    d_shift, yaw = sc.distance(sc.describe(local_map(scene, pose)), m_shift)
    assert d_shift < 0.5 * d_plain
    assert abs(np.angle(np.exp(1j * (yaw - np.radians(170.0))))) <= 2 * sc.sector_width
    # distance_along: the same distance and yaw, and the origin it took, on the query's side
    along = sc.distance_along(sc.describe(local_map(scene, pose)), m_shift)
    assert along[:2] == (d_shift, yaw)
    assert along[2] in (6.0, 9.0) if ahead_m > 0 else along[2] in (-6.0, -9.0)
    assert plain.distance_along(plain.describe(local_map(scene, pose)), m_plain) == (d_plain, yaw_plain, 0.0)
    # shift_cost: the best origin (the 6 or 9 m one) pays its metres; a cost that outweighs the gain
    # leaves the sensor's own origin, the plain distance
    costly = get_descriptor("scan-context", max_range=50.0, shifts_m=(3.0, 6.0, 9.0), shift_cost=0.01)
    d_cost, _ = costly.distance(costly.describe(local_map(scene, pose)), m_shift)
    assert d_cost - d_shift in (pytest.approx(0.06, abs=1e-6), pytest.approx(0.09, abs=1e-6))
    assert sc.distance(sc.describe(local_map(scene, pose)), m_shift, own=True)[0] == pytest.approx(d_plain)
    prohibitive = get_descriptor("scan-context", max_range=50.0, shifts_m=(3.0, 6.0, 9.0), shift_cost=1.0)
    assert prohibitive.distance(prohibitive.describe(local_map(scene, pose)), m_shift)[0] == pytest.approx(d_plain)
    # other places stay far
    for seed in (1, 2):
        d_other, _ = sc.distance(sc.describe(local_map(make_scene(seed), pose)), m_shift)
        assert d_shift < d_other


def test_bad_shifts_are_refused():
    from slam.errors import ConfigError

    with pytest.raises(ConfigError, match="shifts_m"):
        get_descriptor("scan-context", shifts_m=(0.0,))
    with pytest.raises(ConfigError, match="lateral_m"):
        get_descriptor("scan-context", lateral_m=(90.0,))


def test_shared_azimuth_leaves_descriptions_as_they_were(scene):
    """`point_azimuth` is each point's heading from the sensor; Scan Context and PSE-Match's
    projection describe with it (pse-match-sc computes it once for both) exactly as from the points."""
    from loopclosure.projection import point_azimuth, spherical_projection

    m = local_map(scene, make(rot_z(np.radians(90.0)), np.zeros(3)))
    az = point_azimuth(m.points)
    assert az.min() >= 0.0 and az.max() < 2 * np.pi
    r = np.hypot(m.points[:, 0], m.points[:, 1])
    off = r > 0
    np.testing.assert_allclose(r[off] * np.cos(az[off]), m.points[off, 0], atol=1e-6)
    np.testing.assert_allclose(r[off] * np.sin(az[off]), m.points[off, 1], atol=1e-6)

    sc = get_descriptor("scan-context", shifts_m=(3.0,))
    for d in (sc.describe(m, az), sc.describe(m)):
        np.testing.assert_array_equal(d.extra[0], sc.matrix(m.points))
        np.testing.assert_array_equal(d.extra[1:], sc.shifted_matrices(m.points))
    attributes = np.arange(len(m.points)) % 3  # ground, structure, object
    np.testing.assert_array_equal(spherical_projection(m.points, attributes, azimuth=az),
                                  spherical_projection(m.points, attributes))
    with pytest.raises(AssertionError):  # the azimuth matters: a wrong one gives other grids
        np.testing.assert_array_equal(spherical_projection(m.points, attributes, azimuth=np.mod(az + 1.0, 2 * np.pi)),
                                      spherical_projection(m.points, attributes))
