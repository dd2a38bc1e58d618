"""What loop closing produces: a verified candidate (`LoopRecord`) and a top-1 retrieval (`RetrievalRecord`)."""
from __future__ import annotations

from dataclasses import dataclass

from verification.types import VerificationResult


@dataclass
class LoopRecord:
    """One verified candidate: keyframe ids, their scan indices, the descriptor distance, the outcome."""

    query: int
    match: int
    query_scan: int
    match_scan: int
    distance: float
    result: VerificationResult
    in_map: bool = False  # the match is a keyframe of a saved session (match_scan indexes its scans)
    injected: bool = False  # a wrong loop planted for testing (consistency.inject_outliers)
    chi2: float | None = None  # Mahalanobis distance^2 of the loop against the graph, when gated
    handle: int | None = None  # the loop's factor in the pose graph while it is there
    verified: bool = False  # ICP's verdict (result.accepted may be overturned by the consistency checks)

    def __post_init__(self):
        self.verified = bool(self.result.accepted)


@dataclass
class RetrievalRecord:
    """Top-1 retrieval of one keyframe query (for loop precision/recall), scan indices."""

    query_scan: int
    match_scan: int
    distance: float
    eligible_upto_scan: int  # scans <= this one were searchable (-1: none)
