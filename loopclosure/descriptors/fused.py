"""PSE-Match re-ranked with Scan Context ("pse-match-sc"): the semantic descriptor proposes, the
geometric one helps decide.

Retrieval searches a joint key: PSE-Match's key and Scan Context's ring key, each scaled to unit
length and concatenated, so a place either of them finds near comes up among the candidates.
`distance` re-ranks them by a weighted mean of the two distances, each divided by its own
descriptor's loop threshold (so 1.0 is "at both thresholds", and a match good for one and poor for
the other lands between); Scan Context's share `sc_weight` was chosen on the keyframe maps of a
SLAM run (`python -m slam.bench.fusion`; the figures: docs/results.md). Yaw: PSE-Match's azimuth-profile estimate, Scan Context's column shift when
PSE-Match has none. Both stay invariant to the sensor's heading.
"""
from __future__ import annotations

import numpy as np

from loopclosure.descriptors.pse_match import PSEMatch
from loopclosure.descriptors.scan_context import ScanContext
from loopclosure.types import Description, LocalMap


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return (v / n).astype(np.float32) if n > 0 else np.zeros_like(v, dtype=np.float32)


class PseMatchScanContext:
    """pse_match, scan_context: the parameters of each (the config's loop_closure.pse_match and
    loop_closure.scan_context sections); sc_weight: Scan Context's share of the distance (0..1)."""

    name = "pse-match-sc"
    default_max_distance = 1.0  # both parts divided by their own thresholds

    def __init__(self, pse_match: dict | None = None, scan_context: dict | None = None, sc_weight: float = 0.8):
        if not 0.0 <= sc_weight <= 1.0:
            from slam.errors import ConfigError

            raise ConfigError(f"pse-match-sc: sc_weight must be in [0, 1], got {sc_weight}")
        self.pse = PSEMatch(**(pse_match or {}))
        self.sc = ScanContext(**(scan_context or {}))
        self.sc_weight = sc_weight

    def describe(self, local_map: LocalMap) -> Description:
        """vector: PSE-Match's then Scan Context's; extra: one flat float32 array (so sessions can
        save it) of PSE-Match's azimuth profiles then the Scan Context matrix."""
        p, s = self.pse.describe(local_map), self.sc.describe(local_map)
        key = np.concatenate([_unit(p.key), _unit(s.key)])
        extra = np.concatenate([np.asarray(p.extra, np.float32).ravel(), np.asarray(s.extra, np.float32).ravel()])
        return Description(np.concatenate([p.vector, s.vector]).astype(np.float32), key, extra)

    def _parts(self, d: Description) -> tuple[Description, Description]:
        """The PSE-Match and Scan Context descriptions inside a fused one."""
        dim, n = self.pse.cfg.dim, 2 * self.pse.cfg.grid
        extra = np.asarray(d.extra, np.float32)
        profiles = extra[:n].reshape(2, -1)
        matrix = extra[n:].reshape(self.sc.num_rings, self.sc.num_sectors)
        return (Description(d.vector[:dim], d.vector[:dim], profiles),
                Description(d.vector[dim:], d.vector[dim:], matrix))

    def part_distances(self, query: Description, match: Description) -> tuple[float, float, float | None]:
        """(PSE-Match's distance, Scan Context's, each divided by its descriptor's threshold; the yaw)."""
        (qp, qs), (mp, ms) = self._parts(query), self._parts(match)
        d_pse, yaw_pse = self.pse.distance(qp, mp)
        d_sc, yaw_sc = self.sc.distance(qs, ms)
        return (d_pse / self.pse.default_max_distance, d_sc / self.sc.default_max_distance,
                yaw_pse if yaw_pse is not None else yaw_sc)

    def distance(self, query: Description, match: Description) -> tuple[float, float | None]:
        d_pse, d_sc, yaw = self.part_distances(query, match)
        w = self.sc_weight
        return float((1 - w) * d_pse + w * d_sc), yaw
