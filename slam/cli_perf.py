"""Commands for time and scale: `pse-slam bench pipeline`, `pse-slam bench scale`, `pse-slam batch`.

Registered on the app of slam/cli.py (imported at its end); logic in slam/bench_pipeline.py,
slam/bench_scale.py and slam/batch.py.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from slam.cli import LOADER_OPT, _simulate_with_bar, app, bench_app, user_errors

SET_OPT = typer.Option([], "--set", help="config override section.key=value; comma-separated values sweep "
                                         "(e.g. --set loop_closure.descriptor=pse-match,scan-context)")


def _print_table(title: str, columns, rows) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for i, col in enumerate(columns):
        table.add_column(col, justify="left" if i == 0 else "right", no_wrap=i == 0)
    for r in rows:
        table.add_row(*("-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v) for v in r))
    Console(width=None if Console().is_terminal else 160).print(table)


def _bar(desc: str, show: bool):
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit="it", dynamic_ncols=True, disable=not show)

    def progress(done: int, total: int) -> None:
        bar.total, bar.n = total, done
        bar.refresh()

    return bar, progress


@bench_app.command("pipeline")
@user_errors
def bench_pipeline_cmd(data: Path = typer.Option(Path("data/demo"), help="KITTI-layout root; the demo world "
                                                 "(`pse-slam simulate`, seed 0) is written there when absent"),
                       sequence: str = typer.Option("00", "--sequence", "-s"), dataloader: str = LOADER_OPT,
                       scans: Optional[int] = typer.Option(None, help="use only the first N scans"),
                       config: Optional[Path] = typer.Option(None, "--config", "-c"),
                       sets: list[str] = SET_OPT,
                       output: Optional[Path] = typer.Option(None, "--output", "-o", help="JSON report (default "
                                                             "results/bench_pipeline/<time>.json)"),
                       baseline: bool = typer.Option(True, help="first run the odometry alone on the same scans: "
                                                     "what loop closure adds to it"),
                       progress: bool = typer.Option(True)) -> None:
    """Time per stage (per frame / per keyframe, median and p95), fps and peak memory of full SLAM."""
    from slam.bench_pipeline import TABLE_COLUMNS, bench_pipeline, save_report, table_rows
    from slam.datasets import get_dataset
    from slam.overrides import load_with_overrides, sweep

    overrides = sweep(sets)
    if len(overrides) != 1:
        raise typer.BadParameter("bench pipeline takes one value per --set (use `pse-slam batch` to sweep)")
    cfg = load_with_overrides(config, overrides[0])
    if dataloader == "kitti" and not (data / "sequences" / sequence).is_dir():
        from slam.simulation import simulate as run_simulation

        _simulate_with_bar(run_simulation, data, 0, None)
    bar, report_progress = _bar("bench pipeline", progress)
    try:
        report = bench_pipeline(get_dataset(dataloader, data, sequence=sequence), cfg, scans, report_progress,
                                baseline=baseline)
    finally:
        bar.close()
    report["command"] = {"data": str(data), "sequence": sequence, "scans": scans, "set": sets}
    output = output or Path("results/bench_pipeline") / f"{time.strftime('%Y%m%d_%H%M%S')}.json"
    save_report(report, output)
    _print_table(f"per stage: {report['num_scans']} scans, {report['num_keyframes']} keyframes "
                 f"({report['descriptor']}, {report['local_map']} local map)", TABLE_COLUMNS, table_rows(report))
    ate = (f", ATE {report['ate_before_m']:.3f} m -> {report['ate_after_m']:.3f} m" if "ate_after_m" in report else "")
    where = "in a worker process" if report["background_odometry"] else "in this process"
    typer.echo(f"{report['fps']:.2f} scans/s (odometry {report['odometry_kind']} {where}), peak memory {report['peak_memory_mb']:.0f} MB, "
               f"loops accepted {report['loops_accepted']}/{report['loops_verified']}{ate}; time share: loop closing "
               f"{100 * report['loop_closure_share']:.0f}%, odometry {100 * report['odometry_share']:.0f}%")
    if "odometry_alone" in report:
        typer.echo(f"{report['odometry_kind']} alone: {report['odometry_alone']['fps']:.2f} scans/s; the whole pipeline takes "
                   f"{100 * report['loop_closure_adds']:+.0f}% on top of it (target: at most +30%)")
    typer.echo(f"report: {output}")


@bench_app.command("scale")
@user_errors
def bench_scale_cmd(size: int = typer.Option(10000, help="keyframes to replay"),
                    checkpoints: str = typer.Option("1000,2000,5000,10000", help="report at these map sizes"),
                    window: int = typer.Option(500, help="stats over this many keyframes before each checkpoint"),
                    loop_every: int = typer.Option(5, help="at most one loop per this many keyframes"),
                    backend: str = typer.Option("auto", help="descriptor index: auto | faiss | numpy"),
                    config: Optional[Path] = typer.Option(None, "--config", "-c"),
                    seed: int = typer.Option(0),
                    output: Optional[Path] = typer.Option(None, "--output", "-o", help="JSON report"),
                    progress: bool = typer.Option(True)) -> None:
    """Retrieval and iSAM2 graph-update time and memory as a synthetic map grows (no scans)."""
    from slam.bench_scale import replay
    from slam.config import load_config

    marks = [int(v) for v in checkpoints.split(",") if v.strip()]
    bar, report_progress = _bar("bench scale", progress)
    try:
        result = replay(load_config(config), size=size, checkpoints=marks, window=window, seed=seed,
                        loop_every=loop_every, index_backend=backend, progress=report_progress)
    finally:
        bar.close()
    def med(part):
        return None if part is None else part["median_ms"]

    rows = [(c["keyframes"], c["loops"], c["retrieval"]["median_ms"], c["retrieval"]["p95_ms"],
             c["graph_update"]["median_ms"], c["graph_update"]["p95_ms"], med(c["graph_update_no_loop"]),
             med(c["graph_update_with_loop"]), c["rss_mb"]) for c in result["checkpoints"]]
    _print_table(f"scale replay (index {result['params']['index_backend']}; ms over the last {window} keyframes; "
                 "targets at 10k: retrieval < 2 ms, graph update median < 20 ms, memory < 4 GB)",
                 ("keyframes", "loops", "retrieval med", "retrieval p95", "graph med", "graph p95",
                  "graph med, no loop", "graph med, loop", "RSS MB"), rows)
    output = output or Path("results/bench_scale") / f"{time.strftime('%Y%m%d_%H%M%S')}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2))
    typer.echo(f"report: {output}")


@app.command()
@user_errors
def batch(data: list[str] = typer.Argument(..., help="dataset roots, each optionally ROOT:SEQUENCE"),
          output: Path = typer.Option(Path("results/batch"), "--output", "-o", help="one results folder per job "
                                      "inside, and batch.csv; re-running skips jobs whose metrics.json exists"),
          dataloader: str = LOADER_OPT,
          sequence: list[str] = typer.Option([], "--sequence", "-s", help="sequences of roots given without one "
                                             "(repeat the option for several)"),
          config: Optional[Path] = typer.Option(None, "--config", "-c"), sets: list[str] = SET_OPT,
          max_scans: Optional[int] = typer.Option(None, "--max-scans"),
          address: Optional[str] = typer.Option(None, "--address", help="an existing Dask scheduler, e.g. "
                                                "tcp://host:8786 (default: a LocalCluster on this machine)"),
          workers: Optional[int] = typer.Option(None, help="LocalCluster worker processes (default: CPU count)"),
          dry_run: bool = typer.Option(False, "--dry-run", help="list the jobs and exit")) -> None:
    """Run many sequences and config sweeps in parallel (Dask) and print one comparison table."""
    from slam.batch import COLUMNS, make_jobs, run_batch
    from slam.overrides import load_with_overrides, sweep

    combos = sweep(sets)
    for overrides in combos:  # every combination must be a valid config before anything runs
        load_with_overrides(config, overrides)
    jobs = make_jobs(data, output, dataloader, sequence or None, combos, config, max_scans)
    if dry_run:
        for j in jobs:
            typer.echo(f"{j.name}: {j.data} {j.sequence or ''} {j.overrides} -> {j.folder}")
        return
    rows = run_batch(jobs, output / "batch.csv", address=address, workers=workers,
                     on_row=lambda r: typer.echo(f"{r['job']}: {r['status']}", err=True))
    shown = [c for c in COLUMNS if c not in ("data", "folder")]
    _print_table(f"batch: {len(rows)} jobs", shown, [[r[c] for c in shown] for r in rows])
    typer.echo(f"table: {output / 'batch.csv'}")
