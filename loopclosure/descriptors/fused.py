"""PSE-Match and Scan Context together ("pse-match-sc"): one search, both descriptors re-rank.

Retrieval searches a key (`key`): by default Scan Context's own ring key ("scan-context"), the
search Scan Context does alone; "joint" is PSE-Match's key and the ring key, each scaled to unit
length and concatenated (the default before 2026-12-20: on the keyframe maps SLAM builds, PSE-Match's
key put wrong places among the candidates more often than it found right ones; docs/results.md,
section 19). `distance` re-ranks the candidates by a weighted mean of the two distances, each divided
by its own descriptor's loop threshold (so 1.0 is "at both thresholds", and a match good for one and
poor for the other lands between); Scan Context's share `sc_weight`. Both were chosen on the keyframe
maps of SLAM runs of a world family no training saw (`python -m slam.bench.fusion`). Yaw: PSE-Match's
azimuth-profile estimate, Scan Context's column shift when PSE-Match has none. Both stay invariant to
the sensor's heading. Scan Context's part compares the query with the match seen from virtual
origins a few metres along the match's heading too (`sc_shifts_m`, see scan_context.py), so a
place passed further along the road still matches, and from origins a lane's width to either side
(`sc_lateral_m`), so a revisit in the other direction, on the other lane, does.

`rescore` gives a ranked candidate its score: the distance plus a bird's-eye-view check
(loopclosure/bev.py: the two places' grids of points above the ground, correlated at the best
shift, with the query turned by the yaw estimate), `bev_weight` times (1 - their agreement). It
changes the score, not the order (candidates stay ranked by `distance`, and the loop threshold
`default_max_distance` applies to that): chosen on the keyframe maps of SLAM runs on a world of the
industrial family, where as a score it separated true top-1 candidates from false ones better than
the distance alone, as a ranking it put the right place first less often, and as a threshold for
verification it lost true loops. Descriptions saved without its grid (sessions of earlier
releases) keep their distance as the score.
"""
from __future__ import annotations

import numpy as np

from loopclosure import bev
from loopclosure.descriptors.pse_match import PSEMatch
from loopclosure.descriptors.scan_context import ScanContext
from loopclosure.projection import point_azimuth
from loopclosure.types import Description, LocalMap


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return (v / n).astype(np.float32) if n > 0 else np.zeros_like(v, dtype=np.float32)


KEYS = ("scan-context", "joint")


class PseMatchScanContext:
    """pse_match, scan_context: the parameters of each (the config's loop_closure.pse_match and
    loop_closure.scan_context sections); sc_weight: Scan Context's share of the distance (0..1);
    key: the retrieval key, one of KEYS; bev_weight: the weight of the bird's-eye-view check in
    `rescore` (0: off); sc_shifts_m, sc_lateral_m, sc_shift_cost: Scan Context's virtual origins
    along and across the heading and their cost per metre (its `shifts_m`, `lateral_m`,
    `shift_cost`; empty: none). See the module docstring."""

    name = "pse-match-sc"
    default_max_distance = 1.0  # both parts divided by their own thresholds (the ranking's distance)

    def __init__(self, pse_match: dict | None = None, scan_context: dict | None = None, sc_weight: float = 0.9,
                 key: str = "scan-context", bev_weight: float = 0.5, sc_shifts_m: tuple[float, ...] = (3.0, 6.0, 9.0),
                 sc_shift_cost: float = 0.02, sc_lateral_m: tuple[float, ...] = (3.0,)):
        from slam.errors import ConfigError

        if not 0.0 <= sc_weight <= 1.0:
            raise ConfigError(f"pse-match-sc: sc_weight must be in [0, 1], got {sc_weight}")
        if not bev_weight >= 0.0:
            raise ConfigError(f"pse-match-sc: bev_weight must be >= 0, got {bev_weight}")
        if key not in KEYS:
            raise ConfigError(f"pse-match-sc: key must be one of {', '.join(KEYS)}, got {key!r}")
        self.pse = PSEMatch(**(pse_match or {}))
        self.sc = ScanContext(**{**(scan_context or {}), "shifts_m": tuple(sc_shifts_m), "shift_cost": sc_shift_cost,
                                 "lateral_m": tuple(sc_lateral_m)})
        self.sc_weight = sc_weight
        self.key = key
        self.bev_weight = float(bev_weight)

    def describe(self, local_map: LocalMap) -> Description:
        """vector: PSE-Match's then Scan Context's; extra: one flat float32 array (so sessions can
        save it) of PSE-Match's azimuth profiles, the Scan Context matrix, then (bev_weight > 0) the
        map's bird's-eye-view grid (`bev.bev_grid`)."""
        azimuth = point_azimuth(local_map.points)  # both parts bin by it: computed once
        p, s = self.pse.describe(local_map, azimuth), self.sc.describe(local_map, azimuth)
        vector = np.concatenate([p.vector, s.vector]).astype(np.float32)
        parts = [np.asarray(p.extra, np.float32).ravel(), np.asarray(s.extra, np.float32).ravel()]
        if self.bev_weight > 0:
            parts.append(bev.bev_grid(local_map.points).ravel())
        return Description(vector, self._key_of(vector), np.concatenate(parts))

    def _key_of(self, vector: np.ndarray) -> np.ndarray:
        """The retrieval key `key` names, from a fused vector (PSE-Match's key is its vector, Scan
        Context's ring key the first num_rings values of its own)."""
        dim = self.pse.cfg.dim
        ring_key = np.asarray(vector[dim:dim + self.sc.num_rings], np.float32)
        if self.key == "scan-context":
            return ring_key.copy()
        return np.concatenate([_unit(np.asarray(vector[:dim], np.float32)), _unit(ring_key)])

    def index_key(self, description: Description) -> np.ndarray:
        """The key the index searches for a description, whichever key it was saved with (a session
        saved before `key` changed still loads)."""
        return self._key_of(np.asarray(description.vector))

    def _parts(self, d: Description) -> tuple[Description, Description]:
        """The PSE-Match and Scan Context descriptions inside a fused one (Scan Context's matrix, or
        its stack of matrices when it has shifts, `_sc_size`)."""
        dim, n = self.pse.cfg.dim, 2 * self.pse.cfg.grid
        extra = np.asarray(d.extra, np.float32)
        profiles = extra[:n].reshape(2, -1)
        shape = (self.sc.num_rings, self.sc.num_sectors)
        matrices = extra[n:n + self._sc_size(extra)].reshape(-1, *shape)
        return (Description(d.vector[:dim], d.vector[:dim], profiles),
                Description(d.vector[dim:], d.vector[dim:], matrices[0] if len(matrices) == 1 else matrices))

    def _sc_size(self, extra: np.ndarray) -> int:
        """How many values of extra are Scan Context's matrices: what follows PSE-Match's profiles,
        less the bird's-eye-view grid where there is one. A description saved with another number
        of shifts (or none) still parses: the grid's size is no multiple of a matrix's."""
        rest, matrix = extra.size - 2 * self.pse.cfg.grid, self.sc.num_rings * self.sc.num_sectors
        with_grid = rest - bev.SIZE * bev.SIZE
        return with_grid if with_grid > 0 and with_grid % matrix == 0 else rest

    def grid(self, d: Description) -> np.ndarray | None:
        """The bird's-eye-view grid inside a fused description, or None where it has none."""
        extra = np.asarray(d.extra, np.float32)
        start = 2 * self.pse.cfg.grid + self._sc_size(extra)
        if extra.size != start + bev.SIZE * bev.SIZE:
            return None
        return extra[start:].reshape(bev.SIZE, bev.SIZE)

    def part_distances(self, query: Description, match: Description,
                       own: bool = False) -> tuple[float, float, float | None, float]:
        """(PSE-Match's distance, Scan Context's, each divided by its descriptor's threshold; the
        yaw; Scan Context's origin, `ScanContext.distance_along`); own: Scan Context against the
        match's own origin only, not its shifted ones (the origin is then 0)."""
        (qp, qs), (mp, ms) = self._parts(query), self._parts(match)
        d_pse, yaw_pse = self.pse.distance(qp, mp)
        d_sc, yaw_sc, offset = self.sc.distance_along(qs, ms, own)
        return (d_pse / self.pse.default_max_distance, d_sc / self.sc.default_max_distance,
                yaw_pse if yaw_pse is not None else yaw_sc, offset)

    @property
    def shifts_m(self) -> tuple[float, ...]:
        """Scan Context's virtual origins along the heading (`sc_shifts_m`)."""
        return self.sc.shifts_m

    def distance(self, query: Description, match: Description, own: bool = False) -> tuple[float, float | None]:
        """The re-ranking distance and the yaw (`part_distances`, own as there)."""
        return self._fused(*self.part_distances(query, match, own))[:2]

    def distance_along(self, query: Description, match: Description) -> tuple[float, float | None, float]:
        """`distance`, and where along the match's heading the query looks best from (Scan
        Context's origin, `ScanContext.distance_along`), from one comparison."""
        return self._fused(*self.part_distances(query, match))

    def _fused(self, d_pse: float, d_sc: float, yaw: float | None, offset: float) -> tuple[float, float | None, float]:
        w = self.sc_weight
        return float((1 - w) * d_pse + w * d_sc), yaw, offset

    def rescore(self, query: Description, match: Description, distance: float, yaw: float | None) -> float:
        """A ranked candidate's score: its `distance` + bev_weight * (1 - the grids' `bev.agreement`
        at the yaw estimate); `distance` itself when off, without a yaw or where a description has
        no grid."""
        if self.bev_weight == 0 or yaw is None:
            return distance
        q, m = self.grid(query), self.grid(match)
        if q is None or m is None:
            return distance
        return float(distance + self.bev_weight * (1.0 - bev.agreement(q, m, yaw)))
