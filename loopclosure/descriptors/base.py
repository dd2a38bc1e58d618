"""The descriptor protocol and its explicit registry.

A descriptor turns a keyframe's local map into a fixed-size float32 vector plus whatever it needs
for a finer comparison. Retrieval uses `key` (Euclidean nearest neighbours); `distance` re-ranks
and may estimate the relative yaw.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from loopclosure.registry import Registry
from loopclosure.types import LocalMap


@dataclass
class Description:
    """What a descriptor computes for one place.

    vector: (D,) float32 global descriptor, rows comparable by Euclidean distance (for `describe`).
    key: (K,) float32 retrieval key (may equal vector).
    extra: descriptor-specific data for `distance` (e.g. the full Scan Context matrix).
    """

    vector: np.ndarray
    key: np.ndarray
    extra: Any = None


@runtime_checkable
class Descriptor(Protocol):
    name: str

    def describe(self, local_map: LocalMap) -> Description: ...

    def distance(self, query: Description, match: Description) -> tuple[float, float | None]:
        """(distance, yaw in radians of the query sensor in the match sensor frame, or None)."""
        ...


_REGISTRY: Registry[Descriptor] = Registry("descriptor")
register = _REGISTRY.register


def available() -> list[str]:
    return _REGISTRY.names()


def get_descriptor(name: str, **params) -> Descriptor:
    """Build the descriptor registered as `name` with its config parameters; raises on unknown names."""
    return _REGISTRY.build(name, **params)
