"""Place sets: projected local maps with their ground-truth positions, and tuple mining from them.

A `PlaceSet` holds the semantic spherical grids of one world (or sequence): every map has a
position in the plane, a pass (traversal) id and a place id; the maps of a drive (a sequence's
keyframes) also have the distance travelled to them. Positives of a map are maps of the same set
within `positive_m`, negatives are those beyond `negative_m` (ground truth, in metres); on a drive,
a positive must also be `min_travel_gap_m` of travel away (a revisit, not the next keyframe, whose
map shares most of its scans).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from loopclosure.projection import spherical_projection
from loopclosure.semantics.base import Segmenter
from loopclosure.types import LocalMap


@dataclass
class PlaceSet:
    """grids (M, A, 2, n, n) float16, xy (M, 2) float32 metres, pass_id (M,), place_id (M,);
    travel (M,) metres driven to each map along one drive, or None (maps not from one drive)."""

    name: str
    grids: np.ndarray
    xy: np.ndarray
    pass_id: np.ndarray
    place_id: np.ndarray
    travel: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xy)

    def subset(self, keep: np.ndarray) -> PlaceSet:
        return PlaceSet(self.name, self.grids[keep], self.xy[keep], self.pass_id[keep], self.place_id[keep],
                        None if self.travel is None else self.travel[keep])

    def distances(self) -> np.ndarray:
        """(M, M) ground-truth distances between the maps, metres."""
        return np.linalg.norm(self.xy[:, None] - self.xy[None], axis=-1)


def project_maps(maps: Sequence[LocalMap], segmenter: Segmenter, n: int, max_range: float, zoom: float,
                 progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """(M, 3, 2, n, n) float16 grids of local maps, attributes from `segmenter`."""
    out = np.zeros((len(maps), 3, 2, n, n), dtype=np.float16)
    for k, m in enumerate(maps):
        attributes = segmenter.segment(m.points, m.labels, view=m.segmenter_view())
        out[k] = spherical_projection(m.points, attributes, n=n, max_range=max_range, zoom=zoom)
        if progress is not None:
            progress(k + 1, len(maps))
    return out


class TupleMiner:
    """Draws training tuples (anchor, positive, hard negatives) from one place set.

    Hard negatives are the maps beyond negative_m that the current network puts nearest to the
    anchor (`refresh` with fresh descriptors); before the first refresh they are random.
    """

    def __init__(self, places: PlaceSet, positive_m: float, negative_m: float, rng: np.random.Generator,
                 hard_pool: int = 10, min_travel_gap_m: float = 0.0):
        self.places, self.rng, self.hard_pool = places, rng, hard_pool
        d = places.distances()
        self.negative_mask = d > negative_m
        positive = d < positive_m
        if places.travel is not None:  # on a drive: revisits only
            positive &= np.abs(places.travel[:, None] - places.travel[None]) >= min_travel_gap_m
        np.fill_diagonal(positive, False)
        self.positives = [np.flatnonzero(row) for row in positive]
        self.anchors = np.array([k for k, p in enumerate(self.positives) if len(p)], dtype=np.int64)
        self.hard: list[np.ndarray] | None = None

    def refresh(self, descriptors: np.ndarray) -> None:
        """Remember the hard_pool nearest true negatives of every map under `descriptors` (M, D)."""
        d = np.sum((descriptors[:, None] - descriptors[None]) ** 2, axis=-1)
        d[~self.negative_mask] = np.inf
        self.hard = [row[np.argsort(d[k, row])[: self.hard_pool]] if len(row := np.flatnonzero(self.negative_mask[k]))
                     else row for k in range(len(d))]

    def sample(self, batch: int, negatives: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(anchors (B,), positives (B,), hard negatives (B, negatives)) map indices."""
        if len(self.anchors) == 0:
            raise ValueError(f"place set {self.places.name!r} has no map with a positive")
        a = self.rng.choice(self.anchors, size=batch, replace=len(self.anchors) < batch)
        p = np.array([self.rng.choice(self.positives[k]) for k in a])
        n = np.zeros((batch, negatives), dtype=np.int64)
        for i, k in enumerate(a):
            pool = self.hard[k] if self.hard is not None and len(self.hard[k]) else np.flatnonzero(self.negative_mask[k])
            if len(pool) == 0:
                pool = np.array([k])  # no negative at all: a harmless self entry, masked in the loss
            n[i] = self.rng.choice(pool, size=negatives, replace=len(pool) < negatives)
        return a, p, n
