"""LoopCloser: which candidates start ICP from a loop carried over (loop_closure.chain_keyframes)."""
from __future__ import annotations

import numpy as np
import pytest

from slam.config import LoopClosureConfig, VerificationConfig
from slam.geometry import make, pose_error, rot_z
from slam.keyframes import Keyframe
from slam.loop_closer import LoopCloser
from slam.loops import LoopRecord
from slam.timing import StageTimer
from verification.initial_guess import chain_guess
from verification.types import VerificationResult


@pytest.fixture()
def closer():
    lc = LoopCloser(LoopClosureConfig(descriptor="scan-context", chain_keyframes=3), VerificationConfig(), StageTimer())
    poses = [make(rot_z(0.05 * k), [2.0 * k, 0.1 * k, 0.0]) for k in range(70)]
    lc.keyframes = [Keyframe(k, 3 * k, 0.3 * k, poses[k], travelled=2.0 * k) for k in range(70)]
    loop = VerificationResult(True, make(rot_z(0.02), [0.3, -0.2, 0.0]), np.eye(6), 0.9, 0.1, 0.9, "accepted")
    lc.last_loop = LoopRecord(query=60, match=5, query_scan=180, match_scan=15, distance=0.2, result=loop)
    return lc, (lambda k: poses[k])


def test_a_loop_in_the_graph_chains_to_its_neighbours(closer):
    lc, pose = closer
    kf = lc.keyframes
    assert lc._chained(kf[61], kf[6], pose) is None  # the loop is not in the graph (no handle): not trusted
    lc.last_loop.handle = 0
    T = lc._chained(kf[61], kf[6], pose)
    want = chain_guess(lc.last_loop.result.T_match_query, pose(60), pose(5), pose(61), pose(6))
    assert T is not None and pose_error(want, T)[0] < 1e-12
    assert lc._chained(kf[60], kf[4], pose) is not None  # the same query's next candidate
    assert lc._chained(kf[64], kf[6], pose) is None  # too many keyframes after the loop
    assert lc._chained(kf[61], kf[9], pose) is None  # a match too far from the loop's
    lc.last_loop.result.accepted = False  # overturned by the consistency checks
    assert lc._chained(kf[61], kf[6], pose) is None


def test_the_same_query_chains_before_the_graph_has_the_loop(closer):
    lc, pose = closer
    assert lc._chained(lc.keyframes[60], lc.keyframes[6], pose) is not None


def test_chaining_off(closer):
    lc, pose = closer
    lc.last_loop.handle = 0
    lc.config = lc.config.model_copy(update={"chain_keyframes": 0})
    assert lc._chained(lc.keyframes[61], lc.keyframes[6], pose) is None


class _Recorder:
    """Stands in for the Verifier: keeps the guesses it is given."""

    def __init__(self):
        self.guesses = None

    def verify(self, query_map, match_map, guesses, keys=None):
        self.guesses = guesses
        return VerificationResult(False, np.eye(4), np.zeros((6, 6)), 0.0, np.inf, 0.0, "recorded")


@pytest.mark.parametrize("graph_off_m, starts_at_graph", [(0.02, True), (1.5, False)])
def test_the_chain_starts_from_the_graph_where_they_agree(closer, graph_off_m, starts_at_graph):
    from loopclosure.types import LoopCandidate
    from verification.initial_guess import CHAIN, graph_guess

    lc, pose = closer
    lc.last_loop.handle = 0
    kf, match = lc.keyframes[61], lc.keyframes[6]
    # a graph that holds the loop (q 60 where the loop puts it), up to graph_off_m; the query side keeps its odometry
    poses = {k: pose(k) for k in range(70)}
    poses[60] = pose(5) @ lc.last_loop.result.T_match_query @ make(np.eye(3), [graph_off_m, 0.0, 0.0])
    poses[61] = poses[60] @ np.linalg.inv(pose(60)) @ pose(61)
    lc.verifier = rec = _Recorder()
    lc._verify(kf, LoopCandidate(query=61, match=6, distance=0.1, yaw=None), 0.1, poses.__getitem__, None)
    name, T = rec.guesses[0]
    assert name == CHAIN
    want = graph_guess(poses[61], poses[6]) if starts_at_graph else lc._chained(kf, match, poses.__getitem__)
    np.testing.assert_allclose(T, want, atol=1e-12)
    assert ("graph" in [n for n, _ in rec.guesses]) != starts_at_graph


class _Accepting(_Recorder):
    """A verifier that accepts every candidate, counting the calls."""

    calls = 0

    def verify(self, query_map, match_map, guesses, keys=None):
        self.calls += 1
        return VerificationResult(True, guesses[0][1], np.eye(6), 0.9, 0.1, 0.9, "accepted")


@pytest.mark.parametrize("max_accepted, calls", [(None, 2), (1, 1), (2, 2)])
def test_max_accepted_stops_verifying_a_query(closer, monkeypatch, max_accepted, calls):
    from loopclosure.types import LoopCandidate

    lc, pose = closer
    lc.config = lc.config.model_copy(update={"max_verifications": 2, "max_accepted": max_accepted})
    cands = [LoopCandidate(query=69, match=m, distance=0.1, yaw=None) for m in (10, 11, 12)]
    monkeypatch.setattr(lc.descriptor, "describe", lambda local_map: None)
    monkeypatch.setattr(lc.index, "query", lambda *a: cands)
    monkeypatch.setattr(lc.index, "add", lambda *a, **k: None)
    monkeypatch.setattr(lc, "_record_query", lambda *a: None)
    monkeypatch.setattr(lc, "_plausible", lambda *a: True)
    lc.verifier = verifier = _Accepting()
    kf = lc.keyframes.pop()  # process appends it again
    records = lc.process(kf, pose)
    assert verifier.calls == calls and len(records) == calls and all(r.result.accepted for r in records)


def test_loops_are_spaced_by_travel_after_one_in_the_graph(closer):
    lc, _ = closer
    kf = lc.keyframes  # 2 m apart; the latest loop's query is keyframe 60
    lc.config = lc.config.model_copy(update={"min_loop_spacing_m": 5.0})
    assert not lc._spaced_out(kf[61])  # the loop is not in the graph: nothing to space from
    lc.last_loop.handle = 0
    lc.config = lc.config.model_copy(update={"min_loop_spacing_m": 0.0})
    assert not lc._spaced_out(kf[61])  # spacing 0: every keyframe is verified
    lc.config = lc.config.model_copy(update={"min_loop_spacing_m": 5.0})
    assert lc._spaced_out(kf[61]) and lc._spaced_out(kf[62])  # 2 m and 4 m after it
    assert not lc._spaced_out(kf[63])  # 6 m
    lc.last_loop.result.accepted = False  # overturned: the next keyframe looks for a loop again
    assert not lc._spaced_out(kf[61])


def test_a_candidate_seen_from_another_side_is_verified_within_the_spacing(closer):
    """Through a junction the earlier drive crossed, the query sees its match from another side than the
    latest loop did: spacing does not hold that candidate back, but a candidate along the loop's heading."""
    lc, pose = closer
    lc.last_loop.handle = 0
    lc.config = lc.config.model_copy(update={"min_loop_spacing_m": 5.0, "min_loop_spacing_turn_deg": 30.0})
    kf = lc.keyframes
    poses = {k: pose(k) for k in range(70)}
    poses[60] = poses[5] @ lc.last_loop.result.T_match_query  # the loop: q 60 nearly along match 5
    poses[61] = poses[60] @ make(np.eye(3), [2.0, 0.0, 0.0])
    assert lc._spaced_out(kf[61], kf[6], poses.__getitem__)  # relative heading as the loop's (~0.05 rad apart)
    poses[8] = poses[61] @ make(rot_z(np.radians(80.0)), [0.5, 1.0, 0.0])  # the earlier drive turned here
    assert not lc._spaced_out(kf[61], kf[8], poses.__getitem__)
    lc.config = lc.config.model_copy(update={"min_loop_spacing_turn_deg": 90.0})
    assert lc._spaced_out(kf[61], kf[8], poses.__getitem__)
    assert lc._spaced_out(kf[61])  # no candidate: spaced out as before


def test_the_score_is_the_rescored_distance_and_verification_goes_by_the_distance(closer, monkeypatch):
    """The descriptor's rescore gives the recorded top-1 and each verified candidate its score; what
    is verified still goes by the ranking distance against max_distance: a candidate rescored over
    it is verified, one whose distance is over it is not (nor rescored)."""
    from loopclosure.types import LoopCandidate

    lc, pose = closer
    lc.config = lc.config.model_copy(update={"max_verifications": 3, "max_accepted": None})
    lc.max_distance = 1.0
    cands = [LoopCandidate(query=69, match=m, distance=d, yaw=0.0) for m, d in ((10, 0.5), (11, 0.6), (12, 1.1))]
    extra = {10: 0.7, 11: 0.1, 12: 0.0}  # what each one's rescore adds
    rescored, recorded = [], []
    monkeypatch.setattr(lc.descriptor, "describe", lambda local_map: None)
    monkeypatch.setattr(lc.descriptor, "rescore", lambda q, m, d, yaw: rescored.append(m) or d + extra[m], raising=False)
    monkeypatch.setattr(lc.index, "query", lambda *a: list(cands))
    monkeypatch.setattr(lc.index, "add", lambda *a, **k: None)
    monkeypatch.setattr(lc.index, "description", lambda keyframe_id: keyframe_id)
    monkeypatch.setattr(lc, "_record_query", lambda kf, c, score: recorded.append((c[0].match, score(c[0]))))
    monkeypatch.setattr(lc, "_plausible", lambda *a: True)
    lc.verifier = verifier = _Accepting()
    kf = lc.keyframes.pop()
    records = lc.process(kf, pose)
    assert recorded == [(10, pytest.approx(1.2))]
    assert [r.match for r in records] == [10, 11] and verifier.calls == 2
    assert [r.distance for r in records] == [pytest.approx(1.2), pytest.approx(0.7)]
    assert rescored == [10, 11]  # once each; 12 (distance over max_distance) never


class _ShiftedDescriptor:
    """Stands in for pse-match-sc: keyframe k's 'description' is k; its distance from the
    query's to keyframe k is `dists[k]` (from its own origin; the candidates carry the origin the
    index saw the query best from)."""

    shifts_m = (3.0, 6.0)

    def __init__(self, dists: dict):
        self.dists = dists

    def distance(self, query, match, own=False):
        assert own  # a replacement is compared from its own origin
        return self.dists[match], 0.1


class _Index:
    def __init__(self, eligible: np.ndarray):
        self.mask = eligible

    def eligible(self, keyframe_id, stamp):
        return self.mask

    def description(self, keyframe_id):
        return keyframe_id


def test_a_candidate_matched_from_a_shifted_origin_brings_in_the_keyframe_nearest_that_origin():
    """A drive along x, a keyframe every 2 m, each facing +x. Keyframe 10 matched from 6 m ahead
    of it brings in keyframe 13 (6 m on) with its own distance, and keeps its own-origin
    distance; one matched from its own origin stays as it is; the nearest keyframe that is not
    eligible is passed over for the next; two candidates that end at the same keyframe leave one,
    the nearer; the list is sorted by distance."""
    from loopclosure.types import LoopCandidate

    lc = LoopCloser(LoopClosureConfig(descriptor="scan-context"), VerificationConfig(), StageTimer())
    poses = [make(np.eye(3), [2.0 * k, 0.0, 0.0]) for k in range(40)]
    lc.keyframes = [Keyframe(k, 3 * k, 0.3 * k, poses[k], travelled=2.0 * k) for k in range(40)]
    query = lc.keyframes[39]
    dists = {k: 0.5 + 0.01 * k for k in range(40)}
    lc.descriptor = _ShiftedDescriptor(dists)
    offsets = {10: 6.0, 20: -4.0, 30: 6.0}
    mask = np.ones(40, bool)
    mask[18] = False  # 20 - 4 m: keyframe 18, not eligible; 17 and 19 are 2 m from the point
    lc.index = _Index(mask)
    cands = [LoopCandidate(39, m, d, 0.0, offsets.get(m, 0.0))
             for m, d in ((10, 0.2), (5, 0.3), (20, 0.35), (13, 0.9), (30, 0.4))]
    out = lc._nearest_along(query, 39, cands, lambda k: poses[k], None)
    got = {c.match: c.distance for c in out}
    assert got[13] == pytest.approx(dists[13])  # brought in by 10, its own distance (the 0.9 duplicate dropped)
    assert got[10] == pytest.approx(dists[10]) and got[20] == pytest.approx(dists[20])  # own origins now
    assert got[5] == 0.3  # matched from its own origin: kept as it is
    assert set(got) & {17, 19} and 18 not in got
    assert got[33] == pytest.approx(dists[33]) and got[30] == pytest.approx(dists[30])
    assert [c.distance for c in out] == sorted(c.distance for c in out)
    assert len(out) == len(got)
    # a descriptor without shifts leaves the candidates alone
    lc.descriptor = object()
    assert lc._nearest_along(query, 39, cands, lambda k: poses[k], None) == cands
