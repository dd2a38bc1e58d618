"""The runner: owns the dataset loop, progress bar, results folder and final metrics."""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from slam import geometry
from slam.config import SlamConfig, dump_config
from slam.datasets.base import Dataset
from slam.errors import BadScanError, DataError, SlamError
from slam.odometry.deskew import resolve_azimuth_times
from slam.pipeline import SlamPipeline, maps_at_external_poses
from slam.results.metrics import run_metrics
from slam.results.resume import ReplayVerifier, load_resume
from slam.results.writer import ResultsWriter, results_dir
from slam.session import Session, build_session, check_compatible, save_session
from slam.timing import peak_memory_mb
from slam.viewer.base import NullViewer, Viewer, get_viewer
from verification.verifier import get_verifier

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


def _stamps(dataset: Dataset, config: SlamConfig) -> np.ndarray:
    """The scans' stamps (s): the reader's, else one every 1 / data.scan_rate_hz (said in the log)."""
    stamps = dataset.stamps()
    if stamps is None or len(stamps) != len(dataset):
        rate = config.data.scan_rate_hz
        logger.warning("%s: no scan stamps (e.g. a times.txt); assuming %g Hz (data.scan_rate_hz)", dataset.name, rate)
        stamps = np.arange(len(dataset)) / rate
    stamps = np.asarray(stamps, dtype=float)
    _check_exclusion(stamps, config, dataset.name)
    return stamps


def _check_exclusion(stamps: np.ndarray, config: SlamConfig, name: str) -> None:
    """Say so when the loop search's exclusion window covers most of the run: no revisit can be found then."""
    lc = config.loop_closure
    span = float(stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
    if lc.enabled and span > 0 and lc.exclusion_seconds > 0.5 * span:
        logger.warning("%s: the run lasts %.1f s and loop_closure.exclusion_seconds is %g s: only keyframes more "
                       "than that apart can close a loop (lower it for a short run)", name, span, lc.exclusion_seconds)


def _anchored(odometry):
    """The external odometry's poses re-anchored so its first valid scan is the identity (the
    runner's world is the first scan's sensor frame, whatever odometry fed it)."""
    valid = np.flatnonzero(odometry.valid)
    if valid.size == 0:
        raise DataError(odometry.source, "no scan of the sequence is covered by this odometry")
    return geometry.inv(odometry.poses[valid[0]]) @ odometry.poses


class InFlight:
    """Scans handed to our odometry and not yet completed, oldest first: with background odometry
    up to `odometry.max_ahead` wait (the worker registers them while the back-end works on older
    ones); inline each is completed at once. The one feeding loop of the runner and the benches."""

    def __init__(self, pipeline: SlamPipeline, complete):
        """complete(item): finish the oldest queued item (its scan's odometry result is the next)."""
        self.pipeline, self._complete = pipeline, complete
        self.ahead = pipeline.config.odometry.max_ahead if pipeline.background_odometry else 0
        self.pending: deque = deque()

    def push(self, frame, item, submit: bool = True) -> None:
        """Submit `frame` to our odometry (unless it is None or not `submit`), queue `item`, and
        complete the oldest items beyond the look-ahead."""
        if frame is not None and submit:
            self.pipeline.submit_scan(frame)
        self.pending.append(item)
        while len(self.pending) > self.ahead:
            self._complete(self.pending.popleft())

    def drain(self) -> None:
        """Complete every queued item."""
        while self.pending:
            self._complete(self.pending.popleft())

    def clear(self) -> None:
        self.pending.clear()


class _Run:
    """One pass over a dataset: reads each scan, feeds the pipeline, writes what it produced."""

    def __init__(self, dataset: Dataset, pipeline: SlamPipeline, writer: ResultsWriter, stamps: np.ndarray,
                 config: SlamConfig, odometry=None, viewer: Viewer | None = None):
        self.dataset, self.pipeline, self.writer, self.stamps, self.config = dataset, pipeline, writer, stamps, config
        self.viewer = viewer or NullViewer()
        self.odometry = odometry
        self.odom_poses = None if odometry is None else _anchored(odometry)
        self.jump_scans = set() if odometry is None else {j.scan for j in odometry.jumps}
        self.skipped = self.no_odometry = self.bad_stamps = 0
        self.last_stamp = -np.inf
        self.recent: deque = deque(maxlen=10)  # last replayed scans of a resumed run, to prime our odometry
        self.queue = InFlight(pipeline, self.complete)  # (scan, frame or None if unusable, resumed pose, sigma)
        self.completing = False
        self.source = str(getattr(dataset, "stamps_source", None) or getattr(dataset, "path", None) or dataset.name)

    def step(self, i: int, T_done: np.ndarray | None = None, sigma_done: float = np.nan) -> None:
        """Process scan i and write what it produced; an unusable scan is skipped and counted.
        T_done, sigma_done: its odometry pose and KISS-ICP threshold from an interrupted run being
        resumed (used instead of KISS-ICP). With KISS-ICP in a worker process the scan is only
        submitted, and finished (`complete`) once `odometry.max_ahead` scans wait behind it, or
        at `drain`."""
        frame = self._read(i)
        self.queue.push(frame, (i, frame, T_done, sigma_done), submit=T_done is None and self.odometry is None)

    def drain(self) -> None:
        """Finish every scan still waiting for its odometry."""
        self.queue.drain()

    def _read(self, i: int):
        """Scan i's frame, or None (logged and counted) when its stamp or its data is unusable."""
        try:
            stamp = float(self.stamps[i])
            if not stamp > self.last_stamp:  # also NaN
                self.bad_stamps += 1
                raise BadScanError(self.source, f"scan {i}: timestamp {stamp:.6f} s does not advance past "
                                                f"{self.last_stamp:.6f} s (duplicate or out of order)")
            frame = self.dataset[i]
            if self.odometry is not None and not self.odometry.valid[i]:
                self.no_odometry += 1
                raise BadScanError(self.odometry.source, f"no odometry pose for scan {i}")
        except BadScanError as e:
            logger.warning("skipping scan %d: %s", i, e)
            self.skipped += 1
            return None
        self.last_stamp = stamp
        return frame

    def complete(self, item) -> None:
        """Feed the oldest pending scan to the pipeline and write what it produced."""
        pipeline = self.pipeline
        i, frame, T_done, sigma_done = item
        self.completing = True  # stays True if interrupted half-way: the pipeline may be mid-update
        if frame is None:
            if pipeline.skip_scan(i):
                self.writer.write_odometry(pipeline.odom_poses[-1])
            self.completing = False
            return
        stamp = float(self.stamps[i])
        before = len(pipeline.odom_poses)
        if T_done is not None and self.odometry is None:
            # as our odometry registered it: deskewed with the previous step's motion, its sigma
            poses = pipeline.odom_poses
            motion = geometry.inv(poses[-2]) @ poses[-1] if len(poses) > 1 else np.eye(4)
            result = pipeline.process_pose(i, frame, stamp, T_done, motion=motion, sigma=sigma_done)
            self.recent.append((result.points, T_done))
        elif self.odometry is None:
            result = pipeline.complete_scan(i, frame, stamp)
        else:
            cov = None if self.odometry.covariances is None else self.odometry.covariances[i]
            result = pipeline.process_pose(i, frame, stamp, self.odom_poses[i], cov,
                                           jump=i in self.jump_scans)
        for T in pipeline.odom_poses[before:]:  # leading skipped scans get the first pose
            self.writer.write_odometry(T, result.sigma)
        self.write_loops(result.loops)
        self.viewer.on_scan(i, frame, result, pipeline)
        if result.keyframe is not None and len(pipeline.keyframes) % self.config.output.flush_every_keyframes == 0:
            self.flush()
        self.completing = False

    def finish_interrupted(self) -> None:
        """After Ctrl-C: finish the scans already read (KISS-ICP's worker ignores Ctrl-C), unless
        the interruption came in the middle of one (the pipeline may be half-updated)."""
        if self.completing:
            self.queue.clear()
            return
        try:
            self.drain()
        except KeyboardInterrupt:  # a second Ctrl-C: those scans are left for --resume
            self.queue.clear()

    def write_loops(self, records) -> None:
        """Loops within the run go to loops.csv as they come; loops into a saved map at the end."""
        for rec in records:
            if not rec.in_map:
                self.writer.write_loop(rec)

    def flush(self) -> np.ndarray:
        self.writer.rewrite_loops([r for r in self.pipeline.loops if not r.in_map])
        poses = self.pipeline.scan_poses()
        self.writer.set_anchor(self._anchor())
        self.writer.flush_poses(poses, self.stamps)
        return poses

    def _anchor(self) -> np.ndarray | None:
        """Once aligned to a saved map, poses are in its frame: write them with its anchor."""
        return self.pipeline.session.anchor if self.pipeline.session is not None and self.pipeline.aligned else None


def _replay(run: _Run, done, n: int) -> None:
    """Feed the scans an interrupted run had done, at its odometry poses and with its ICP results."""
    pipeline, writer = run.pipeline, run.writer
    writer.muted = True
    logger.info("replaying the %d scans the interrupted run had done", len(done.odometry))
    try:
        for i in range(min(len(done.odometry), n)):
            run.step(i, done.odometry[i], done.sigma[i])
        run.drain()
    finally:
        writer.muted = False
    if run.odometry is None and run.recent:
        pipeline.continue_odometry(list(run.recent))
    logger.info("replayed %d scans: %d keyframes, %d loops", len(done.odometry), len(pipeline.keyframes),
                sum(r.result.accepted for r in pipeline.loops))


def run_sequence(dataset: Dataset, config: SlamConfig, output: Path | None = None,
                 progress: bool = True, max_scans: int | None = None, odometry=None,
                 session: Session | None = None, save_to: Path | None = None, viewer: bool = False,
                 save_rrd: Path | None = None, resume: bool = False) -> RunSummary:
    """Run SLAM over `dataset`, writing the results folder as it goes; returns a summary.

    odometry: an ExternalOdometry (slam.odometry.external) to use instead of KISS-ICP.
    session: a saved map to close loops into (this run is joined to it); save_to: write the
    session of this run (joined with `session` when it was aligned to it) into this folder.
    viewer: stream the run to a live rerun viewer; save_rrd: write a rerun recording (.rrd) there.
    resume: `output` holds an interrupted run of the same config: replay what it wrote (see
    slam.results.resume), then go on from the first scan it had not done.
    """
    if session is not None:
        check_compatible(session, config.loop_closure.descriptor)
    if resume and output is None:
        raise SlamError("--resume needs the results folder of the interrupted run (-o)")
    # the pipeline first: a bad descriptor or config fails before any results folder exists
    external = odometry is not None
    replay = (ReplayVerifier(get_verifier(config.verification, external=maps_at_external_poses(config, external)))
              if resume else None)
    pipeline = SlamPipeline(config, resolve_azimuth_times(config, dataset), session=session,
                            background_odometry=config.odometry.background and not external, verifier=replay,
                            external_odometry=external)
    folder = results_dir(output, dataset.name)
    gt = dataset.gt_poses
    anchor = gt[0] if gt is not None else np.eye(4)
    done = load_resume(folder, dump_config(config), dataset.from_gt_frame, anchor) if resume else None
    if replay is not None:
        replay.load(done, pipeline.keyframe_scan)
    if done is None:
        (folder / "config.yaml").write_text(dump_config(config))
    writer = ResultsWriter(folder, dataset.to_gt_frame, anchor, resume=done is not None)
    stamps = _stamps(dataset, config)
    show = get_viewer(config.viewer, viewer, save_rrd)  # chosen once: NullViewer unless asked for
    show.start(None if gt is None else geometry.inv(gt[0]) @ gt)
    run = _Run(dataset, pipeline, writer, stamps, config, odometry, show)
    n = len(dataset) if max_scans is None else min(max_scans, len(dataset))
    start = time.perf_counter()
    bar = tqdm(range(n), desc=f"pse-slam {dataset.name}", unit="scan", disable=not progress, dynamic_ncols=True)
    try:
        if done is not None:
            _replay(run, done, n)
        for i in bar:
            if done is not None and i < len(done.odometry):
                continue
            run.step(i)
            bar.set_postfix(kf=len(pipeline.keyframes), loops=pipeline.graph.num_loops)
        run.drain()
        pipeline.close()  # KISS-ICP's worker is done: its peak memory is counted below
        if not pipeline.odom_poses:
            raise BadScanError(getattr(dataset, "root", dataset.name), "no readable scan in the sequence")
        run.write_loops(pipeline.finish())
        show.on_finish(pipeline)
        poses = run.flush()
        pipeline.graph.write_g2o(folder / "graph.g2o")
        writer.write_odometry_edges(pipeline.odometry_edges)
        metrics = run_metrics(pipeline, dataset, poses, stamps, run.skipped, time.perf_counter() - start)
        metrics["skipped_timestamps"] = run.bad_stamps
        if getattr(dataset, "ends_early_s", None) is not None:
            metrics["topic_ends_before_bag_s"] = dataset.ends_early_s
        metrics.update(peak_memory_mb())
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
        run.finish_interrupted()
        if pipeline.odom_poses:  # keep the optimised poses of what was processed
            run.flush()
            pipeline.graph.write_g2o(folder / "graph.g2o")
        raise
    finally:
        pipeline.close()
        bar.close()
        writer.close()
        show.close()
    _write_report(folder, pipeline, dataset, len(poses), config)
    accepted = sum(r.result.accepted for r in pipeline.loops)
    return RunSummary(folder, len(pipeline.odom_poses), len(pipeline.keyframes), run.skipped,
                      accepted, len(pipeline.loops) - accepted, metrics)


def _write_report(folder: Path, pipeline: SlamPipeline, dataset: Dataset, n: int, config: SlamConfig) -> None:
    """retrieval.csv, ground_truth_kitti.txt, plots and report.html (slam/report/html.py): extras that
    are rebuilt from the folder by `pse-slam report`, so a failure here is a warning, never the run's."""
    from slam.report.html import write_report
    from slam.report.data import RETRIEVAL, write_ground_truth, write_retrieval

    try:
        gt = dataset.gt_poses
        gt = gt[:n] if gt is not None and len(gt) >= n else None
        if pipeline.loop_closer is not None:
            write_retrieval(folder / RETRIEVAL, pipeline.loop_closer.queries, [k.scan for k in pipeline.keyframes], gt)
        if gt is not None:
            write_ground_truth(folder, dataset.to_gt_frame(gt))
        if config.output.report:
            write_report(folder)
    except Exception as e:  # noqa: BLE001 - the run's own files are written; these are extras
        logger.warning("%s: plots / report not written (%s: %s)", folder, type(e).__name__, e)
