"""Descriptor index: propose loop candidates among older keyframes.

Retrieval is Euclidean nearest neighbours on `Description.key` (a scipy cKDTree over the eligible
history, rebuilt lazily, plus brute force over entries added since), then the top `num_candidates`
are re-ranked by the descriptor's own `distance`, which may also estimate the relative yaw.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from loopclosure.descriptors.base import Description, Descriptor
from loopclosure.types import LoopCandidate

logger = logging.getLogger(__name__)


class DescriptorIndex:
    """History of keyframe descriptions, searched with an exclusion window.

    descriptor: the Descriptor that made the descriptions (its `distance` re-ranks).
    num_candidates: how many key nearest neighbours are re-ranked and returned at most.
    exclusion_keyframes: an entry is eligible only if query_id - entry_id > this (ids are keyframe
        indices, increasing).
    exclusion_seconds: an entry is eligible only if query_stamp - entry_stamp >= this (seconds).
    max_distance: candidates with a re-ranked distance above this are dropped (None keeps all).
    rebuild_every: the KD-tree is rebuilt once this many eligible entries are not in it yet.
    """

    def __init__(
        self,
        descriptor: Descriptor,
        num_candidates: int = 10,
        exclusion_keyframes: int = 50,
        exclusion_seconds: float = 30.0,
        max_distance: float | None = None,
        rebuild_every: int = 100,
    ):
        self.descriptor = descriptor
        self.num_candidates = max(1, int(num_candidates))
        self.exclusion_keyframes = int(exclusion_keyframes)
        self.exclusion_seconds = float(exclusion_seconds)
        self.max_distance = max_distance
        self.rebuild_every = max(1, int(rebuild_every))
        self._ids: list[int] = []
        self._stamps: list[float] = []
        self._keys: list[np.ndarray] = []
        self._descriptions: list[Description] = []
        self._always: list[bool] = []
        self._key_array = np.zeros((0, 0), dtype=np.float32)
        self._tree: cKDTree | None = None
        self._tree_size = 0  # the tree holds entries [0, _tree_size)

    def __len__(self) -> int:
        return len(self._ids)

    def add(self, keyframe_id: int, stamp: float, description: Description, always_eligible: bool = False) -> None:
        """Insert one keyframe's description; stamp in seconds. always_eligible: every query may
        match it, whatever the exclusion window (a saved map's keyframes, added before the run's)."""
        key = np.asarray(description.key, dtype=np.float32).ravel()
        if self._keys and key.shape != self._keys[0].shape:
            from slam.errors import ConfigError

            raise ConfigError(f"descriptor key of size {key.size} != index key size {self._keys[0].size}")
        self._ids.append(int(keyframe_id))
        self._stamps.append(float(stamp))
        self._keys.append(key)
        self._descriptions.append(description)
        self._always.append(bool(always_eligible))

    def descriptions(self) -> list[Description]:
        """Every stored description, in insertion order."""
        return list(self._descriptions)

    def eligible(self, keyframe_id: int, stamp: float) -> np.ndarray:
        """(len,) bool: which stored entries a query by `keyframe_id` at `stamp` (s) may match."""
        ids = np.asarray(self._ids)
        stamps = np.asarray(self._stamps)
        recent = (keyframe_id - ids > self.exclusion_keyframes) & (stamp - stamps >= self.exclusion_seconds)
        return recent | np.asarray(self._always, dtype=bool)

    def _keys_upto(self, n: int) -> np.ndarray:
        if len(self._key_array) < n:
            self._key_array = np.stack(self._keys)
        return self._key_array[:n]

    def _nearest_prefix(self, key: np.ndarray, n: int, k: int) -> np.ndarray:
        """Indices of the k nearest keys among entries [0, n): KD-tree part plus brute-force tail."""
        if n - self._tree_size >= self.rebuild_every or n < self._tree_size:
            self._tree = cKDTree(self._keys_upto(n))
            self._tree_size = n
            logger.debug("descriptor index: KD-tree rebuilt over %d entries", n)
        found: list[tuple[float, int]] = []
        if self._tree is not None and self._tree_size > 0:
            dist, idx = self._tree.query(key, k=min(k, self._tree_size))
            found += list(zip(np.atleast_1d(dist).tolist(), np.atleast_1d(idx).tolist()))
        if n > self._tree_size:
            tail = self._keys_upto(n)[self._tree_size : n]
            d = np.linalg.norm(tail - key, axis=1)
            found += list(zip(d.tolist(), (np.arange(self._tree_size, n)).tolist()))
        found.sort()
        return np.array([i for _, i in found[:k]], dtype=np.int64)

    def _nearest(self, key: np.ndarray, mask: np.ndarray, k: int) -> np.ndarray:
        n = int(mask.sum())
        if mask[:n].all():  # entries arrive in time order, so the eligible ones are a prefix
            return self._nearest_prefix(key, n, k)
        idx = np.flatnonzero(mask)
        d = np.linalg.norm(self._keys_upto(len(mask))[idx] - key, axis=1)
        return idx[np.argsort(d)[:k]]

    def query(self, keyframe_id: int, stamp: float, description: Description) -> list[LoopCandidate]:
        """Loop candidates for keyframe `keyframe_id` at `stamp` (s), nearest first; [] if none eligible."""
        if not self._ids:
            return []
        mask = self.eligible(keyframe_id, stamp)
        if not mask.any():
            return []
        key = np.asarray(description.key, dtype=np.float32).ravel()
        candidates = []
        for i in self._nearest(key, mask, self.num_candidates):
            dist, yaw = self.descriptor.distance(description, self._descriptions[i])
            if self.max_distance is None or dist <= self.max_distance:
                candidates.append(LoopCandidate(query=int(keyframe_id), match=self._ids[i], distance=float(dist), yaw=yaw))
        candidates.sort(key=lambda c: c.distance)
        return candidates
