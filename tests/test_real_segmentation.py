"""The segmenters on real SemanticKITTI scans (../shared/data/real; skipped when absent)."""
from __future__ import annotations

import pytest

from slam.bench.real_data import REAL_DATA
from slam.bench.real_segmentation import TUNED, measure, pooled, sequences

FRAMES = REAL_DATA / "semantickitti_frames"


@pytest.fixture(scope="module")
def seqs():
    if not FRAMES.is_dir():
        pytest.skip(f"real SemanticKITTI frames {FRAMES} absent (set PSE_SLAM_REAL_DATA)")
    return sequences(FRAMES)


def test_geometric_segmenter_on_real_scans_finds_the_ground_and_the_wall_tests_help(seqs):
    """Ground is easy on real HDL-64E scans; the porosity test (the default) and the wall test
    turn vegetation, fences and tree lines to objects on the sequences they were chosen on, the
    rough-ground test (the default) takes low bushes out of the ground, and none loses more than
    a point on the held-out ones."""
    names = [s.name for s in seqs]
    tuned, held = [n for n in names if n in TUNED], [n for n in names if n not in TUNED]
    plain, _ = measure("geometric", {"porous_share": None}, seqs)
    porous, _ = measure("geometric", {}, seqs)
    assert pooled(porous, tuned)[1] > pooled(plain, tuned)[1] + 0.1  # structure
    assert pooled(porous, tuned)[2] > pooled(plain, tuned)[2] + 0.2  # object
    assert pooled(porous, held).mean() > pooled(plain, held).mean() - 0.01
    known = pooled(porous, names, ignore_unlabelled=True)  # SemanticKITTI's protocol: fewer points in each union
    assert (known >= pooled(porous, names)).all() and known.mean() > pooled(porous, names).mean() + 0.005
    smooth, _ = measure("geometric", {"ground_roughness": None}, seqs)  # low bushes taken for ground
    assert pooled(porous, tuned)[0] > pooled(smooth, tuned)[0] + 0.015
    assert pooled(porous, tuned).mean() > pooled(smooth, tuned).mean() + 0.01
    assert pooled(porous, held).mean() > pooled(smooth, held).mean() - 0.01
    wall, _ = measure("geometric", {"porous_share": None, "wall_normal_z": 0.3}, seqs)
    assert pooled(plain, names)[0] > 0.85  # ground
    assert pooled(wall, tuned)[2] > pooled(plain, tuned)[2] + 0.1  # object
    assert pooled(wall, tuned).mean() > pooled(plain, tuned).mean() + 0.03
    assert pooled(wall, held).mean() > pooled(plain, held).mean() - 0.01
