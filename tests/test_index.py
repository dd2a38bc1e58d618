"""Descriptor index: planted revisit among distractors, exclusion window in keyframes and seconds."""
from __future__ import annotations

import numpy as np
import pytest

from loopclosure.descriptors import get_descriptor
from loopclosure.types import Description
from loopclosure.index import DescriptorIndex
from loopclosure.types import LocalMap
from slam.geometry import make, rot_z, transform_points


class EuclideanDescriptor:
    """A stand-in descriptor: distance is Euclidean on the key, no yaw."""

    name = "euclidean"

    def describe(self, local_map: LocalMap) -> Description:
        raise NotImplementedError

    def distance(self, query: Description, match: Description) -> tuple[float, None]:
        return float(np.linalg.norm(query.key - match.key)), None


def desc(key: np.ndarray) -> Description:
    key = np.asarray(key, dtype=np.float32)
    return Description(vector=key, key=key)


@pytest.fixture
def history():
    """2000 random keys at 1 keyframe/s; keyframe 300 is the place revisited."""
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(2000, 16))
    return keys


@pytest.mark.parametrize("rebuild_every", [1, 100, 10_000])  # tree only / tree + tail / brute force
def test_finds_planted_revisit(history, rebuild_every):
    index = DescriptorIndex(EuclideanDescriptor(), num_candidates=5, exclusion_keyframes=50,
                            exclusion_seconds=30.0, rebuild_every=rebuild_every)
    rng = np.random.default_rng(1)
    out = []
    for i, key in enumerate(history):
        out = index.query(i, float(i), desc(key))
        index.add(i, float(i), desc(key))
        if i in (500, 1500):  # the tree is queried at several sizes
            assert len(out) == 5 and all(c.match < i - 50 for c in out)
    revisit = history[300] + 0.05 * rng.normal(size=16)
    out = index.query(2000, 2000.0, desc(revisit))
    assert len(out) == 5
    assert out[0].match == 300 and out[0].query == 2000
    assert [c.distance for c in out] == sorted(c.distance for c in out)
    assert out[0].distance < 0.5 * out[1].distance


def test_exclusion_in_keyframes_and_seconds():
    key = np.ones(4)
    index = DescriptorIndex(EuclideanDescriptor(), num_candidates=10, exclusion_keyframes=5,
                            exclusion_seconds=10.0)
    assert index.query(0, 0.0, desc(key)) == []
    for i in range(10):
        index.add(i, 2.0 * i, desc(key))  # one keyframe every 2 s
    # keyframe 12 at 24 s: ids <= 6 pass the keyframe gap, stamps <= 14 s (ids <= 7) pass the time gap
    assert sorted(c.match for c in index.query(12, 24.0, desc(key))) == list(range(7))
    # the time gap binds: at 12.5 s only stamps <= 2.5 s (ids 0, 1) are old enough
    assert sorted(c.match for c in index.query(12, 12.5, desc(key))) == [0, 1]
    # the keyframe gap binds: keyframe 7 may only see ids <= 1
    assert sorted(c.match for c in index.query(7, 1000.0, desc(key))) == [0, 1]
    # the time gap is inclusive: at 14 s the entry at 4 s (id 2) is exactly 10 s old
    assert sorted(c.match for c in index.query(12, 14.0, desc(key))) == [0, 1, 2]
    # nothing old enough
    assert index.query(3, 6.0, desc(key)) == []
    assert index.query(5, 1000.0, desc(key)) == []


def test_scan_context_revisit_with_yaw():
    """A revisit turned by 150 deg is retrieved first among other places, and its yaw comes back."""
    from test_scan_context import local_map, make_scene

    sc = get_descriptor("scan-context", max_range=50.0)
    index = DescriptorIndex(sc, num_candidates=3, exclusion_keyframes=2, exclusion_seconds=0.0)
    scenes = [make_scene(seed) for seed in range(8)]
    for i, world in enumerate(scenes):
        index.add(i, float(i), sc.describe(local_map(world, np.eye(4))))
    yaw = np.radians(150.0)
    query = sc.describe(local_map(scenes[3], make(rot_z(yaw), [0.5, 0.3, 0.0])))
    out = index.query(20, 20.0, query)
    assert out[0].match == 3
    assert abs(np.angle(np.exp(1j * (out[0].yaw - yaw)))) <= sc.sector_width
    assert out[0].offset_m == 0.0  # no virtual origins


def test_candidates_carry_the_origin_a_shifted_scan_context_saw_them_from():
    """With virtual origins, a place revisited 8 m further along its heading comes back first,
    with the origin its distance took (6 or 9 m ahead), the one `distance_along` gives."""
    from test_scan_context import local_map, make_scene

    sc = get_descriptor("scan-context", max_range=50.0, shifts_m=(3.0, 6.0, 9.0))
    index = DescriptorIndex(sc, num_candidates=8, exclusion_keyframes=2, exclusion_seconds=0.0)  # all re-ranked
    scenes = [make_scene(seed) for seed in range(8)]
    stored = [sc.describe(local_map(world, np.eye(4), radius=70.0)) for world in scenes]
    for i, d in enumerate(stored):
        index.add(i, float(i), d)
    query = sc.describe(local_map(scenes[3], make(rot_z(0.0), [8.0, 0.0, 0.0])))
    out = index.query(20, 20.0, query)
    assert out[0].match == 3 and out[0].offset_m in (6.0, 9.0)
    for c in out:
        assert (c.distance, c.yaw, c.offset_m) == sc.distance_along(query, stored[c.match])


class HeadKeyDescriptor(EuclideanDescriptor):
    """Searches the first two values of the vector, whatever key a description carries."""

    def index_key(self, description: Description) -> np.ndarray:
        return np.asarray(description.vector[:2], dtype=np.float32)


def test_the_index_searches_the_descriptors_index_key_not_the_stored_one():
    """Stored keys (a session saved with another key: size 3, pointing elsewhere) are not what is
    searched: the match nearest by index_key comes first, and mixed key sizes do not matter."""
    index = DescriptorIndex(HeadKeyDescriptor(), num_candidates=1, exclusion_keyframes=0, exclusion_seconds=0.0)
    index.add(0, 0.0, Description(np.array([0.0, 0.0, 9.0], np.float32), np.array([9.0, 9.0, 9.0], np.float32)))
    index.add(1, 1.0, Description(np.array([5.0, 5.0, 0.0], np.float32), np.array([0.0, 0.0], np.float32)))
    query = Description(np.array([0.1, 0.0, 0.0], np.float32), np.array([0.0, 0.0, 0.0], np.float32))
    assert [c.match for c in index.query(2, 10.0, query)] == [0]
