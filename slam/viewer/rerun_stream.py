"""The rerun viewer: streams a run to a live rerun viewer and/or writes a .rrd recording
(open it with `rerun FILE.rrd`).

Entities (world = the run's world frame, the first scan's sensor frame, z up; timeline `scan`):
- world/scan: the current scan, moved by the latest loop-closure correction, coloured by semantic
  attribute (dataset labels; height when the scan has none);
- world/local_map: the latest keyframe's local map, at its optimised pose, coloured by attribute;
- world/odometry, world/optimised, world/ground_truth: trajectories (before / after loop closure);
- world/loops/accepted, world/loops/rejected: loop edges between optimised keyframe positions,
  green / red; hovering one shows its scans, descriptor distance, ICP fitness and the reason;
- projection: the keyframe's semantic spherical projection (proximity of each static attribute,
  tinted with that attribute's colour; rows are colatitude, columns azimuth).
"""
from __future__ import annotations

import logging
import shutil
import sys
from pathlib import Path

import numpy as np

from loopclosure.projection import PROXIMITY, spherical_projection
from loopclosure.semantics.attributes import STATIC_ATTRIBUTES, attributes_from_labels
from slam import geometry
from slam.errors import DependencyError

logger = logging.getLogger(__name__)

# ground, structure, object, dynamic, unknown (loopclosure.semantics.attributes order)
ATTRIBUTE_COLORS = np.array([[170, 130, 80], [70, 130, 230], [60, 180, 75], [230, 60, 60], [150, 150, 150]],
                            dtype=np.uint8)


def attribute_colors(attributes: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours of (N,) attributes (0..4)."""
    return ATTRIBUTE_COLORS[np.clip(np.asarray(attributes, dtype=np.intp), 0, len(ATTRIBUTE_COLORS) - 1)]


def height_colors(points: np.ndarray) -> np.ndarray:
    """(N,3) uint8 colours of (N,3) points by z, over the 2nd-98th percentile."""
    z = points[:, 2]
    lo, hi = np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0)
    t = np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)[:, None]
    return (np.array([40, 60, 160]) * (1 - t) + np.array([250, 220, 60]) * t).astype(np.uint8)


def projection_image(points: np.ndarray, attributes: np.ndarray, grid: int, max_range: float,
                     zoom: float) -> np.ndarray:
    """(grid, grid, 3) uint8: per cell, the brightest of the static attributes' proximity grids,
    each tinted with its attribute colour (loopclosure.projection: rows colatitude, columns azimuth)."""
    grids = spherical_projection(points, attributes, n=grid, max_range=max_range, zoom=zoom)[:, PROXIMITY]
    tinted = grids[..., None] * ATTRIBUTE_COLORS[list(STATIC_ATTRIBUTES)][:, None, None, :]
    return np.clip(tinted.max(axis=0), 0, 255).astype(np.uint8)


def _thin(points: np.ndarray, *extra, limit: int):
    step = max(1, int(np.ceil(len(points) / limit)))
    return (points[::step], *(None if e is None else e[::step] for e in extra))


class RerunViewer:
    """Logs a run with rerun-sdk. spawn: start a viewer and stream to it; save_rrd: write this file.
    projection: (grid, max_range m, zoom) of the projection image when the descriptor is not pse-match."""

    def __init__(self, spawn: bool = False, save_rrd: Path | None = None, scan_every: int = 1,
                 max_scan_points: int = 30000, max_map_points: int = 100000,
                 projection: tuple[int, float, float] = (60, 50.0, 2.0)):
        try:
            import rerun as rr
        except ImportError:
            raise DependencyError("--viewer / --save-rrd need rerun-sdk: pip install 'rerun-sdk>=0.46,<0.47'") from None
        self.rr = rr
        self.rec = rr.RecordingStream("pse-slam")
        sinks = []
        if spawn:
            exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
            rr.spawn(connect=False, executable_path=exe, recording=self.rec)
            sinks.append(rr.GrpcSink())
        if save_rrd is not None:
            Path(save_rrd).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(save_rrd)))
        self.rec.set_sinks(*sinks)
        self.scan_every, self.max_scan_points, self.max_map_points = scan_every, max_scan_points, max_map_points
        self.projection = projection
        self._shown = 0  # keyframes whose local map was logged
        self._segmenter = None

    def start(self, gt_world: np.ndarray | None) -> None:
        rr = self.rr
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if gt_world is not None:
            self.rec.log("world/ground_truth", rr.LineStrips3D([gt_world[:, :3, 3]], colors=[[20, 20, 20]],
                                                               radii=[0.15]), static=True)

    def on_scan(self, index: int, frame, result, pipeline) -> None:
        self.rec.set_time("scan", sequence=index)
        if index % self.scan_every == 0:
            self.log_scan(self._correction(pipeline) @ result.T_odom, frame.points, frame.labels)
        fresh = False
        while self._shown < len(pipeline.keyframes) and pipeline.keyframes[self._shown].local_map is not None:
            self._log_keyframe(pipeline.keyframes[self._shown], pipeline)
            self._shown, fresh = self._shown + 1, True
        if fresh or result.keyframe is not None:
            self._log_estimate(pipeline)

    def on_finish(self, pipeline) -> None:
        self._log_estimate(pipeline, per_scan=True)

    def close(self) -> None:
        try:
            self.rec.flush()
        except RuntimeError as e:  # a live viewer that went away (closed, or no display) must not fail the run
            logger.warning("rerun viewer: %s", e)
        self.rec.disconnect()

    # --- plain-value logging ---
    def log_scan(self, T_world_scan: np.ndarray, points: np.ndarray, labels: np.ndarray | None) -> None:
        """points (N,3) in the sensor frame at T_world_scan (4,4); labels (N,) SemanticKITTI ids or None."""
        points, labels = _thin(points, labels, limit=self.max_scan_points)
        world = geometry.transform_points(T_world_scan, points)
        colors = attribute_colors(attributes_from_labels(labels)) if labels is not None else height_colors(points)
        self.rec.log("world/scan", self.rr.Points3D(world, colors=colors, radii=[0.05]))

    def log_local_map(self, T_world_kf: np.ndarray, points: np.ndarray, attributes: np.ndarray,
                      image: np.ndarray) -> None:
        """A keyframe's map (N,3) in its sensor frame, attributes (N,), and its projection image (H,W,3)."""
        pts, att = _thin(points, attributes, limit=self.max_map_points)
        self.rec.log("world/local_map", self.rr.Points3D(geometry.transform_points(T_world_kf, pts),
                                                         colors=attribute_colors(att), radii=[0.08]))
        self.rec.log("projection", self.rr.Image(image))

    def log_trajectories(self, odometry: np.ndarray, optimised: np.ndarray) -> None:
        """(N,3) odometry and (M,3) optimised positions in the world frame."""
        rr = self.rr
        self.rec.log("world/odometry", rr.LineStrips3D([odometry], colors=[[255, 140, 0]], radii=[0.1]))
        self.rec.log("world/optimised", rr.LineStrips3D([optimised], colors=[[30, 110, 230]], radii=[0.12]))

    def log_loops(self, segments: np.ndarray, accepted: np.ndarray, labels: list[str]) -> None:
        """segments (L,2,3) query-match positions, accepted (L,) bool, one hover label per loop."""
        for name, keep, color in (("accepted", accepted, [40, 200, 60]), ("rejected", ~accepted, [230, 40, 40])):
            idx = np.flatnonzero(keep)
            self.rec.log(f"world/loops/{name}", self.rr.LineStrips3D(
                segments[idx], colors=[color], radii=[0.08], labels=[labels[i] for i in idx], show_labels=False))

    # --- reading the pipeline ---
    @staticmethod
    def _correction(pipeline) -> np.ndarray:
        """optimised @ inv(odometry) of the latest keyframe: what loop closure has moved the world by."""
        if not pipeline.keyframes:
            return np.eye(4)
        kf = pipeline.keyframes[-1]
        return pipeline.graph.pose(kf.id) @ geometry.inv(kf.T_odom)

    def _attributes(self, local_map, pipeline) -> np.ndarray:
        descriptor = getattr(pipeline.loop_closer, "descriptor", None)
        if hasattr(descriptor, "attributes"):
            return descriptor.attributes(local_map)
        if local_map.labels is not None:
            return attributes_from_labels(local_map.labels)
        if self._segmenter is None:
            from loopclosure.semantics.base import get_segmenter

            self._segmenter = get_segmenter("geometric")
        return self._segmenter.segment(local_map.points, None, view=local_map.segmenter_view())

    def _log_keyframe(self, kf, pipeline) -> None:
        points = kf.local_map.points
        if len(points) == 0:
            return
        attributes = self._attributes(kf.local_map, pipeline)
        cfg = getattr(getattr(pipeline.loop_closer, "descriptor", None), "cfg", None)
        grid, max_range, zoom = ((cfg.grid, cfg.max_range, cfg.zoom) if cfg is not None and hasattr(cfg, "zoom")
                                 else self.projection)
        self.log_local_map(pipeline.graph.pose(kf.id), points, attributes,
                           projection_image(points, attributes, grid, max_range, zoom))

    def _log_estimate(self, pipeline, per_scan: bool = False) -> None:
        if not pipeline.keyframes:
            return
        keyframes = pipeline.keyframe_poses()
        optimised = pipeline.scan_poses() if per_scan else keyframes
        self.log_trajectories(np.stack(pipeline.odom_poses)[:, :3, 3], optimised[:, :3, 3])
        loops = [r for r in pipeline.loops if not r.in_map]
        if loops:
            pos = {k.id: T[:3, 3] for k, T in zip(pipeline.keyframes, keyframes)}
            loops = [r for r in loops if r.query in pos and r.match in pos]
            segments = np.array([[pos[r.query], pos[r.match]] for r in loops]).reshape(-1, 2, 3)
            labels = [f"scan {r.query_scan} -> {r.match_scan}: {'accepted' if r.result.accepted else 'rejected'} "
                      f"({r.result.reason}); distance {r.distance:.3f}, fitness {r.result.fitness:.3f}, "
                      f"overlap {r.result.overlap:.2f}" for r in loops]
            self.log_loops(segments, np.array([r.result.accepted for r in loops], dtype=bool), labels)
