"""PSE-Match: spherical convolution, projection, loss, descriptor (shipped weights) and training."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from loopclosure.descriptors import get_descriptor
from loopclosure.descriptors.pse_match import DEFAULT_WEIGHTS, YawProfiles, relative_yaw, yaw_profiles
from loopclosure.model import ModelConfig, PSEMatchNet, SphericalConv
from loopclosure.projection import INCIDENCE, PROXIMITY, spherical_projection
from loopclosure.semantics import GROUND, OBJECT, STRUCTURE
from loopclosure.training.loss import branch_divergence, lazy_rot, lazy_triplet, rotate_grids
from loopclosure.types import LocalMap
from slam import geometry
from slam.errors import DependencyError


def _band_limited(n: int, lmax: int, channels: int = 3) -> torch.Tensor:
    from torch_harmonics import InverseRealSHT

    torch.manual_seed(0)
    coeffs = torch.randn(1, channels, lmax, lmax, dtype=torch.complex64)
    coeffs = torch.tril(coeffs.real) + 1j * torch.tril(coeffs.imag)  # m <= l only
    coeffs[..., 0] = coeffs[..., 0].real + 0j  # m = 0 is real for a real signal
    return InverseRealSHT(n, n, lmax=lmax, mmax=lmax, grid="equiangular")(coeffs)


def test_spherical_conv_with_unit_filter_reproduces_a_band_limited_signal():
    x = _band_limited(32, 16)  # (1, 3, 32, 32)
    conv = SphericalConv(1, 3, 3, 32, 32, 16)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, torch.arange(3), torch.arange(3)] = 1.0
        y = conv(x[:, None])[:, 0]
    assert torch.allclose(y, x, atol=1e-4 * float(x.abs().max()))


def test_spherical_conv_low_pass_filter_removes_high_degrees():
    """A filter keeping degrees < 4 only: the output equals the input's own degree < 4 part."""
    from torch_harmonics import InverseRealSHT, RealSHT

    x = _band_limited(32, 16, channels=1)
    conv = SphericalConv(1, 1, 1, 32, 32, 16)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 0, 0, :4] = 1.0
        y = conv(x[:, None])[:, 0]
    c = RealSHT(32, 32, lmax=16, mmax=16, grid="equiangular")(x)
    c[..., 4:, :] = 0
    expect = InverseRealSHT(32, 32, lmax=16, mmax=16, grid="equiangular")(c)
    assert torch.allclose(y, expect, atol=1e-4)
    assert not torch.allclose(y, x, atol=1e-2)  # the filter did something


def test_network_is_invariant_to_whole_column_yaw_rolls_but_not_to_other_inputs():
    """Exact when the roll is whole columns at every resolution (6 of 24 is 3 of 12)."""
    torch.manual_seed(1)
    net = PSEMatchNet(ModelConfig(grid=24, channels=(4, 4), resolutions=(24, 12), bandwidths=(12, 6), clusters=4,
                                  dim=32)).eval()
    x = torch.rand(2, 3, 2, 24, 24)
    with torch.no_grad():
        d, parts = net(x)
        d_rolled, _ = net(torch.roll(x, 6, dims=-1))
        d_flipped, _ = net(torch.flip(x, dims=[-2]))  # upside down is a different place
    assert torch.allclose(d, d_rolled, atol=1e-5)
    assert float((d - d_flipped).norm(dim=1).min()) > 100 * float((d - d_rolled).norm(dim=1).max())
    assert torch.allclose(d.norm(dim=1), torch.ones(2), atol=1e-5)
    assert parts.shape == (2, 3, 16)


def test_projection_cells_channels_and_yaw_roll():
    n = 36
    # a wall 10 m ahead (x = 10) facing the sensor, and one point of an object to the left
    yy, zz = np.meshgrid(np.linspace(-3, 3, 61), np.linspace(-1, 2, 31))
    wall = np.column_stack([np.full(yy.size, 10.0), yy.ravel(), zz.ravel()])
    pole = np.array([[0.0, 5.0, 0.0]])
    pts = np.vstack([wall, pole])
    attr = np.r_[np.full(len(wall), STRUCTURE), OBJECT].astype(np.uint8)
    g = spherical_projection(pts, attr, n=n, max_range=50.0)
    assert g.shape == (3, 2, n, n)
    assert not g[0].any()  # no ground points
    centre_row = round((n - 1) / 2)
    assert g[1, PROXIMITY, centre_row, 0] == pytest.approx(1 - 10 / 50, abs=1e-6)
    assert g[1, INCIDENCE, centre_row, 0] < 0.1  # the ray meets the wall head-on
    assert g[2, PROXIMITY, centre_row, n // 4] == pytest.approx(0.9, abs=1e-6)  # 90 deg left is column n/4
    # turning the sensor by 3 columns rolls every grid by 3 columns
    turned = geometry.transform_points(geometry.make(geometry.rot_z(-2 * np.pi * 3 / n), np.zeros(3)), pts)
    g_turned = spherical_projection(turned, attr, n=n, max_range=50.0)
    np.testing.assert_allclose(np.roll(g_turned, 3, axis=-1), g, atol=1e-5)
    np.testing.assert_allclose(rotate_grids(torch.as_tensor(g_turned), 360 * 3 / n).numpy(), g, atol=1e-5)


def test_grazing_ground_has_high_incidence():
    xx, yy = np.meshgrid(np.linspace(-40, 40, 321), np.linspace(-40, 40, 321))
    ground = np.column_stack([xx.ravel(), yy.ravel(), np.full(xx.size, -1.73)])
    g = spherical_projection(ground, np.full(len(ground), GROUND, np.uint8), n=60, max_range=50.0, zoom=2.0)
    prox, inc = g[0, PROXIMITY], g[0, INCIDENCE]
    rows = np.flatnonzero(prox.any(axis=1))
    assert rows.min() > 30  # below the horizon only
    far, near = rows.min(), rows.max()
    assert inc[far].mean() > 0.9 and inc[far].mean() > inc[near].mean()


def test_lazy_triplet_rot_and_branch_terms():
    a = torch.tensor([[1.0, 0.0]])
    p = torch.tensor([[0.9, 0.1]])
    far = torch.tensor([[[-1.0, 0.0], [0.0, 1.0]]])
    near = torch.tensor([[[1.0, 0.05], [0.0, 1.0]]])
    assert float(lazy_triplet(a, p, far, 0.5)) == 0.0  # both negatives far enough
    assert float(lazy_triplet(a, p, near, 0.5)) > 0.4  # the hardest negative counts
    mask = torch.tensor([[False, True]])
    assert float(lazy_triplet(a, p, near, 0.5, mask)) == 0.0  # masked entries never count
    rotated = torch.stack([a, torch.tensor([[0.0, 1.0]])], dim=1)  # one rotation lands on a negative
    assert float(lazy_rot(rotated, p, far, 0.5)) > float(lazy_triplet(a, p, far, 0.5))
    same = torch.ones(1, 3, 4) / 2
    apart = torch.eye(4)[None, :3]
    assert float(branch_divergence(same, 1.0)) == pytest.approx(3.0)
    assert float(branch_divergence(apart, 1.0)) == 0.0


def test_relative_yaw_from_profiles():
    rng = np.random.default_rng(0)
    base = rng.random((2, 60)).astype(np.float32)
    for k in (0, 5, 17, 40):
        query = np.roll(base, -k, axis=1)  # the query sensor turned by +k columns
        assert relative_yaw(query, base) == pytest.approx(np.angle(np.exp(2j * np.pi * k / 60)), abs=1e-6)
    assert relative_yaw(np.zeros((2, 60)), base) is None


def test_cached_profile_fft_gives_the_same_yaw_as_plain_profiles():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.random((2, 60)).astype(np.float32)
        b = np.roll(a, int(rng.integers(60)), axis=1) + 0.3 * rng.random((2, 60)).astype(np.float32)
        A, B = yaw_profiles(a), yaw_profiles(b)
        assert relative_yaw(A, B) == relative_yaw(A, b) == relative_yaw(a, B) == relative_yaw(a, b)
    flat = yaw_profiles(np.ones((2, 60), np.float32))
    assert relative_yaw(flat, A) is None and relative_yaw(A, flat) is None
    assert not A.flags.writeable  # the cached FFT cannot go stale
    copy = A.copy()  # writeable copies carry no cache: transformed per call
    copy[0] = 0.0
    assert relative_yaw(copy, b) == relative_yaw(np.asarray(copy), b)


def test_missing_weights_name_the_file_and_the_training_command(tmp_path):
    with pytest.raises(DependencyError, match="pse-slam train"):
        get_descriptor("pse-match", weights=str(tmp_path / "none.pt"))


@pytest.fixture(scope="module")
def place_maps():
    """Two places of an unseen synthetic world: (map A, map A from a second pass, map of B)."""
    from slam.simulation.places import PlaceWorld

    world = PlaceWorld(1500)
    s = world.choose_places(60.0)
    scene = world.scene(world.pass_cars(0))
    a = world.local_map(scene, s[1], np.random.default_rng(0)).local_map
    a2 = world.local_map(world.scene(world.pass_cars(1)), s[1] + 2.0, np.random.default_rng(1)).local_map
    b = world.local_map(scene, s[3], np.random.default_rng(2)).local_map
    return a, a2, b


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped PSE-Match weights (pse-slam train)")
def test_shipped_descriptor_is_yaw_invariant_and_tells_places_apart(place_maps):
    """Turning the local map about the vertical axis by arbitrary angles keeps the descriptor far
    nearer to itself than to another place, and the profile yaw recovers the turn."""
    a, a2, b = place_maps
    desc = get_descriptor("pse-match")
    da, db = desc.describe(a), desc.describe(b)
    d_other = desc.distance(da, db)[0]
    assert isinstance(da.extra, YawProfiles)  # yaw from the cached FFTs = yaw from plain profiles
    assert desc.distance(da, db)[1] == relative_yaw(np.array(da.extra), np.array(db.extra))
    assert desc.distance(desc.describe(a2), da)[0] < d_other  # same place, other pass, 2 m on
    for deg in (17.0, 95.0, 200.0, 333.0):
        T = geometry.make(geometry.rot_z(np.radians(deg)), np.zeros(3))  # the sensor turned by -deg
        points, view = (geometry.transform_points(T, p.astype(np.float64)).astype(np.float32) for p in (a.points, a.view))
        turned = LocalMap(points, a.labels, view)  # the keyframe's own sweep turns with it
        d_turn, yaw = desc.distance(desc.describe(turned), da)
        assert d_turn < 0.35 * d_other, (deg, d_turn, d_other)
        err = np.angle(np.exp(1j * (yaw - np.radians(-deg))))
        assert abs(err) < np.radians(15), (deg, np.degrees(yaw))


def test_train_tiny_writes_resumable_weights(tmp_path):
    from typer.testing import CliRunner

    from slam.cli.main import app

    runner = CliRunner()
    args = ["train", "--tiny", "--out", str(tmp_path / "run"), "--cache", str(tmp_path / "cache"), "--worlds", "1-2",
            "--val-world", "3", "--weights-out", str(tmp_path / "w.pt"), "--no-progress"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert "recall@1" in first.output and (tmp_path / "w.pt").exists()
    desc = get_descriptor("pse-match", weights=str(tmp_path / "w.pt"), segmenter="labels")
    pts = np.random.default_rng(0).normal(size=(500, 3)) * 10
    out = desc.describe(LocalMap(pts.astype(np.float32), np.full(500, 50, np.uint32)))
    assert out.vector.shape == (32,) and np.isclose(np.linalg.norm(out.vector), 1.0, atol=1e-5)
    again = runner.invoke(app, args)  # everything done: resumes and trains nothing more
    assert again.exit_code == 0 and "resuming" in again.output and "epoch 1 " not in again.output


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped PSE-Match weights (pse-slam train)")
def test_pse_match_re_ranked_with_scan_context_is_yaw_invariant_and_mixes_both_distances(place_maps):
    """pse-match-sc: its key is Scan Context's ring key by default, the two unit keys with
    key="joint"; distance = the two distances over their thresholds, weighed (1 - sc_weight) and
    sc_weight (so it lies between them); a turned map stays near itself."""
    a, a2, b = place_maps
    fused, pse = get_descriptor("pse-match-sc"), get_descriptor("pse-match")
    sc = get_descriptor("scan-context", shifts_m=fused.sc.shifts_m, shift_cost=fused.sc.shift_cost,
                        lateral_m=fused.sc.lateral_m)  # its part
    da, db = fused.describe(a), fused.describe(b)
    np.testing.assert_allclose(da.key, sc.describe(a).key, rtol=1e-6)
    joint = get_descriptor("pse-match-sc", key="joint")
    dj = joint.describe(a)
    n = len(pse.describe(a).key)
    assert len(dj.key) == n + len(da.key)
    assert np.linalg.norm(dj.key[:n]) == pytest.approx(1.0, abs=1e-5)
    assert np.linalg.norm(dj.key[n:]) == pytest.approx(1.0, abs=1e-5)
    # the index searches the key the descriptor names, whatever key a saved description carries
    np.testing.assert_allclose(fused.index_key(dj), da.key, rtol=1e-6)
    np.testing.assert_allclose(joint.index_key(da), dj.key, rtol=1e-6)
    d_pse, d_sc = pse.distance(pse.describe(a), pse.describe(b))[0], sc.distance(sc.describe(a), sc.describe(b))[0]
    w = fused.sc_weight
    expect = (1 - w) * d_pse / pse.default_max_distance + w * d_sc / sc.default_max_distance
    assert fused.distance(da, db)[0] == pytest.approx(expect, rel=1e-5)
    # distance_along: the same distance and yaw, and the origin Scan Context's part took
    along = fused.distance_along(da, db)
    assert along[:2] == fused.distance(da, db)
    assert along[2] == sc.distance_along(sc.describe(a), sc.describe(b))[2] and along[2] in sc.origins_m[:, 0]
    even = get_descriptor("pse-match-sc", sc_weight=0.5)
    assert even.distance(even.describe(a), even.describe(b))[0] == pytest.approx(
        0.5 * d_pse / pse.default_max_distance + 0.5 * d_sc / sc.default_max_distance, rel=1e-5)
    assert fused.distance(fused.describe(a2), da)[0] < fused.distance(da, db)[0]
    T = geometry.make(geometry.rot_z(np.radians(140.0)), np.zeros(3))
    turned = LocalMap(geometry.transform_points(T, a.points.astype(np.float64)).astype(np.float32), a.labels)
    d_turn, yaw = fused.distance(fused.describe(turned), da)
    assert d_turn < 0.5 * fused.distance(da, db)[0]
    assert abs(np.angle(np.exp(1j * (yaw - np.radians(-140.0))))) < np.radians(15)


def test_on_a_drive_positives_are_revisits_and_passes_mark_them():
    """A drive out and back along a street: the next keyframes (3 m on, most scans shared) are no
    positives, the same spot on the way back is; the way back is pass 1 (the queries of
    place_recall), the way out pass 0."""
    from loopclosure.training.data import PlaceSet, TupleMiner
    from slam.training.places import revisit_passes

    x = np.r_[np.arange(0.0, 90.0, 3.0), np.arange(90.0, -1.0, -3.0)]
    xy = np.stack([x, np.zeros_like(x)], 1).astype(np.float32)
    travel = np.arange(len(x), dtype=np.float32) * 3.0
    passes = revisit_passes(xy, travel, revisit_m=5.0, min_travel_gap_m=60.0)
    assert passes[:30].sum() == 0  # the way out
    far_back = (travel >= 90.0 + 60.0 - 0.1) & (x < 60.0)
    assert (passes[far_back] == 1).all()
    grids = np.zeros((len(x), 1, 2, 4, 4), np.float16)
    places = PlaceSet("drive", grids, xy, passes, np.arange(len(x)), travel)
    miner = TupleMiner(places, positive_m=9.0, negative_m=20.0, rng=np.random.default_rng(0), min_travel_gap_m=60.0)
    assert all(np.all(np.abs(travel[p] - travel[k]) >= 60.0) for k, p in enumerate(miner.positives))
    assert 1 not in miner.positives[0] and len(miner.positives[0]) > 0  # x=0: only the way back's x=0, 3, 6
    no_gap = TupleMiner(places.subset(np.arange(len(x))), 9.0, 20.0, np.random.default_rng(0))
    assert 1 in no_gap.positives[0]  # without the gap the next keyframe would be one


def test_place_cache_keeps_each_maps_view_and_grids_follow_the_segmenter(tmp_path):
    """A cached place world keeps each map's view (its centre scan, voxelised, in the map's frame),
    so the geometric segmenter's porosity test runs on training maps as on SLAM's keyframe maps;
    grids cached under one segmenter setting are not read back under another."""
    from dataclasses import replace

    from scipy.spatial import cKDTree

    from loopclosure.semantics.base import get_segmenter
    from loopclosure.training.data import project_maps
    from slam.simulation.places import read_place_cache
    from slam.training.places import TINY_RECIPE, place_set, settings_tag, world_cache

    path = world_cache(tmp_path, 1, replace(TINY_RECIPE, scan_offsets_m=(-4.0, 0.0, 4.0)))
    maps = read_place_cache(path)[0]
    assert len(maps) > 4 and all(m.view is not None and 100 < len(m.view) < len(m.points) for m in maps)
    for m in maps[:4]:  # the centre scan lies on the map; as voxelised as the map is
        assert np.percentile(cKDTree(m.points).query(m.view)[0], 95) < 0.3
        assert len(np.unique(np.floor(m.view / 0.3), axis=0)) > 0.97 * len(m.view)  # centimetre rounding
    seg = get_segmenter("geometric")
    with_views = project_maps(maps[:4], seg, 16, 50.0, 2.0)
    without = project_maps([LocalMap(m.points, m.labels) for m in maps[:4]], seg, 16, 50.0, 2.0)
    assert not np.array_equal(with_views, without)
    assert settings_tag(get_segmenter("geometric")) == settings_tag(seg)
    assert settings_tag(get_segmenter("geometric", porous_share=None)) != settings_tag(seg)
    place_set(path, "geometric", 16, 50.0, 2.0)
    assert len(list(tmp_path.glob(f"*.geometric-{settings_tag(seg)}.n16.*.npy"))) == 1
