"""The runner: owns the dataset loop, progress bar, results folder and final metrics."""
from __future__ import annotations

import logging
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from slam import geometry
from slam.config import SlamConfig, dump_config
from slam.datasets.base import Dataset
from slam.errors import BadScanError, DataError
from slam.outputs import ResultsWriter, results_dir
from slam.pipeline import SlamPipeline, resolve_azimuth_times
from slam.run_metrics import run_metrics
from slam.session import Session, build_session, check_compatible, save_session

logger = logging.getLogger(__name__)


@dataclass
class RunSummary:
    folder: Path
    num_scans: int
    num_keyframes: int
    skipped: int
    loops_accepted: int
    loops_rejected: int
    metrics: dict


def _stamps(dataset: Dataset, rate_hz: float) -> np.ndarray:
    stamps = dataset.stamps()
    if stamps is None or len(stamps) != len(dataset):
        return np.arange(len(dataset)) / rate_hz
    return np.asarray(stamps, dtype=float)


def _anchored(odometry):
    """The external odometry's poses re-anchored so its first valid scan is the identity (the
    runner's world is the first scan's sensor frame, whatever odometry fed it)."""
    valid = np.flatnonzero(odometry.valid)
    if valid.size == 0:
        raise DataError(odometry.source, "no scan of the sequence is covered by this odometry")
    return geometry.inv(odometry.poses[valid[0]]) @ odometry.poses


class _Run:
    """One pass over a dataset: reads each scan, feeds the pipeline, writes what it produced."""

    def __init__(self, dataset: Dataset, pipeline: SlamPipeline, writer: ResultsWriter, stamps: np.ndarray,
                 config: SlamConfig, odometry=None):
        self.dataset, self.pipeline, self.writer, self.stamps, self.config = dataset, pipeline, writer, stamps, config
        self.odometry = odometry
        self.odom_poses = None if odometry is None else _anchored(odometry)
        self.jump_scans = set() if odometry is None else {j.scan for j in odometry.jumps}
        self.skipped = self.no_odometry = 0

    def step(self, i: int) -> None:
        """Process scan i and write what it produced; an unusable scan is skipped and counted."""
        pipeline = self.pipeline
        try:
            frame = self.dataset[i]
            if self.odometry is not None and not self.odometry.valid[i]:
                self.no_odometry += 1
                raise BadScanError(self.odometry.source, f"no odometry pose for scan {i}")
        except BadScanError as e:
            logger.warning("skipping scan %d: %s", i, e)
            self.skipped += 1
            if pipeline.skip_scan(i):
                self.writer.write_odometry(pipeline.odom_poses[-1])
            return
        before = len(pipeline.odom_poses)
        if self.odometry is None:
            result = pipeline.process_scan(i, frame, float(self.stamps[i]))
        else:
            cov = None if self.odometry.covariances is None else self.odometry.covariances[i]
            result = pipeline.process_pose(i, frame, float(self.stamps[i]), self.odom_poses[i], cov,
                                           jump=i in self.jump_scans)
        for T in pipeline.odom_poses[before:]:  # leading skipped scans get the first pose
            self.writer.write_odometry(T)
        self.write_loops(result.loops)
        if result.keyframe is not None and len(pipeline.keyframes) % self.config.output.flush_every_keyframes == 0:
            self.flush()

    def write_loops(self, records) -> None:
        """Loops within the run go to loops.csv as they come; loops into a saved map at the end."""
        for rec in records:
            if not rec.in_map:
                self.writer.write_loop(rec)

    def flush(self) -> np.ndarray:
        poses = self.pipeline.scan_poses()
        self.writer.set_anchor(self._anchor())
        self.writer.flush_poses(poses, self.stamps)
        return poses

    def _anchor(self) -> np.ndarray | None:
        """Once aligned to a saved map, poses are in its frame: write them with its anchor."""
        return self.pipeline.session.anchor if self.pipeline.session is not None and self.pipeline.aligned else None


def run_sequence(dataset: Dataset, config: SlamConfig, output: Path | None = None,
                 progress: bool = True, max_scans: int | None = None, odometry=None,
                 session: Session | None = None, save_to: Path | None = None) -> RunSummary:
    """Run SLAM over `dataset`, writing the results folder as it goes; returns a summary.

    odometry: an ExternalOdometry (slam.datasets.odometry_source) to use instead of KISS-ICP.
    session: a saved map to close loops into (this run is joined to it); save_to: write the
    session of this run (joined with `session` when it was aligned to it) into this folder.
    """
    if session is not None:
        check_compatible(session, config.loop_closure.descriptor)
    folder = results_dir(output, dataset.name)
    (folder / "config.yaml").write_text(dump_config(config))
    gt = dataset.gt_poses
    anchor = gt[0] if gt is not None else np.eye(4)
    writer = ResultsWriter(folder, dataset.to_gt_frame, anchor)
    pipeline = SlamPipeline(config, resolve_azimuth_times(config, dataset), session=session)
    stamps = _stamps(dataset, config.data.scan_rate_hz)
    run = _Run(dataset, pipeline, writer, stamps, config, odometry)
    n = len(dataset) if max_scans is None else min(max_scans, len(dataset))
    start = time.perf_counter()
    bar = tqdm(range(n), desc=f"pse-slam {dataset.name}", unit="scan", disable=not progress, dynamic_ncols=True)
    try:
        for i in bar:
            run.step(i)
            bar.set_postfix(kf=len(pipeline.keyframes), loops=pipeline.graph.num_loops)
        if not pipeline.odom_poses:
            raise BadScanError(getattr(dataset, "root", dataset.name), "no readable scan in the sequence")
        run.write_loops(pipeline.finish())
        poses = run.flush()
        pipeline.graph.write_g2o(folder / "graph.g2o")
        metrics = run_metrics(pipeline, dataset, poses, stamps, run.skipped, time.perf_counter() - start)
        metrics["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        if odometry is not None:
            metrics["odometry"] = {"source": odometry.source, "association": odometry.association,
                                   "jumps": len(odometry.jumps), "edges_down_weighted": pipeline.jumps,
                                   "scans_without_pose": run.no_odometry}
        if session is not None:
            in_map = [r for r in pipeline.loops if r.in_map]
            writer.write_loops_file("session_loops.csv", in_map)
            metrics["session"] = {"map": str(session.folder), "aligned": pipeline.aligned,
                                  "loops_into_map_verified": len(in_map),
                                  "loops_into_map_accepted": sum(r.result.accepted for r in in_map)}
            if not pipeline.aligned:
                logger.warning("no agreeing loops into the saved map: poses stay in this run's own frame")
        writer.write_json("metrics.json", metrics)
        if save_to is not None:
            save_session(build_session(pipeline, anchor, stamps, dataset.name), save_to, dump_config(config),
                         pipeline.graph)
    except KeyboardInterrupt:
        if pipeline.odom_poses:  # keep the optimised poses of what was processed
            run.flush()
            pipeline.graph.write_g2o(folder / "graph.g2o")
        raise
    finally:
        bar.close()
        writer.close()
    accepted = sum(r.result.accepted for r in pipeline.loops)
    return RunSummary(folder, len(pipeline.odom_poses), len(pipeline.keyframes), run.skipped,
                      accepted, len(pipeline.loops) - accepted, metrics)
