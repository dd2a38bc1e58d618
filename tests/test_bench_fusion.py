"""slam.bench.fusion: the Scan Context share of pse-match-sc scored on a run's own keyframes."""
import numpy as np

from slam.bench.fusion import fused_retrieval, revisit_direction


def _poses(xy_yaw):
    out = np.tile(np.eye(4), (len(xy_yaw), 1, 1))
    for i, (x, y, yaw) in enumerate(xy_yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        out[i, :2, :2] = [[c, -s], [s, c]]
        out[i, :2, 3] = [x, y]
    return out


def test_the_share_decides_which_part_picks_the_top_1():
    """Keyframes at x = 0, 50, 100; the query (keyframe 3) is back at x = 0.5. PSE-Match's part
    puts keyframe 1 nearest (wrong, 50 m off), Scan Context's keyframe 0 (right): w = 0 must take
    the wrong one, w = 1 the right one, and the F1max follows."""
    gt = _poses([(0, 0, 0), (50, 0, 0), (100, 0, 0), (0.5, 0, np.pi)])
    scans = np.arange(4)
    queries = [(3, np.array([0, 1, 2]))]
    pse = {3: np.array([0.9, 0.2, 0.8])}
    sc = {3: np.array([0.1, 0.7, 0.9])}
    pr0, pairs0 = fused_retrieval(pse, sc, queries, scans, gt, 0.0)
    pr1, pairs1 = fused_retrieval(pse, sc, queries, scans, gt, 1.0)
    assert pairs0 == [(3, 1)] and pairs1 == [(3, 0)]
    assert pr0.f1_max == 0.0 and pr1.f1_max == 1.0
    _, half = fused_retrieval(pse, sc, queries, scans, gt, 0.5)  # 0.5 vs 0.45: keyframe 1 still nearer
    assert half == [(3, 1)]


def test_revisit_direction_reads_the_heading_of_the_nearest_eligible_pose():
    gt = _poses([(0, 0, 0), (40, 0, np.pi / 2), (0.5, 0, np.pi), (0.3, 0, 0.2), (40.5, 0, np.pi / 2 + 1.2)])
    assert revisit_direction(gt[2], gt[:2]) == "reverse"
    assert revisit_direction(gt[3], gt[:2]) == "same"
    assert revisit_direction(gt[4], gt[:2]) == "turned"
    assert revisit_direction(_poses([(20, 0, 0)])[0], gt[:2]) is None  # nothing within TRUE_RADIUS_M


def test_candidates_come_from_the_key_and_only_they_are_re_ranked():
    """Three eligible keyframes; by the key, keyframe 2 is far from the query. With one candidate
    per query the fused distance may only pick among the key's nearest (keyframe 1, although
    keyframe 2 has the lower fused distance); exhaustive (None) takes keyframe 2."""
    from slam.bench.fusion import key_candidates

    gt = _poses([(0, 0, 0), (50, 0, 0), (0.5, 0, 0), (1.0, 0, 0)])
    scans = np.arange(4)
    queries = [(3, np.array([0, 1, 2]))]
    keys = np.array([[5.0, 0], [0.1, 0], [9.0, 0], [0.0, 0]])
    cands = key_candidates(keys, queries, 1)
    assert cands[3].tolist() == [1]
    pse, sc = {3: np.array([0.9, 0.6, 0.1])}, {3: np.array([0.9, 0.6, 0.1])}
    _, pairs = fused_retrieval(pse, sc, queries, scans, gt, 0.5, cands)
    assert pairs == [(3, 1)]
    _, pairs = fused_retrieval(pse, sc, queries, scans, gt, 0.5, key_candidates(keys, queries, None))
    assert pairs == [(3, 2)]


def test_rescoring_changes_the_top_1s_score_not_the_top_1():
    """Two queries, one right (keyframe 3 back at keyframe 0), one wrong (keyframe 4 at x = 75,
    nearest keyframe 1 at 25 m): at equal distances no threshold separates them (F1max 2/3); a
    rescore that adds to the wrong one's distance keeps both top-1s and lifts F1max to 1."""
    gt = _poses([(0, 0, 0), (50, 0, 0), (100, 0, 0), (0.5, 0, np.pi), (75, 0, 0)])
    scans = np.arange(5)
    queries = [(3, np.array([0, 1, 2])), (4, np.array([0, 1, 2]))]
    pse = {3: np.array([0.3, 0.9, 0.9]), 4: np.array([0.9, 0.3, 0.9])}
    sc = dict(pse)
    pr, pairs = fused_retrieval(pse, sc, queries, scans, gt, 0.9)
    added = {(3, 0): 0.05, (4, 1): 0.6}
    pr2, pairs2 = fused_retrieval(pse, sc, queries, scans, gt, 0.9, rescore=lambda q, m, d: d + added[q, m])
    assert pairs == pairs2 == [(3, 0), (4, 1)]
    assert pr.f1_max < 0.7 and pr2.f1_max == 1.0
