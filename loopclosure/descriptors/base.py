"""The descriptor registry (slam.registry: name -> module); the protocol and `Description` are in loopclosure.types.

A descriptor turns a keyframe's local map into a fixed-size float32 vector plus whatever it needs
for a finer comparison. Retrieval uses `key` (Euclidean nearest neighbours); `distance` re-ranks
and may estimate the relative yaw.
"""
from __future__ import annotations

from loopclosure.types import Descriptor
from slam.registry import Registry

_REGISTRY: Registry[Descriptor] = Registry("descriptor", {
    "pse-match": "loopclosure.descriptors.pse_match:PSEMatch",
    "scan-context": "loopclosure.descriptors.scan_context:ScanContext",
    "m2dp": "loopclosure.descriptors.m2dp:M2dp",
    "fast-histogram": "loopclosure.descriptors.fast_histogram:FastHistogram",
    "pse-match-sc": "loopclosure.descriptors.fused:PseMatchScanContext",
})


def available() -> list[str]:
    return _REGISTRY.names()


def get_descriptor(name: str, **params) -> Descriptor:
    """Build the descriptor registered as `name` with its config parameters; raises on unknown names."""
    return _REGISTRY.build(name, **params)
