"""Relocalization: the pose of a single scan in a saved session's map, or "lost".

The scan is described like a keyframe (its own scan as the local map), the session's keyframes
nearest in descriptor space are each verified with ICP from the descriptor's yaw (and turns of
360/yaw_steps degrees from it, for any heading; ICP runs from the `icp_starts` of those that put
most of the scan near the keyframe's map), and the accepted registration with the highest
fitness gives T_map_scan = T_map_keyframe @ T_keyframe_scan. No candidate passing the gates
means lost: a scan from an unmapped place gets no pose rather than a wrong one.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from loopclosure.descriptors.base import get_descriptor
from loopclosure.index import DescriptorIndex
from slam.config import LocalMapConfig, SlamConfig
from slam.geometry import make, rot_z
from slam.local_maps.builders import get_local_map
from slam.loop_closer import descriptor_params
from slam.session import Session, check_compatible
from verification.verifier import get_verifier


@dataclass
class Relocalization:
    """found: a keyframe passed verification. T_map_scan: (4,4) the scan's sensor pose in the map
    frame (None when lost). keyframe / session_scan: the matched keyframe and its scan index in
    the session. tried: (keyframe, descriptor distance, verification reason) per candidate."""

    found: bool
    T_map_scan: np.ndarray | None
    keyframe: int | None = None
    session_scan: int | None = None
    fitness: float = 0.0
    rmse: float = float("inf")
    overlap: float = 0.0
    tried: list[tuple[int, float, str]] = field(default_factory=list)

    @property
    def reason(self) -> str:
        return "found" if self.found else "lost: no saved keyframe passed verification"


class Relocalizer:
    """Holds a session's descriptions in an index (no time exclusion) and its verifier."""

    def __init__(self, session: Session, config: SlamConfig):
        check_compatible(session, config.loop_closure.descriptor)
        self.session, self.config = session, config
        self.descriptor = get_descriptor(config.loop_closure.descriptor, **descriptor_params(config.loop_closure))
        self.index = DescriptorIndex(self.descriptor, num_candidates=config.relocalization.num_candidates,
                                     exclusion_keyframes=0, exclusion_seconds=0.0)
        for kf, description in zip(session.keyframes, session.descriptions):
            self.index.add(kf.id, kf.stamp, description, always_eligible=True)
        self.verifier = get_verifier(config.verification)
        self._map_config = LocalMapConfig(**{**config.local_map.model_dump(), "kind": "scan"})
        self._queries = 0

    def locate(self, points: np.ndarray, labels: np.ndarray | None = None) -> Relocalization:
        """Find a scan ((N,3) points in its sensor frame, optional (N,) SemanticKITTI labels)."""
        builder = get_local_map(self._map_config)
        builder.add_scan(np.eye(4), np.asarray(points, dtype=np.float64), labels)
        local_map = builder.build(np.eye(4), builder.travelled)
        description = self.descriptor.describe(local_map)
        self._queries += 1
        query_key = -self._queries  # verifier cache: session keyframes keep theirs across queries
        steps = self.config.relocalization.yaw_steps
        best, tried = Relocalization(False, None), []
        for cand in self.index.query(len(self.session.keyframes), np.inf, description):
            kf = self.session.keyframes[cand.match]
            yaw0 = 0.0 if cand.yaw is None else cand.yaw
            guesses = [(f"yaw{k}", make(rot_z(yaw0 + 2 * np.pi * k / steps))) for k in range(steps)]
            result = self.verifier.verify(local_map, kf.local_map, guesses, keys=(query_key, kf.id),
                                          keep_best=self.config.relocalization.icp_starts)
            tried.append((kf.id, cand.distance, result.reason))
            if result.accepted and result.fitness > best.fitness:
                best = Relocalization(True, self.session.T_map[kf.id] @ result.T_match_query, kf.id, kf.scan,
                                      result.fitness, result.rmse, result.overlap)
        best.tried = tried
        return best


def _scan_source(data: Path, dataloader: str, sequence: str | None, topic: str | None):
    """(read(i) -> Frame, number of scans) of one scan file or of a dataset."""
    from slam.datasets import get_dataset
    from slam.datasets.base import Frame, check_points
    from slam.datasets.folder import SUFFIXES, read_scan_file

    if data.is_file() and data.suffix.lower() in SUFFIXES:
        raw = read_scan_file(data)[0]
        return (lambda _i: Frame(0, check_points(raw, str(data))[0])), 1
    dataset = get_dataset(dataloader, data, sequence=sequence, topic=topic)
    return dataset.__getitem__, len(dataset)


def relocalize_scans(session: Session, config: SlamConfig, data, dataloader: str = "kitti",
                     sequence: str | None = None, topic: str | None = None, indices: list[int] | None = None,
                     output=None):
    """Relocalize scans of `data` (a scan file or a dataset) in `session`; yields one line per
    scan and writes a CSV (scan, found, x, y, z, qx, qy, qz, qw, keyframe, session_scan, fitness)
    to `output` when given. Poses are of the LiDAR in the session's map frame."""
    import csv
    from pathlib import Path

    from slam.geometry import to_xyz_quat, yaw_of

    read, n = _scan_source(Path(data), dataloader, sequence, topic)
    relocalizer = Relocalizer(session, config)
    rows = []
    for i in (range(n) if indices is None else indices):
        frame = read(i)
        r = relocalizer.locate(frame.points, frame.labels)
        if r.found:
            t = r.T_map_scan[:3, 3]
            rows.append([i, 1, *to_xyz_quat(r.T_map_scan), r.keyframe, r.session_scan, round(r.fitness, 4)])
            yield (f"scan {i}: found at x {t[0]:.2f} y {t[1]:.2f} z {t[2]:.2f} m, yaw "
                   f"{np.degrees(yaw_of(r.T_map_scan)):.1f} deg (keyframe {r.keyframe}, session scan "
                   f"{r.session_scan}, fitness {r.fitness:.2f})")
        else:
            rows.append([i, 0, *[""] * 7, "", "", ""])
            yield f"scan {i}: lost ({len(r.tried)} candidates rejected)"
    if output is not None:
        with open(output, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["scan", "found", "x", "y", "z", "qx", "qy", "qz", "qw", "keyframe", "session_scan", "fitness"])
            writer.writerows(rows)
