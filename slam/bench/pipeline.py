"""`pse-slam bench pipeline`: time per stage, per frame and per keyframe, of the full SLAM loop.

The pipeline's own StageTimer is swapped for a `FrameTimer` that also notes which frame and which
keyframe each sample belongs to; the descriptor's sub-steps (semantics, projection, network, and
pse-match-sc's Scan Context part) and the keyframe local-map build are timed by wrapping them from
outside, so the pipeline is unchanged.
Keyframe stages are grouped per keyframe: from the start of one keyframe's loop closing (its
descriptor) to the next's, which also holds the graph update that added the next keyframe.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from slam.config import SlamConfig
from slam.errors import BadScanError
from slam.odometry.deskew import resolve_azimuth_times, sweep_times
from slam.pipeline import SlamPipeline
from slam.runner import InFlight
from slam.timing import StageTimer, peak_memory_mb

FRAME_STAGES = ("read", "odometry", "odometry_wait", "deskew", "local_map")
# (stage, parent): sub-stages are inside their parent's time and are not added to totals
SUB_STAGES = {"semantics": "descriptor", "projection": "descriptor", "network": "descriptor",
              "scan_context": "descriptor", "local_map_build": "local_map"}
LOOP_STAGES = ("descriptor", "retrieval", "verification", "graph_update")


class FrameTimer(StageTimer):
    """A StageTimer whose samples also carry the current frame (set by the caller) and keyframe:
    a `group_start` sample (the keyframe's map build, which comes right before its loop closing)
    starts a new keyframe."""

    def __init__(self, group_start: str = "local_map_build") -> None:
        super().__init__()
        self.group_start = group_start
        self.frame = 0
        self.keyframe = -1
        self.records: list[tuple[str, int, int, float]] = []  # stage, frame, keyframe, seconds

    @contextmanager
    def __call__(self, stage: str):
        if stage == self.group_start:
            self.keyframe += 1
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - start)

    def add(self, stage: str, seconds: float) -> None:
        self.samples[stage].append(seconds)
        self.records.append((stage, self.frame, self.keyframe, seconds))


def _timed(fn, timer: FrameTimer, stage: str):
    def wrapper(*args, **kwargs):
        with timer(stage):
            return fn(*args, **kwargs)

    return wrapper


@contextmanager
def instrumented(pipeline: SlamPipeline, timer: FrameTimer):
    """Give the pipeline `timer` and time the descriptor's sub-steps and the keyframe map build."""
    import loopclosure.descriptors.pse_match as pse_match_module

    pipeline.timer = timer
    pipeline.local_map.build = _timed(pipeline.local_map.build, timer, "local_map_build")
    closer = pipeline.loop_closer
    saved_projection = pse_match_module.spherical_projection
    if closer is not None:
        closer.timer = timer
        desc = closer.descriptor
        pse, sc = getattr(desc, "pse", None), getattr(desc, "sc", None)  # pse-match-sc's two parts
        for part in (p for p in (desc, pse) if p is not None):
            for method, stage in (("attributes", "semantics"), ("describe_grids", "network")):
                if hasattr(part, method):
                    setattr(part, method, _timed(getattr(part, method), timer, stage))
        if sc is not None:
            sc.describe = _timed(sc.describe, timer, "scan_context")
        pse_match_module.spherical_projection = _timed(saved_projection, timer, "projection")
    try:
        yield
    finally:
        pse_match_module.spherical_projection = saved_projection


def _stats(ms: np.ndarray) -> dict:
    if ms.size == 0:
        return {"count": 0, "median_ms": None, "p95_ms": None, "mean_ms": None, "total_s": 0.0}
    return {"count": int(ms.size), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "mean_ms": float(ms.mean()), "total_s": float(ms.sum() / 1e3)}


def stage_report(timer: FrameTimer, num_frames: int, parallel: tuple[str, ...] = ()) -> dict:
    """Per stage: `per` (frame or keyframe), stats over per-frame / per-keyframe sums (ms), the
    mean per frame (ms) and share of the top-level total; plus totals per frame and per keyframe.
    parallel: stages timed in another process (background odometry), beside the others: they
    get no share and are left out of the totals (their wait, `odometry_wait`, is in)."""
    recs = [r for r in timer.records if r[0] not in parallel]
    num_kf = max(timer.keyframe + 1, 1)
    top_total = sum(dt for s, _, _, dt in recs if s not in SUB_STAGES)
    stages, per_call = {}, timer.summary()
    for stage in dict.fromkeys(s for s, _, _, _ in timer.records):
        per_frame = stage in FRAME_STAGES
        sums = np.zeros(num_frames if per_frame else num_kf)
        for s, f, k, dt in timer.records:
            if s == stage:
                sums[min(f, num_frames - 1) if per_frame else max(k, 0)] += dt * 1e3
        total = sums.sum() / 1e3
        stages[stage] = {"per": "frame" if per_frame else "keyframe", **_stats(sums),
                         "calls": len(timer.samples[stage]), "per_call": per_call[stage],
                         "ms_per_frame": float(sums.sum() / num_frames),
                         "share": (float(total / top_total) if top_total and stage not in SUB_STAGES
                                   and stage not in parallel else None),
                         "inside": SUB_STAGES.get(stage)}
    frame_tot, kf_tot = np.zeros(num_frames), np.zeros(num_kf)
    for s, f, k, dt in recs:
        if s not in SUB_STAGES:
            frame_tot[min(f, num_frames - 1)] += dt * 1e3
        if s in LOOP_STAGES or s == "local_map_build":
            kf_tot[max(k, 0)] += dt * 1e3
    loop_s = sum(stages[s]["total_s"] for s in (*LOOP_STAGES, "local_map_build") if s in stages)
    odom_stage = "odometry_wait" if "odometry" in parallel else "odometry"
    odom_s = stages[odom_stage]["total_s"] if odom_stage in stages else 0.0
    return {"stages": stages, "frame_total": _stats(frame_tot), "keyframe_loop_closing": _stats(kf_tot),
            "timed_total_s": top_total,
            # loop closing = keyframe map build + descriptor + retrieval + verification + graph update
            "loop_closure_share": loop_s / top_total if top_total else None,
            "odometry_share": odom_s / top_total if top_total else None}


def _drive(pipeline: SlamPipeline, dataset, n: int, stamps: np.ndarray, timer: FrameTimer, progress=None) -> None:
    """Feed scans 0..n-1 as `pse-slam run` does (the runner's `InFlight` queue): read, submit to
    the odometry, and complete each scan once `odometry.max_ahead` more are in flight."""
    def complete(item) -> None:
        j, frame = item
        timer.frame = j
        if frame is None:
            pipeline.skip_scan(j)
        else:
            pipeline.complete_scan(j, frame, float(stamps[j]))
        if progress is not None:
            progress(j + 1, n)

    queue = InFlight(pipeline, complete)
    for i in range(n):
        timer.frame = i
        try:
            with timer("read"):
                frame = dataset[i]
        except BadScanError:
            frame = None
        queue.push(frame, (i, frame))
    queue.drain()


def odometry_baseline(dataset, config: SlamConfig, num_scans: int | None = None, progress=None
                      ) -> tuple[dict, np.ndarray]:
    """The odometry alone (`odometry.kind`: read + deskew + register, in this process), the reference for what loop
    closure adds: ({wall time, scans per second}, (N,4,4) poses of the scans read)."""
    from slam.odometry.kinds import make_odometry

    n = len(dataset) if num_scans is None else min(num_scans, len(dataset))
    odometry = make_odometry(config.data, config.odometry)
    azimuth = resolve_azimuth_times(config, dataset)
    poses = []
    start = time.perf_counter()
    for i in range(n):
        try:
            frame = dataset[i]
        except BadScanError:
            continue
        poses.append(odometry.register(frame.points, sweep_times(frame, azimuth)).T_world_scan)
        if progress is not None:
            progress(i + 1, n)
    wall = time.perf_counter() - start
    return {"num_scans": n, "wall_s": wall, "fps": n / wall}, np.stack(poses)


def bench_pipeline(dataset, config: SlamConfig, num_scans: int | None = None, progress=None,
                   baseline: bool = True) -> dict:
    """Run the SLAM loop over the first `num_scans` scans of `dataset` with per-stage timing,
    the odometry in a worker process when `odometry.background` (as `pse-slam run`); with `baseline`,
    the odometry alone on the same scans first (`odometry_baseline`), and what loop closure adds to
    it. progress(done, total) is called after each scan. Returns the JSON-ready report."""
    from slam.evaluation.trajectory import evaluate_trajectories

    n = len(dataset) if num_scans is None else min(num_scans, len(dataset))
    reference = odometry_baseline(dataset, config, n, progress)[0] if baseline else None
    background = config.odometry.background
    pipeline = SlamPipeline(config, resolve_azimuth_times(config, dataset), background_odometry=background)
    timer = FrameTimer()
    stamps = dataset.stamps()
    if stamps is None or len(stamps) < n:
        stamps = np.arange(len(dataset)) / config.data.scan_rate_hz
    start = time.perf_counter()
    try:
        with instrumented(pipeline, timer):
            _drive(pipeline, dataset, n, stamps, timer, progress)
            timer.frame = n - 1
            pipeline.finish()
    finally:
        pipeline.close()
    wall = time.perf_counter() - start
    report = {"num_scans": n, "num_keyframes": len(pipeline.keyframes), "wall_s": wall, "fps": n / wall,
              "background_odometry": background, "odometry_kind": config.odometry.kind,
              **peak_memory_mb(),
              "loops_verified": len(pipeline.loops),
              "loops_accepted": sum(r.result.accepted for r in pipeline.loops),
              "descriptor": config.loop_closure.descriptor, "local_map": config.local_map.kind,
              **stage_report(timer, n, parallel=("odometry",) if background else ())}
    if reference is not None:
        report["odometry_alone"] = reference
        # loop closure = everything after odometry: the full run's wall time over the odometry's alone
        report["loop_closure_adds"] = wall / reference["wall_s"] - 1.0
    gt = dataset.gt_poses
    if gt is not None and len(gt) >= len(pipeline.odom_poses):
        traj = evaluate_trajectories(gt[:len(pipeline.odom_poses)], pipeline.scan_poses(),
                                     odometry=np.stack(pipeline.odom_poses))
        report["ate_before_m"] = traj["before"]["ate_rmse_m"]
        report["ate_after_m"] = traj["after"]["ate_rmse_m"]
    return report


def save_report(report: dict, path: Path) -> None:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2))


TABLE_COLUMNS = ("stage", "per", "calls", "median ms", "p95 ms", "ms/frame", "share")


def table_rows(report: dict) -> list[tuple[str, ...]]:
    """Rows of the printed table: stages (sub-stages indented under their parent), then totals."""
    def fmt(v, spec=".1f"):
        return "-" if v is None else format(v, spec)

    rows = []
    stages = report["stages"]
    order = [s for s in stages if s not in SUB_STAGES]
    for stage in order:
        for name in [stage] + [s for s, parent in SUB_STAGES.items() if parent == stage and s in stages]:
            m = stages[name]
            label = name if name == stage else "  " + name
            rows.append((label, m["per"], str(m["calls"]), fmt(m["median_ms"]), fmt(m["p95_ms"]),
                         fmt(m["ms_per_frame"], ".2f"), fmt(m["share"] and 100 * m["share"], ".0f") + "%"
                         if m["share"] is not None else "-"))
    for label, key, per, count in (("frame total", "frame_total", "frame", report["num_scans"]),
                                   ("loop closing", "keyframe_loop_closing", "keyframe", report["num_keyframes"])):
        m = report[key]
        rows.append((label, per, str(count), fmt(m["median_ms"]), fmt(m["p95_ms"]),
                     fmt(m["total_s"] * 1e3 / max(report["num_scans"], 1), ".2f"), "-"))
    return rows
