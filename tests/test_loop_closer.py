"""LoopCloser: which candidates start ICP from a loop carried over (loop_closure.chain_keyframes)."""
from __future__ import annotations

import numpy as np
import pytest

from slam.config import LoopClosureConfig, VerificationConfig
from slam.geometry import make, pose_error, rot_z
from slam.keyframes import Keyframe
from slam.loop_closer import LoopCloser, LoopRecord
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
