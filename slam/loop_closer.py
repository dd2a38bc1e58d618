"""Loop closing for keyframes: describe, retrieve candidates, verify them with ICP."""
from __future__ import annotations

import logging

import numpy as np

from loopclosure.descriptors.base import get_descriptor
from loopclosure.index import DescriptorIndex
from loopclosure.types import LoopCandidate
from slam.config import LoopClosureConfig, VerificationConfig
from slam import geometry
from slam.geometry import pose_error
from slam.keyframes import Keyframe
from slam.loops import LoopRecord, RetrievalRecord
from slam.timing import StageTimer
from verification.initial_guess import chain_guess, graph_guess, initial_guesses
from verification.verifier import get_verifier

logger = logging.getLogger(__name__)


NEAREST_ALONG = 8  # keyframes either side of a match searched for the one nearest its shifted origin (~20 m)


def descriptor_params(config: LoopClosureConfig) -> dict:
    """The config section of the chosen descriptor as keyword arguments (empty if it has none)."""
    if config.descriptor == "pse-match-sc":  # the two descriptors' own sections
        return {"pse_match": config.pse_match.model_dump(), "scan_context": config.scan_context.model_dump(),
                **config.pse_match_sc.model_dump()}
    section = getattr(config, config.descriptor.replace("-", "_"), None)
    return {} if section is None else section.model_dump()


class LoopCloser:
    """Keeps one description per keyframe; proposes and verifies loops for each new keyframe."""

    def __init__(self, loop: LoopClosureConfig, verification: VerificationConfig, timer: StageTimer, verifier=None,
                 external: bool = False):
        """verifier: verifies candidates (`Verifier.verify`); default the one `verification` describes
        (external: for maps merged at an external odometry's poses, `external_covariance_scale`)."""
        self.config = loop
        self.descriptor = get_descriptor(loop.descriptor, **descriptor_params(loop))
        self.max_distance = (loop.max_descriptor_distance if loop.max_descriptor_distance is not None
                             else getattr(self.descriptor, "default_max_distance", np.inf))
        self.index = DescriptorIndex(self.descriptor, num_candidates=loop.num_candidates,
                                     exclusion_keyframes=loop.exclusion_keyframes,
                                     exclusion_seconds=loop.exclusion_seconds)
        self.verifier = verifier if verifier is not None else get_verifier(verification, external=external)
        self.timer = timer
        self.keyframes: list[Keyframe] = []  # position = keyframe id (a saved map's come first)
        self.queries: list[RetrievalRecord] = []
        self.first_id = 0  # ids below are a saved map's keyframes
        self.implausible = 0  # candidates skipped: farther in the graph than the odometry can drift
        self.last_loop: LoopRecord | None = None  # the latest accepted loop within this run (chain_guess)

    def add_map(self, session) -> None:
        """Make a saved session's keyframes (slam.session.Session) searchable by every query,
        whatever the time gap; they keep their ids 0..K-1, so this run's ids start at K."""
        if self.keyframes:
            raise RuntimeError("add_map must come before the first keyframe")
        for kf, description in zip(session.keyframes, session.descriptions):
            self.index.add(kf.id, kf.stamp, description, always_eligible=True)
            self.keyframes.append(kf)
        self.first_id = len(self.keyframes)

    def descriptions(self) -> list:
        """Descriptions of every keyframe, in id order (the saved map's first)."""
        return self.index.descriptions()

    def process(self, kf: Keyframe, graph_pose, same_frame=None) -> list[LoopRecord]:
        """Describe `kf`, query older keyframes, verify the best candidates.

        graph_pose(id) -> current (4,4) estimate of a keyframe's pose, for the initial guess.
        same_frame(id) -> whether that estimate is in the query's frame (False for a saved map's
        keyframe before the run is aligned to it: ICP then starts from the descriptor's yaw only).
        """
        with self.timer("descriptor"):
            description = self.descriptor.describe(kf.local_map)
        with self.timer("retrieval"):
            candidates = self._nearest_along(kf, description, self.index.query(kf.id, kf.stamp, description),
                                             graph_pose, same_frame)
        scores: dict[int, float] = {}

        def score(cand: LoopCandidate) -> float:
            if cand.match not in scores:
                with self.timer("retrieval"):
                    scores[cand.match] = self._score(description, cand)
            return scores[cand.match]

        self._record_query(kf, candidates, score)
        self.index.add(kf.id, kf.stamp, description)
        self.keyframes.append(kf)
        records = []
        for cand in candidates:
            if cand.distance > self.max_distance or len(records) >= self.config.max_verifications:
                break
            if self._spaced_out(kf, self.keyframes[cand.match], graph_pose):
                continue
            if (self.config.max_accepted is not None
                    and sum(r.result.accepted for r in records) >= self.config.max_accepted):
                break
            if not self._plausible(kf, self.keyframes[cand.match], graph_pose, same_frame):
                self.implausible += 1
                continue
            rec = self._verify(kf, cand, score(cand), graph_pose, same_frame)
            records.append(rec)
            if rec.result.accepted and not rec.in_map:
                self.last_loop = rec
        return records

    def _nearest_along(self, kf: Keyframe, description, candidates: list[LoopCandidate], graph_pose,
                       same_frame) -> list[LoopCandidate]:
        """candidates ranked by their distance from their own origins, with the keyframes their
        shifted origins point at: a candidate the descriptor matched from a virtual origin o m
        along its heading (its `offset_m`: pse-match-sc's shifted Scan Context) keeps its distance
        from its own origin, and the keyframe of its drive (within NEAREST_ALONG keyframes of it,
        eligible, this run's) nearest in the graph to that point joins with its own; nearest
        first, one per keyframe. A SLAM database holds a keyframe every few metres, so the one
        nearest the query should win on its own view, not a neighbour seen from a shifted one
        (the loop then overlaps more, and retrieval's top-1 is the nearest keyframe); the shifts
        still bring in a keyframe the query's search did not reach. A candidate matched from an
        origin across its heading (`sc_lateral_m`: the other lane) keeps that distance: its drive
        has no keyframe nearer that origin (a drive runs along the road)."""
        if not getattr(self.descriptor, "shifts_m", ()) or graph_pose is None or not candidates:
            return candidates
        eligible = self.index.eligible(kf.id, kf.stamp)
        out: dict[int, LoopCandidate] = {}

        def own(match: int) -> LoopCandidate:
            dist, yaw = self.descriptor.distance(description, self.index.description(match), own=True)
            return LoopCandidate(query=kf.id, match=int(match), distance=float(dist), yaw=yaw)

        for cand in candidates:
            offset = cand.offset_m
            found = [cand]
            if offset != 0.0:
                found = [own(cand.match)]
                if cand.match >= self.first_id and (same_frame is None or same_frame(cand.match)):
                    target = graph_pose(cand.match) @ np.array([offset, 0.0, 0.0, 1.0])
                    near = [i for i in range(max(self.first_id, cand.match - NEAREST_ALONG),
                                             min(len(eligible), cand.match + NEAREST_ALONG + 1)) if eligible[i]]
                    best = min(near, key=lambda i: float(np.linalg.norm(graph_pose(i)[:3, 3] - target[:3])))
                    if best != cand.match and best not in out:
                        found.append(own(best))
            for c in found:
                if c.match not in out or c.distance < out[c.match].distance:
                    out[c.match] = c
        return sorted(out.values(), key=lambda c: c.distance)

    def _score(self, description, cand: LoopCandidate) -> float:
        """The candidate's score as the run reports it (retrieval.csv, loops.csv): its distance
        after the descriptor's `rescore` where it has one (pse-match-sc's bird's-eye-view check),
        else the distance. Which candidates are verified still goes by the ranking's distance
        (max_descriptor_distance): a threshold on the rescored one lost true loops (docs/results.md
        section 23)."""
        rescore = getattr(self.descriptor, "rescore", None)
        if rescore is None:
            return cand.distance
        return float(rescore(description, self.index.description(cand.match), cand.distance, cand.yaw))

    def _spaced_out(self, kf: Keyframe, match: Keyframe | None = None, graph_pose=None) -> bool:
        """Whether `kf` is nearer than `min_loop_spacing_m` of travel after the query of the latest
        accepted loop that is still in the graph (its handle is set): no verification then. With a
        candidate `match` and graph_pose(id) -> (4,4): not when the candidate sees its place from
        another side than that loop did (relative heading, query in match, off by at least
        min_loop_spacing_turn_deg), as through a junction the earlier drive crossed."""
        loop, spacing = self.last_loop, self.config.min_loop_spacing_m
        if spacing <= 0 or loop is None or loop.handle is None or not loop.result.accepted:
            return False
        if kf.travelled - self.keyframes[loop.query].travelled >= spacing:
            return False
        if match is None or graph_pose is None:
            return True

        def heading(q: int, m: int) -> float:
            return geometry.yaw_of(geometry.inv(graph_pose(m)) @ graph_pose(q))

        turn = np.degrees(abs(np.angle(np.exp(1j * (heading(kf.id, match.id) - heading(loop.query, loop.match))))))
        return turn < self.config.min_loop_spacing_turn_deg

    def _chained(self, kf: Keyframe, match: Keyframe, graph_pose) -> np.ndarray | None:
        """T_match_query carried over from the latest accepted loop (`chain_guess`) when it is
        near in both keyframe sequences (chain_keyframes) and still trusted: accepted by ICP in
        this query, or in the graph (the pipeline sets its handle) for an earlier one. None otherwise."""
        loop, k = self.last_loop, self.config.chain_keyframes
        if (k == 0 or loop is None or match.id < self.first_id or kf.id - loop.query > k
                or abs(match.id - loop.match) > k or not loop.result.accepted
                or (loop.query != kf.id and loop.handle is None)):
            return None
        return chain_guess(loop.result.T_match_query, graph_pose(loop.query), graph_pose(loop.match),
                           graph_pose(kf.id), graph_pose(match.id))

    def _plausible(self, kf: Keyframe, match: Keyframe, graph_pose, same_frame) -> bool:
        """Whether the graph puts the two keyframes near enough for the odometry's drift to
        explain the gap: distance <= max_drift_m + max_drift_fraction * path length between them.
        Always True for a saved map's keyframe before alignment (frames unknown)."""
        if same_frame is not None and not same_frame(match.id):
            return True
        gap = float(np.linalg.norm(graph_pose(kf.id)[:3, 3] - graph_pose(match.id)[:3, 3]))
        path = abs(kf.travelled - match.travelled) if match.id >= self.first_id else kf.travelled
        return gap <= self.config.max_drift_m + self.config.max_drift_fraction * path

    def _verify(self, kf: Keyframe, cand: LoopCandidate, score: float, graph_pose, same_frame) -> LoopRecord:
        match = self.keyframes[cand.match]
        known = same_frame is None or same_frame(match.id)
        T_guess = graph_guess(graph_pose(kf.id), graph_pose(match.id)) if known else None
        chained = self._chained(kf, match, graph_pose) if known else None
        if chained is not None and T_guess is not None:
            dt, dr = pose_error(chained, T_guess)
            if dt <= self.config.chain_agree_m and dr <= self.config.chain_agree_deg:
                # the graph already agrees with the loop: start from it, it weighs every loop and
                # the odometry, where one loop's error along a weak direction (a corridor) would
                # carry over into the next loops unchanged
                chained = T_guess
        with self.timer("verification"):
            result = self.verifier.verify(kf.local_map, match.local_map, initial_guesses(T_guess, cand.yaw, chained),
                                          keys=(kf.id, match.id))
        logger.debug("loop %d->%d d=%.3f, score %.3f: %s", kf.id, match.id, cand.distance, score, result.reason)
        return LoopRecord(kf.id, match.id, kf.scan, match.scan, score, result,
                          in_map=match.id < self.first_id)

    def _record_query(self, kf: Keyframe, candidates: list[LoopCandidate], score) -> None:
        """Top-1 retrieval within this run (loop precision/recall needs one ground-truth frame),
        with its `score(candidate)`."""
        eligible = np.flatnonzero(self.index.eligible(kf.id, kf.stamp))
        eligible = eligible[eligible >= self.first_id]
        candidates = [c for c in candidates if c.match >= self.first_id]
        upto = self.keyframes[eligible[-1]].scan if eligible.size else -1
        if candidates:
            best = candidates[0]
            self.queries.append(RetrievalRecord(kf.scan, self.keyframes[best.match].scan, score(best), upto))
        elif upto >= 0:
            self.queries.append(RetrievalRecord(kf.scan, -1, float("inf"), upto))
