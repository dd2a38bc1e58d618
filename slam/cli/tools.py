"""`pse-slam evaluate`, `report` and `dump-config`: files in, numbers and pages out."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from slam.cli.app import app, user_errors


@app.command()
@user_errors
def evaluate(gt: Path = typer.Argument(..., help="ground-truth poses (KITTI or TUM)"),
             est: Path = typer.Argument(..., help="estimated poses (KITTI or TUM)"),
             odometry: Optional[Path] = typer.Option(None, help="a 'before loop closure' trajectory to compare"),
             json_out: Optional[Path] = typer.Option(None, "--json", help="also write the metrics here")) -> None:
    """ATE, RPE and KITTI relative error of EST against GT (SE(3) alignment, no scale)."""
    import json

    from slam.evaluation.files import evaluate_files

    result = evaluate_files(gt, est, odometry_path=odometry)
    text = json.dumps(result, indent=2, default=float)
    if json_out:
        json_out.write_text(text)
    typer.echo(text)


@app.command()
@user_errors
def report(results: list[Path] = typer.Argument(..., help="results folders written by `pse-slam run`"),
           output: Optional[Path] = typer.Option(None, "--output", "-o", help="with several folders: the comparison "
                                                 "page (default results/comparison_<time>.html)"),
           gt: Optional[Path] = typer.Option(None, "--gt", help="one folder: ground truth (KITTI poses, the folder's "
                                             "frame) for a folder written without ground_truth_kitti.txt"),
           replot: bool = typer.Option(False, "--replot", help="redraw the plots from the folder's files")) -> None:
    """report.html in each results folder (metrics, plots, loops, config); several folders are also
    compared side by side on one page. Every page is self-contained (opens offline)."""
    import time

    from slam.errors import ConfigError
    from slam.report.html import write_comparison, write_report

    if gt is not None and len(results) > 1:
        raise ConfigError("--gt goes with one results folder")
    for folder in results:
        typer.echo(f"wrote {write_report(folder, gt_file=gt, replot=replot)}")
    if len(results) > 1:
        output = output or Path("results") / f"comparison_{time.strftime('%Y%m%d_%H%M%S')}.html"
        typer.echo(f"wrote {write_comparison(results, output)}")


@app.command("dump-config")
@user_errors
def dump_config_cmd(config: Optional[Path] = typer.Option(None, "--config", "-c", help="merge this file over the defaults")) -> None:
    """Print the full configuration (defaults, or a file merged over them) as YAML."""
    from slam.config import dump_config, load_config

    typer.echo(dump_config(load_config(config)), nl=False)


