"""Descriptor index: propose loop candidates among older keyframes.

Retrieval is exact Euclidean nearest neighbours on `Description.key` over the eligible history:
a faiss flat L2 index when faiss is installed (keys enter it in batches, entries added since are
scanned by brute force), else numpy brute force. The top `num_candidates` are re-ranked by the
descriptor's own `distance`, which may also estimate the relative yaw (a descriptor with virtual
origins, pse-match-sc, gives the origin too: `distance_along`, `LoopCandidate.offset_m`). Keys, ids
and stamps live in preallocated arrays that double when full, so a query costs O(history)
arithmetic and no copies.
"""
from __future__ import annotations

import logging

import numpy as np

from loopclosure.types import Description, Descriptor, LoopCandidate

logger = logging.getLogger(__name__)
BACKENDS = ("auto", "faiss", "numpy")


def _import_faiss():
    try:
        import faiss
    except ImportError:
        return None
    return faiss


class DescriptorIndex:
    """History of keyframe descriptions, searched with an exclusion window.

    descriptor: the Descriptor that made the descriptions (its `distance` re-ranks).
    num_candidates: how many key nearest neighbours are re-ranked and returned at most.
    exclusion_keyframes: an entry is eligible only if query_id - entry_id > this (ids are keyframe
        indices, increasing).
    exclusion_seconds: an entry is eligible only if query_stamp - entry_stamp >= this (seconds).
    max_distance: candidates with a re-ranked distance above this are dropped (None keeps all).
    rebuild_every: eligible keys enter the faiss index once this many are waiting (brute force
        over them until then); unused by the numpy backend.
    backend: "faiss", "numpy" (brute force), or "auto" (faiss when it can be imported).
    num_candidates and the exclusion window have no default: the config (LoopClosureConfig) sets them.
    """

    def __init__(
        self,
        descriptor: Descriptor,
        num_candidates: int,
        exclusion_keyframes: int,
        exclusion_seconds: float,
        max_distance: float | None = None,
        rebuild_every: int = 100,
        backend: str = "auto",
    ):
        if backend not in BACKENDS:
            raise ValueError(f"unknown index backend {backend!r}; one of {BACKENDS}")
        self.descriptor = descriptor
        self.num_candidates = max(1, int(num_candidates))
        self.exclusion_keyframes = int(exclusion_keyframes)
        self.exclusion_seconds = float(exclusion_seconds)
        self.max_distance = max_distance
        self.rebuild_every = max(1, int(rebuild_every))
        self._faiss = None if backend == "numpy" else _import_faiss()
        if backend == "faiss" and self._faiss is None:
            from slam.errors import DependencyError

            raise DependencyError("the faiss index backend needs faiss: pip install faiss-cpu")
        self.backend = "faiss" if self._faiss is not None else "numpy"
        self._n = 0
        self._ids = np.zeros(0, dtype=np.int64)
        self._stamps = np.zeros(0, dtype=np.float64)
        self._always = np.zeros(0, dtype=bool)
        self._keys = np.zeros((0, 0), dtype=np.float32)
        self._sqnorms = np.zeros(0, dtype=np.float32)
        self._descriptions: list[Description] = []
        self._position: dict[int, int] = {}  # keyframe id -> entry
        self._flat = None  # faiss.IndexFlatL2 holding entries [0, self._flat.ntotal)

    def __len__(self) -> int:
        return self._n

    def _key(self, description: Description) -> np.ndarray:
        """The key searched: the descriptor's `index_key` where it has one, else the description's key."""
        index_key = getattr(self.descriptor, "index_key", None)
        key = description.key if index_key is None else index_key(description)
        return np.asarray(key, dtype=np.float32).ravel()

    def add(self, keyframe_id: int, stamp: float, description: Description, always_eligible: bool = False) -> None:
        """Insert one keyframe's description; stamp in seconds. always_eligible: every query may
        match it, whatever the exclusion window (a saved map's keyframes, added before the run's)."""
        key = self._key(description)
        if self._n and key.size != self._keys.shape[1]:
            from slam.errors import ConfigError

            raise ConfigError(f"descriptor key of size {key.size} != index key size {self._keys.shape[1]}")
        if self._n == len(self._ids):
            self._grow(key.size)
        i = self._n
        self._ids[i], self._stamps[i], self._always[i] = int(keyframe_id), float(stamp), bool(always_eligible)
        self._keys[i] = key
        self._sqnorms[i] = float(key @ key)
        self._descriptions.append(description)
        self._position[int(keyframe_id)] = i
        self._n += 1

    def _grow(self, dim: int) -> None:
        cap = max(64, 2 * len(self._ids))
        n = self._n

        def grown(a: np.ndarray, shape: tuple) -> np.ndarray:
            out = np.zeros(shape, dtype=a.dtype)
            out[:n] = a[:n]
            return out

        self._ids, self._stamps = grown(self._ids, (cap,)), grown(self._stamps, (cap,))
        self._always, self._sqnorms = grown(self._always, (cap,)), grown(self._sqnorms, (cap,))
        self._keys = grown(self._keys if n else np.zeros((0, dim), np.float32), (cap, dim))

    def descriptions(self) -> list[Description]:
        """Every stored description, in insertion order."""
        return list(self._descriptions)

    def description(self, keyframe_id: int) -> Description:
        """The stored description of keyframe `keyframe_id`."""
        return self._descriptions[self._position[int(keyframe_id)]]

    def eligible(self, keyframe_id: int, stamp: float) -> np.ndarray:
        """(len,) bool: which stored entries a query by `keyframe_id` at `stamp` (s) may match."""
        n = self._n
        recent = (keyframe_id - self._ids[:n] > self.exclusion_keyframes) & (stamp - self._stamps[:n] >= self.exclusion_seconds)
        return recent | self._always[:n]

    def _brute(self, key: np.ndarray, idx: np.ndarray | slice, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(squared distances, entry indices) of the k nearest keys among entries `idx`, nearest first.

        Ranks by |x|^2 - 2 x.q (one matrix-vector product), then recomputes exact distances of a
        margin of the best so the k kept match an exact search."""
        keys = self._keys[idx]
        if isinstance(idx, slice):
            idx = np.arange(idx.start, idx.stop)
        score = self._sqnorms[idx] - 2.0 * (keys @ key)
        m = min(len(idx), 2 * k + 8)
        best = np.argpartition(score, m - 1)[:m] if m < len(idx) else np.arange(len(idx))
        d2 = ((keys[best] - key) ** 2).sum(axis=1)
        order = np.argsort(d2, kind="stable")[:k]
        return d2[order], idx[best[order]]

    def _faiss_prefix(self, key: np.ndarray, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """k nearest among entries [0, n), n >= what the flat index holds: faiss part plus tail."""
        if self._flat is None:
            self._flat = self._faiss.IndexFlatL2(self._keys.shape[1])
        held = self._flat.ntotal
        if n - held >= self.rebuild_every:
            self._flat.add(self._keys[held:n])
            held = n
            logger.debug("descriptor index: faiss holds %d entries", held)
        parts_d, parts_i = [], []
        if held:
            d, i = self._flat.search(key[None], min(k, held))
            parts_d.append(d[0]), parts_i.append(i[0])
        if n > held:
            d, i = self._brute(key, slice(held, n), k)
            parts_d.append(d), parts_i.append(i)
        d, i = np.concatenate(parts_d), np.concatenate(parts_i).astype(np.int64)
        order = np.argsort(d, kind="stable")[:k]
        return d[order], i[order]

    def _nearest(self, key: np.ndarray, mask: np.ndarray, k: int) -> np.ndarray:
        """Indices of the k nearest eligible keys, nearest first."""
        n = int(mask.sum())
        if not mask[:n].all():  # entries arrive in time order, so the eligible ones are usually a prefix
            return self._brute(key, np.flatnonzero(mask), k)[1]
        if self._faiss is not None and (self._flat is None or n >= self._flat.ntotal):
            return self._faiss_prefix(key, n, k)[1]
        return self._brute(key, slice(0, n), k)[1]

    def query(self, keyframe_id: int, stamp: float, description: Description) -> list[LoopCandidate]:
        """Loop candidates for keyframe `keyframe_id` at `stamp` (s), nearest first; [] if none eligible."""
        if not self._n:
            return []
        mask = self.eligible(keyframe_id, stamp)
        if not mask.any():
            return []
        key = self._key(description)
        along = getattr(self.descriptor, "distance_along", None)  # descriptors with virtual origins
        candidates = []
        for i in self._nearest(key, mask, self.num_candidates):
            if along is not None:
                dist, yaw, offset = along(description, self._descriptions[i])
            else:
                (dist, yaw), offset = self.descriptor.distance(description, self._descriptions[i]), 0.0
            if self.max_distance is None or dist <= self.max_distance:
                candidates.append(LoopCandidate(query=int(keyframe_id), match=int(self._ids[i]),
                                                distance=float(dist), yaw=yaw, offset_m=float(offset)))
        candidates.sort(key=lambda c: c.distance)
        return candidates
