"""SE(3) helpers."""
import numpy as np
import pytest

from slam import geometry as g


def _random_pose(rng):
    axis = rng.normal(size=3)
    from scipy.spatial.transform import Rotation

    return g.make(Rotation.from_rotvec(axis / np.linalg.norm(axis) * rng.uniform(0, 3)).as_matrix(), rng.normal(size=3) * 10)


def test_inverse_and_kitti_rows_round_trip():
    rng = np.random.default_rng(0)
    T = np.stack([_random_pose(rng) for _ in range(5)])
    assert np.allclose(g.inv(T) @ T, np.eye(4), atol=1e-12)
    assert np.allclose(g.from_kitti_rows(g.to_kitti_rows(T)), T)
    assert np.allclose(g.from_xyz_quat(g.to_xyz_quat(T[0])), T[0])


def test_blend_ends_and_midpoint():
    A = np.stack([g.make(g.rot_z(0.2), [0, 0, 0])] * 3)
    B = np.stack([g.make(g.rot_z(0.6), [2, 4, 0])] * 3)
    out = g.blend(A, B, np.array([0.0, 0.5, 1.0]))
    assert np.allclose(out[0], A[0]) and np.allclose(out[2], B[0])
    assert np.isclose(g.yaw_of(out[1]), 0.4) and np.allclose(out[1][:3, 3], [1, 2, 0])


def test_voxel_downsample_keeps_one_point_per_voxel_with_its_label():
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.5, 0.1, 0.1], [-0.1, 0.0, 0.0]])
    labels = np.array([1, 2, 3, 4])
    kept, kept_labels, idx = g.voxel_downsample(pts, 1.0, labels)
    assert len(kept) == 3 and set(kept_labels) <= {1, 2, 3, 4}
    assert np.array_equal(pts[idx], kept) and np.array_equal(labels[idx], kept_labels)


@pytest.mark.parametrize("span", [50.0, 5e5, 5e7])  # int32 keys, int64, and a span too wide for one key
def test_voxel_downsample_keeps_the_first_point_of_each_voxel(span):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-span, span, (20000, 3))
    pts[::3] = pts[1::3][: len(pts[::3])] + 0.01  # many shared voxels
    voxel = 0.3
    _, idx = g.voxel_downsample(pts, voxel)
    keys = np.floor(pts / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)  # the reference: first index per voxel
    assert np.array_equal(np.sort(idx), np.sort(first))


def test_voxel_downsample_of_some_rows_is_that_of_their_copy():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-20, 20, (5000, 3))
    labels = rng.integers(0, 9, 5000)
    rows = np.flatnonzero(np.linalg.norm(pts, axis=1) < 15.0)
    kept, kept_labels, idx = g.voxel_downsample(pts, 0.7, labels, rows=rows)
    ref_kept, ref_labels, ref_idx = g.voxel_downsample(pts[rows], 0.7, labels[rows])
    assert np.array_equal(idx, rows[ref_idx])  # rows of the full array, in the same (voxel) order
    assert np.array_equal(kept, ref_kept) and np.array_equal(kept_labels, ref_labels)
    assert len(idx) < len(rows) and len(g.voxel_downsample(pts, 0.7, rows=rows[:0])[-1]) == 0
