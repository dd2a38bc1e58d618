"""`pse-slam batch`: many sequences x config sweeps in parallel (Dask), one comparison table."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from slam.cli.app import LOADER_OPT, SET_OPT, app, print_table, user_errors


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
    from slam.bench.batch import COLUMNS, make_jobs, run_batch
    from slam.bench.overrides import load_with_overrides, sweep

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
    print_table(f"batch: {len(rows)} jobs", shown, [[r[c] for c in shown] for r in rows])
    typer.echo(f"table: {output / 'batch.csv'}")

