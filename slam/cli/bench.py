"""`pse-slam bench ...`: places, slam (per local map), session, relocalize, pipeline, scale.
Commands parse options and print tables; the measuring is in slam/bench/."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from slam.cli.app import DATA_ARG, DESC_OPT, LOADER_OPT, SEQ_OPT, TOPIC_OPT, SET_OPT, cli_config, csv_list, known_world, bench_app, print_table, simulate_with_bar, user_errors

@bench_app.command("places")
@user_errors
def bench_places(output: Optional[Path] = typer.Option(None, "--output", "-o", help="results folder (default "
                                                       "results/bench_places/<time>); an existing one resumes"),
                 seeds: Optional[str] = typer.Option(None, help="world seeds, comma-separated (default 1000,1001)"),
                 spacing: Optional[float] = typer.Option(None, help="minimum distance between places, m (default 25)"),
                 shifts: Optional[str] = typer.Option(None, help="query shifts, m (default 0,2,4,6,8,10)"),
                 turns: Optional[str] = typer.Option(None, help="query turns, deg (default 0,45,90,135,180)"),
                 max_places: Optional[int] = typer.Option(None, "--max-places", help="places per world (default all)"),
                 world: str = typer.Option("town", "--world", help="world family of the seeds: town, suburb, "
                                           "industrial (or an aliasing world)"),
                 methods: Optional[str] = typer.Option(None, help="comma-separated method names (default all)"),
                 local_maps: Optional[str] = typer.Option(
                     None, "--local-maps", help="compare local-map kinds on drive passes with traffic, e.g. "
                                                "dom,accumulate,scan (rows named method@kind)"),
                 quick: bool = typer.Option(False, "--quick", help="1 world, 6 places, shifts 0,4, turns 0,180, "
                                                                  "scan-context and fast-histogram"),
                 resume: bool = typer.Option(True, help="reuse compatible rows already in --output"),
                 progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Place-recognition recall@1/@10/@1% per (shift, turn) cell on unseen synthetic worlds, as the paper."""
    import time

    from slam.bench.places import make_setup, resolve_methods, run_bench
    from slam.simulation.params import SimParams

    sim = {} if known_world(world) == "town" else {"sim": SimParams(world=world)}
    setup = make_setup(quick, seeds=csv_list(seeds, int), spacing_m=spacing, shifts_m=csv_list(shifts),
                       turns_deg=csv_list(turns), max_places=max_places, local_maps=csv_list(local_maps, str), **sim)
    names = resolve_methods(quick, csv_list(methods, str))
    output = output or Path("results/bench_places") / time.strftime("%Y%m%d_%H%M%S")
    result = run_bench(setup, names, output, resume=resume, progress=progress)
    for name, why in result.skipped.items():
        typer.secho(f"warning: {name} skipped ({why})", err=True, fg=typer.colors.YELLOW)
    _print_bench_table(result.summary["methods"])
    typer.echo(f"results: {result.folder}")


@bench_app.command("slam")
@user_errors
def bench_slam(data: Path = DATA_ARG, dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT,
               topic: Optional[str] = TOPIC_OPT, config: Optional[Path] = typer.Option(None, "--config", "-c"),
               output: Optional[Path] = typer.Option(None, "--output", "-o", help="folder (default "
                                                     "results/bench_slam/<time>); one results folder per kind"),
               local_maps: str = typer.Option("dom,accumulate,scan", "--local-maps", help="kinds to compare"),
               descriptor: Optional[str] = DESC_OPT,
               max_scans: Optional[int] = typer.Option(None, "--max-scans", help="stop after this many scans"),
               progress: bool = typer.Option(True, help="show progress bars")) -> None:
    """Run SLAM on one sequence once per local-map kind and compare ATE and loops side by side."""
    import time

    from rich.console import Console
    from rich.table import Table

    from slam.bench.local_maps import COLUMNS, compare_local_maps
    from slam.datasets import get_dataset

    kinds = csv_list(local_maps, str)
    cfg = cli_config(config, descriptor, kinds[0])  # validates the kind names through the config
    for k in kinds[1:]:
        cli_config(config, descriptor, k)
    output = output or Path("results/bench_slam") / time.strftime("%Y%m%d_%H%M%S")
    rows = compare_local_maps(lambda: get_dataset(dataloader, data, sequence=sequence, topic=topic), cfg, kinds,
                              output, progress=progress, max_scans=max_scans)
    table = Table(title=f"SLAM per local map: {data}")
    for col in COLUMNS:
        table.add_column(col, justify="left" if col == "local_map" else "right")
    for r in rows:
        table.add_row(*(f"{v:.3f}" if isinstance(v, float) else str(v) for v in (r[c] for c in COLUMNS)))
    Console(width=None if Console().is_terminal else 150).print(table)
    typer.echo(f"results: {output}")


def _print_bench_table(methods: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    from slam.bench.places import PAPER_MAX_SHIFT_M, PAPER_MAX_TURN_DEG

    table = Table(title=f"place recognition: recall averaged over shifts 0-{PAPER_MAX_SHIFT_M:g} m x turns "
                        f"0-{PAPER_MAX_TURN_DEG:g} deg; R@1 all: every cell; ms: describe() wall time per map")
    for col in ("method", "R@1", "R@10", "R@1%", "R@1 all", "ms", "ms p95", "cpu ms", "places", "queries"):
        table.add_column(col, justify="left" if col == "method" else "right", no_wrap=col == "method")
    for name, m in methods.items():
        paper = m["paper_cells"] or dict.fromkeys(("recall@1", "recall@10", "recall@1%"), float("nan"))
        table.add_row(name, *(f"{paper[k]:.3f}" for k in ("recall@1", "recall@10", "recall@1%")),
                      f"{m['all_cells']['recall@1']:.3f}", f"{m['ms_mean']:.1f}", f"{m['ms_p95']:.1f}",
                      f"{m['cpu_ms_mean']:.1f}",
                      str(m["places"]), str(m["queries"]))
    wide = None if Console().is_terminal else 130  # logs and pipes get the whole table
    Console(width=wide).print(table)


@bench_app.command("session")
@user_errors
def bench_session(output: Path = typer.Option(Path("results/bench_session"), "--output", "-o"),
                  seed: int = typer.Option(1, help="world seed"),
                  scans: Optional[int] = typer.Option(None, help="scans of the drive (default: the full route)"),
                  first: float = typer.Option(0.67, help="session A: this leading fraction of the drive"),
                  second: float = typer.Option(0.33, help="session B: from this fraction to the end"),
                  progress: bool = typer.Option(True)) -> None:
    """A second session joined to a saved first one, against a single run over both (ATE)."""
    import json

    from slam.bench.sessions import bench_join

    typer.echo(json.dumps(bench_join(output, seed, scans, first, second, progress=progress), indent=2))


@bench_app.command("relocalize")
@user_errors
def bench_relocalize_cmd(output: Path = typer.Option(Path("results/bench_relocalize"), "--output", "-o"),
                         seed: int = typer.Option(1, help="world seed"),
                         queries: int = typer.Option(100, help="query scans near the mapped route"),
                         unmapped: int = typer.Option(40, help="query scans in unmapped places (each kind)"),
                         progress: bool = typer.Option(True)) -> None:
    """Relocalization of single scans within 5 m of a mapped route at any heading, and "lost" elsewhere."""
    import json

    from slam.bench.sessions import bench_relocalize

    typer.echo(json.dumps(bench_relocalize(output, seed, queries=queries, unmapped_queries=unmapped,
                                           progress=progress), indent=2))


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
    from slam.bench.pipeline import TABLE_COLUMNS, bench_pipeline, save_report, table_rows
    from slam.bench.progress import progress_bar
    from slam.datasets import get_dataset
    from slam.bench.overrides import load_with_overrides, sweep

    overrides = sweep(sets)
    if len(overrides) != 1:
        raise typer.BadParameter("bench pipeline takes one value per --set (use `pse-slam batch` to sweep)")
    cfg = load_with_overrides(config, overrides[0])
    if dataloader == "kitti" and not (data / "sequences" / sequence).is_dir():
        from slam.simulation import simulate as run_simulation

        simulate_with_bar(run_simulation, data, 0, None)
    bar, report_progress = progress_bar("bench pipeline", "it", progress)
    try:
        report = bench_pipeline(get_dataset(dataloader, data, sequence=sequence), cfg, scans, report_progress,
                                baseline=baseline)
    finally:
        bar.close()
    report["command"] = {"data": str(data), "sequence": sequence, "scans": scans, "set": sets}
    output = output or Path("results/bench_pipeline") / f"{time.strftime('%Y%m%d_%H%M%S')}.json"
    save_report(report, output)
    print_table(f"per stage: {report['num_scans']} scans, {report['num_keyframes']} keyframes "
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
                    wrong_share: float = typer.Option(0.05, help="share of the loops that are wrong"),
                    consistency: bool = typer.Option(True, help="the default back-end (gate and group check in "
                                                                "front of the graph); --no-consistency: the bare graph"),
                    compare: bool = typer.Option(False, help="both back-ends, interleaved on the same measurements"),
                    backend: str = typer.Option("auto", help="descriptor index: auto | faiss | numpy"),
                    config: Optional[Path] = typer.Option(None, "--config", "-c"),
                    seed: int = typer.Option(0),
                    output: Optional[Path] = typer.Option(None, "--output", "-o", help="JSON report"),
                    progress: bool = typer.Option(True)) -> None:
    """Retrieval, graph update (the default back-end's, consistency checks included) and memory as a
    synthetic map grows (no scans)."""
    from slam.bench.scale import BACKENDS, print_report, replay
    from slam.bench.progress import progress_bar
    from slam.config import load_config

    marks = [int(v) for v in checkpoints.split(",") if v.strip()]
    backends = BACKENDS if compare else ("checks",) if consistency else ("bare",)
    bar, report_progress = progress_bar("bench scale", "kf", progress)
    try:
        result = replay(load_config(config), size=size, checkpoints=marks, window=window, seed=seed,
                        loop_every=loop_every, index_backend=backend, progress=report_progress, backends=backends,
                        wrong_share=wrong_share)
    finally:
        bar.close()
    print_report(result)
    output = output or Path("results/bench_scale") / f"{time.strftime('%Y%m%d_%H%M%S')}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2))
    typer.echo(f"report: {output}")

