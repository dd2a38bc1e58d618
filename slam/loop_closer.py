"""Loop closing for keyframes: describe, retrieve candidates, verify them with ICP."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from loopclosure.descriptors import get_descriptor
from loopclosure.index import DescriptorIndex
from loopclosure.types import LoopCandidate
from slam.config import LoopClosureConfig, VerificationConfig
from slam.keyframes import Keyframe
from slam.timing import StageTimer
from verification.initial_guess import graph_guess, initial_guesses
from verification.types import VerificationResult
from verification.verifier import get_verifier

logger = logging.getLogger(__name__)


@dataclass
class LoopRecord:
    """One verified candidate: keyframe ids, their scan indices, the descriptor distance, the outcome."""

    query: int
    match: int
    query_scan: int
    match_scan: int
    distance: float
    result: VerificationResult


@dataclass
class RetrievalRecord:
    """Top-1 retrieval of one keyframe query (for loop precision/recall), scan indices."""

    query_scan: int
    match_scan: int
    distance: float
    eligible_upto_scan: int  # scans <= this one were searchable (-1: none)


def descriptor_params(config: LoopClosureConfig) -> dict:
    """The config section of the chosen descriptor as keyword arguments (empty if it has none)."""
    section = getattr(config, config.descriptor.replace("-", "_"), None)
    return {} if section is None else section.model_dump()


class LoopCloser:
    """Keeps one description per keyframe; proposes and verifies loops for each new keyframe."""

    def __init__(self, loop: LoopClosureConfig, verification: VerificationConfig, timer: StageTimer):
        self.config = loop
        self.descriptor = get_descriptor(loop.descriptor, **descriptor_params(loop))
        self.max_distance = (loop.max_descriptor_distance if loop.max_descriptor_distance is not None
                             else getattr(self.descriptor, "default_max_distance", np.inf))
        self.index = DescriptorIndex(self.descriptor, num_candidates=loop.num_candidates,
                                     exclusion_keyframes=loop.exclusion_keyframes,
                                     exclusion_seconds=loop.exclusion_seconds)
        self.verifier = get_verifier(verification)
        self.timer = timer
        self.keyframes: list[Keyframe] = []
        self.queries: list[RetrievalRecord] = []

    def process(self, kf: Keyframe, graph_pose) -> list[LoopRecord]:
        """Describe `kf`, query older keyframes, verify the best candidates.

        graph_pose(id) -> current (4,4) estimate of a keyframe's pose, for the initial guess.
        """
        with self.timer("descriptor"):
            description = self.descriptor.describe(kf.local_map)
        with self.timer("retrieval"):
            candidates = self.index.query(kf.id, kf.stamp, description)
        self._record_query(kf, candidates)
        self.index.add(kf.id, kf.stamp, description)
        self.keyframes.append(kf)
        records = []
        for cand in candidates[: self.config.max_verifications]:
            if cand.distance > self.max_distance:
                break
            records.append(self._verify(kf, cand, graph_pose))
        return records

    def _verify(self, kf: Keyframe, cand: LoopCandidate, graph_pose) -> LoopRecord:
        match = self.keyframes[cand.match]
        T_guess = graph_guess(graph_pose(kf.id), graph_pose(match.id))
        with self.timer("verification"):
            result = self.verifier.verify(kf.local_map, match.local_map, initial_guesses(T_guess, cand.yaw),
                                          keys=(kf.id, match.id))
        logger.debug("loop %d->%d d=%.3f: %s", kf.id, match.id, cand.distance, result.reason)
        return LoopRecord(kf.id, match.id, kf.scan, match.scan, cand.distance, result)

    def _record_query(self, kf: Keyframe, candidates: list[LoopCandidate]) -> None:
        eligible = np.flatnonzero(self.index.eligible(kf.id, kf.stamp))
        upto = self.keyframes[eligible[-1]].scan if eligible.size else -1
        if candidates:
            best = candidates[0]
            self.queries.append(RetrievalRecord(kf.scan, self.keyframes[best.match].scan, best.distance, upto))
        elif upto >= 0:
            self.queries.append(RetrievalRecord(kf.scan, -1, float("inf"), upto))
