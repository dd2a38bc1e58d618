"""The runner: owns the dataset loop, progress bar, results folder and final metrics."""
from __future__ import annotations

import logging
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from slam.config import SlamConfig, dump_config
from slam.datasets.base import Dataset
from slam.errors import BadScanError
from slam.outputs import ResultsWriter, results_dir
from slam.pipeline import SlamPipeline, resolve_azimuth_times
from slam.run_metrics import run_metrics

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


def _step(dataset: Dataset, i: int, pipeline: SlamPipeline, writer: ResultsWriter, stamps: np.ndarray,
          config: SlamConfig) -> int:
    """Process scan i and write what it produced; returns 1 if the scan was unusable and skipped."""
    try:
        frame = dataset[i]
    except BadScanError as e:
        logger.warning("skipping scan %d: %s", i, e)
        if pipeline.skip_scan(i):
            writer.write_odometry(pipeline.odom_poses[-1])
        return 1
    before = len(pipeline.odom_poses)
    result = pipeline.process_scan(i, frame, float(stamps[i]))
    for T in pipeline.odom_poses[before:]:  # leading skipped scans get the first pose
        writer.write_odometry(T)
    for rec in result.loops:
        writer.write_loop(rec)
    if result.keyframe is not None and result.keyframe.id % config.output.flush_every_keyframes == 0:
        writer.flush_poses(pipeline.scan_poses(), stamps)
    return 0


def run_sequence(dataset: Dataset, config: SlamConfig, output: Path | None = None,
                 progress: bool = True, max_scans: int | None = None) -> RunSummary:
    """Run SLAM over `dataset`, writing the results folder as it goes; returns a summary."""
    folder = results_dir(output, dataset.name)
    (folder / "config.yaml").write_text(dump_config(config))
    gt = dataset.gt_poses
    anchor = gt[0] if gt is not None else np.eye(4)
    writer = ResultsWriter(folder, dataset.to_gt_frame, anchor)
    pipeline = SlamPipeline(config, resolve_azimuth_times(config, dataset))
    stamps = _stamps(dataset, config.data.scan_rate_hz)
    n = len(dataset) if max_scans is None else min(max_scans, len(dataset))
    skipped, start = 0, time.perf_counter()
    bar = tqdm(range(n), desc=f"pse-slam {dataset.name}", unit="scan", disable=not progress, dynamic_ncols=True)
    try:
        for i in bar:
            skipped += _step(dataset, i, pipeline, writer, stamps, config)
            bar.set_postfix(kf=len(pipeline.keyframes), loops=pipeline.graph.num_loops)
        if not pipeline.odom_poses:
            raise BadScanError(getattr(dataset, "root", dataset.name), "no readable scan in the sequence")
        for rec in pipeline.finish():
            writer.write_loop(rec)
        poses = pipeline.scan_poses()
        writer.flush_poses(poses, stamps)
        pipeline.graph.write_g2o(folder / "graph.g2o")
        metrics = run_metrics(pipeline, dataset, poses, stamps, skipped, time.perf_counter() - start)
        metrics["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        writer.write_json("metrics.json", metrics)
    except KeyboardInterrupt:
        if pipeline.odom_poses:  # keep the optimised poses of what was processed
            writer.flush_poses(pipeline.scan_poses(), stamps)
            pipeline.graph.write_g2o(folder / "graph.g2o")
        raise
    finally:
        bar.close()
        writer.close()
    accepted = sum(r.result.accepted for r in pipeline.loops)
    return RunSummary(folder, len(pipeline.odom_poses), len(pipeline.keyframes), skipped,
                      accepted, len(pipeline.loops) - accepted, metrics)
