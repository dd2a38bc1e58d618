"""Verification results."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class VerificationResult:
    """Outcome of verifying one loop candidate.

    T_match_query: (4,4) measured pose of the query keyframe's sensor in the match keyframe's
        sensor frame (identity if registration failed).
    information: (6,6) information matrix of that measurement, rotation first then translation
        (GTSAM Pose3 tangent order).
    fitness: fraction of query points with a match-map neighbour within the inlier distance.
    rmse: RMS distance of those inliers, metres.
    overlap: voxel overlap of the two aligned maps, in [0, 1].
    reason: "accepted" or why it was rejected.
    """

    accepted: bool
    T_match_query: np.ndarray
    information: np.ndarray
    fitness: float
    rmse: float
    overlap: float
    reason: str
    initial_guess: str = ""
    extra: dict = field(default_factory=dict)
