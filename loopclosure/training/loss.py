"""The divergence loss of PSE-Match: LazyRot, LazyTriplet and the between-branch regulariser.

Distances are squared Euclidean distances between L2-normalised descriptors (0..4).
- LazyTriplet: max over negatives of [margin + d(a, p) - d(a, n)]_+ (the hardest negative counts).
- LazyRot: the same with the anchor turned by 0, 30, ..., 330 degrees (rolls of the azimuth axis of
  its grids), the worst rotation counting: max over rotations and negatives.
- Branch divergence: sum over pairs of branches of [margin - d(branch_i, branch_j)]_+ for every map,
  so that the branches learn different things.
Every term has its own weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class LossWeights:
    triplet: float = 1.0
    rot: float = 1.0
    branch: float = 0.1
    margin: float = 0.5
    branch_margin: float = 1.0


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., D) x (..., D) -> (...) squared Euclidean distances (broadcast)."""
    return ((a - b) ** 2).sum(-1)


def lazy_triplet(anchor: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float,
                 negative_mask: torch.Tensor | None = None) -> torch.Tensor:
    """anchor (B,D), positive (B,D), negatives (B,N,D) -> (B,) hardest-negative triplet hinge.

    negative_mask (B,N) bool keeps only real negatives (others never count)."""
    dp = squared_distances(anchor, positive)[:, None]
    dn = squared_distances(anchor[:, None], negatives)
    hinge = torch.relu(margin + dp - dn)
    if negative_mask is not None:
        hinge = hinge * negative_mask
    return hinge.max(dim=1).values


def lazy_rot(rotated: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float,
             negative_mask: torch.Tensor | None = None) -> torch.Tensor:
    """rotated (B,R,D) descriptors of the turned anchors -> (B,) worst rotation's lazy triplet."""
    b, r, d = rotated.shape
    per = lazy_triplet(rotated.reshape(b * r, d), positive.repeat_interleave(r, 0),
                       negatives.repeat_interleave(r, 0), margin,
                       None if negative_mask is None else negative_mask.repeat_interleave(r, 0))
    return per.reshape(b, r).max(dim=1).values


def branch_divergence(parts: torch.Tensor, margin: float) -> torch.Tensor:
    """parts (B,G,D) branch descriptors -> (B,) sum over branch pairs of [margin - d]_+."""
    g = parts.shape[1]
    i, j = torch.triu_indices(g, g, offset=1)
    return torch.relu(margin - squared_distances(parts[:, i], parts[:, j])).sum(-1)


def rotate_grids(grids: torch.Tensor, degrees: float) -> torch.Tensor:
    """Turn the sensor by `degrees` about its vertical axis: roll the azimuth (last) axis of the grids.

    Rounded to whole columns; the sphere is n columns around."""
    n = grids.shape[-1]
    return torch.roll(grids, int(round(degrees / 360.0 * n)) % n, dims=-1)
