"""The bird's-eye-view check of a retrieval candidate (loopclosure/bev.py) and pse-match-sc's rescore."""
from __future__ import annotations

import numpy as np
import pytest

from loopclosure import bev
from loopclosure.types import Description, LocalMap
from slam import geometry
from test_scan_context import local_map, make_scene


def _seen(world: np.ndarray, T_world_sensor: np.ndarray) -> np.ndarray:
    """The scene's points within 45 m of a sensor at T_world_sensor, in its frame (float32)."""
    return local_map(world, T_world_sensor, radius=45.0).points.astype(np.float32)


def test_agreement_finds_the_shift_and_the_turn_and_tells_places_apart():
    """The same place seen 5.8 m to the side and turned 0.7 rad agrees at its yaw (and at the yaw
    turned by 180 deg or 6 deg: the estimate's ambiguity and error are searched), far less at a
    wrong yaw, and another place does not agree."""
    world = make_scene(0)
    match = _seen(world, np.eye(4))
    T_match_query = geometry.make(geometry.rot_z(0.7), [5.0, -3.0, 0.0])
    query = _seen(world, T_match_query)
    gm, gq = bev.bev_grid(match), bev.bev_grid(query)
    assert gm.shape == (bev.SIZE, bev.SIZE) and gm.max() > 0
    right = bev.agreement(gq, gm, 0.7)
    assert right > 0.6
    assert bev.agreement(gq, gm, 0.7 + np.pi) == pytest.approx(right)
    assert bev.agreement(gq, gm, 0.7 + np.radians(6.0)) == pytest.approx(right)  # 6 deg off: searched
    assert bev.agreement(gq, gm, 0.7 + 1.2) < right - 0.25
    other = bev.bev_grid(_seen(make_scene(1), np.eye(4)))
    assert bev.agreement(other, gm, 0.0) < right - 0.25
    assert bev.agreement(np.zeros_like(gm), gm, 0.0) == 0.0  # nothing above the ground: no opinion


def test_rescore_adds_the_bev_term_only_where_it_can():
    """pse-match-sc's rescore: distance + bev_weight * (1 - agreement), never below the distance;
    the same distance with bev_weight 0, without a yaw, or for a description saved without its grid."""
    from loopclosure.descriptors.base import get_descriptor

    world = make_scene(2)
    fused = get_descriptor("pse-match-sc")
    dm = fused.describe(LocalMap(_seen(world, np.eye(4))))
    dq = fused.describe(LocalMap(_seen(world, geometry.make(geometry.rot_z(2.0), [4.0, 2.0, 0.0]))))
    do = fused.describe(LocalMap(_seen(make_scene(3), np.eye(4))))
    same = fused.rescore(dq, dm, 0.4, 2.0)
    assert 0.4 <= same < 0.4 + fused.bev_weight * 0.5
    assert fused.rescore(dq, do, 0.4, 2.0) > same + 0.1
    assert fused.rescore(dq, dm, 0.4, None) == 0.4
    old = Description(dm.vector, dm.key, dm.extra[:-bev.SIZE * bev.SIZE])  # an earlier release's session
    assert fused.rescore(dq, old, 0.4, 2.0) == 0.4
    np.testing.assert_allclose(fused.distance(dq, old), fused.distance(dq, dm))  # distance ignores the grid
    off = get_descriptor("pse-match-sc", bev_weight=0.0)
    assert off.rescore(dq, dm, 0.4, 2.0) == 0.4
    assert off.describe(LocalMap(_seen(world, np.eye(4)))).extra.size == dm.extra.size - bev.SIZE * bev.SIZE


def test_descriptions_saved_without_shifts_still_parse_and_compare():
    """A session saved before pse-match-sc's Scan Context part had shifts (one matrix, with or
    without the grid), or before it had lateral ones (7 matrices), still parses: its grid is found,
    and the distance to it is the one the old descriptor gave."""
    from loopclosure.descriptors.base import get_descriptor

    world = make_scene(2)
    new, old = get_descriptor("pse-match-sc"), get_descriptor("pse-match-sc", sc_shifts_m=(), sc_lateral_m=())
    assert new.sc.num_matrices == 9 and old.sc.num_matrices == 1
    seen_q = LocalMap(_seen(world, geometry.make(geometry.rot_z(2.0), [4.0, 2.0, 0.0])))
    dm = old.describe(LocalMap(_seen(world, np.eye(4))))
    dq_new, dq_old = new.describe(seen_q), old.describe(seen_q)
    assert dq_new.extra.size == dm.extra.size + 8 * new.sc.num_rings * new.sc.num_sectors
    np.testing.assert_array_equal(new.grid(dm), old.grid(dm))
    np.testing.assert_allclose(new.distance(dq_new, dm), old.distance(dq_old, dm), rtol=1e-4)
    bare = Description(dm.vector, dm.key, dm.extra[:-bev.SIZE * bev.SIZE])
    assert new.grid(bare) is None
    np.testing.assert_allclose(new.distance(dq_new, bare), old.distance(dq_old, dm), rtol=1e-4)
    along = get_descriptor("pse-match-sc", sc_lateral_m=())  # sessions saved with the shifts along only
    assert along.sc.num_matrices == 7
    dm7 = along.describe(LocalMap(_seen(world, np.eye(4))))
    assert new.grid(dm7) is not None
    got, want = new.distance_along(dq_new, dm7), along.distance_along(along.describe(seen_q), dm7)
    assert got[0] == pytest.approx(want[0], rel=1e-4) and got[2] == want[2]
