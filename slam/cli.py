"""The `pse-slam` command. Library errors become one line on stderr and exit status 1."""
from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Optional

import typer

from slam import __version__
from slam.errors import SlamError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="LiDAR SLAM back-end with verified loop closure (KISS-ICP odometry, "
                       "Scan Context / PSE-Match loop candidates, ICP verification, GTSAM iSAM2).")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pse-slam {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the version and exit."),
         verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def user_errors(fn):
    """Turn SlamError into `error: <message>` and exit status 1, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SlamError as e:
            typer.secho(f"error: {e}", err=True, fg=typer.colors.RED)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.secho("interrupted: the results folder keeps what was written so far", err=True)
            raise typer.Exit(130) from None

    return wrapper


def _config(config: Optional[Path], descriptor: Optional[str]):
    from slam.config import load_config

    overrides = {"loop_closure": {"descriptor": descriptor}} if descriptor else {}
    return load_config(config, **overrides)


def _print_summary(summary) -> None:
    typer.echo(f"results: {summary.folder}")
    typer.echo(f"scans {summary.num_scans} (skipped {summary.skipped}), keyframes {summary.num_keyframes}, "
               f"loops accepted {summary.loops_accepted}, rejected {summary.loops_rejected}")
    m = summary.metrics
    traj = m.get("trajectory")
    if traj:
        before, after = traj["before"]["ate_rmse_m"], traj["after"]["ate_rmse_m"]
        typer.echo(f"ATE (SE(3)-aligned RMSE): before loop closure {before:.3f} m, after {after:.3f} m "
                   f"({after / before:.2f}x)" if before else f"ATE after {after:.3f} m")
        typer.echo(f"wrong loops (> 1 m or > 5 deg off ground truth): {m['loops'].get('wrong', 0)}")
    typer.echo(f"{m['fps']:.1f} scans/s, peak memory {m['peak_memory_mb']:.0f} MB")


DATA_ARG = typer.Argument(..., help="Dataset root (KITTI root or sequence folder, NCLT session, bag, scan folder).")
LOADER_OPT = typer.Option("kitti", "--dataloader", "-d", help="kitti | nclt | rosbag | folder")
SEQ_OPT = typer.Option(None, "--sequence", "-s", help="KITTI sequence id, e.g. 00")
TOPIC_OPT = typer.Option(None, "--topic", help="PointCloud2 topic of a bag (default: the only one)")
DESC_OPT = typer.Option(None, "--descriptor", help="loop descriptor (default from config: scan-context)")


@app.command()
@user_errors
def run(data: Path = DATA_ARG, dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT,
        topic: Optional[str] = TOPIC_OPT, config: Optional[Path] = typer.Option(None, "--config", "-c"),
        output: Optional[Path] = typer.Option(None, "--output", "-o", help="results folder (default results/<time>_<name>)"),
        descriptor: Optional[str] = DESC_OPT,
        max_scans: Optional[int] = typer.Option(None, "--max-scans", help="stop after this many scans"),
        progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Run full SLAM with loop closure on a sequence and write the results folder."""
    from slam.datasets import get_dataset
    from slam.runner import run_sequence

    cfg = _config(config, descriptor)
    dataset = get_dataset(dataloader, data, sequence=sequence, topic=topic)
    _print_summary(run_sequence(dataset, cfg, output, progress=progress, max_scans=max_scans))


@app.command()
@user_errors
def simulate(output: Path = typer.Argument(..., help="folder to write the KITTI-layout world into"),
             seed: int = typer.Option(0, help="world seed (same seed, same bytes)"),
             scans: Optional[int] = typer.Option(None, help="number of scans (default: the full route)")) -> None:
    """Write a synthetic town sequence (64-beam scans, labels, ground truth) in the KITTI layout."""
    from slam.simulation import simulate as run_simulation

    seq = _simulate_with_bar(run_simulation, output, seed, scans)
    typer.echo(f"wrote {seq}  (run it: pse-slam run {output} --sequence 00)")


def _simulate_with_bar(run_simulation, output: Path, seed: int, scans: Optional[int]) -> Path:
    from tqdm import tqdm

    bar = tqdm(desc="simulate", unit="scan", dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        return run_simulation(Path(output), seed, num_scans=scans, progress=progress)
    finally:
        bar.close()


@app.command()
@user_errors
def demo(output: Optional[Path] = typer.Option(None, "--output", "-o", help="results folder"),
         data_dir: Path = typer.Option(Path("data/demo"), help="where the synthetic world is written (reused if present)"),
         seed: int = typer.Option(0), scans: Optional[int] = typer.Option(None),
         descriptor: Optional[str] = DESC_OPT, config: Optional[Path] = typer.Option(None, "--config", "-c")) -> None:
    """Build the built-in synthetic world and run everything on it, offline."""
    from slam.datasets import get_dataset
    from slam.runner import run_sequence
    from slam.simulation import simulate as run_simulation

    cfg = _config(config, descriptor)
    _simulate_with_bar(run_simulation, data_dir, seed, scans)
    dataset = get_dataset("kitti", data_dir, sequence="00")
    _print_summary(run_sequence(dataset, cfg, output))


@app.command()
@user_errors
def describe(data: Path = DATA_ARG, dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT,
             topic: Optional[str] = TOPIC_OPT, descriptor: str = typer.Option("scan-context", "--descriptor"),
             output: Path = typer.Option(..., "--output", "-o", help="output .npy, one row per scan"),
             config: Optional[Path] = typer.Option(None, "--config", "-c")) -> None:
    """Compute one global descriptor per scan (rows comparable by Euclidean distance)."""
    from slam.datasets import get_dataset
    from slam.describe import describe_sequence

    cfg = _config(config, descriptor)
    dataset = get_dataset(dataloader, data, sequence=sequence, topic=topic)
    rows = describe_sequence(dataset, cfg, output)
    typer.echo(f"wrote {output}: {rows.shape[0]} x {rows.shape[1]} ({descriptor})")


@app.command()
@user_errors
def evaluate(gt: Path = typer.Argument(..., help="ground-truth poses (KITTI or TUM)"),
             est: Path = typer.Argument(..., help="estimated poses (KITTI or TUM)"),
             odometry: Optional[Path] = typer.Option(None, help="a 'before loop closure' trajectory to compare"),
             json_out: Optional[Path] = typer.Option(None, "--json", help="also write the metrics here")) -> None:
    """ATE, RPE and KITTI relative error of EST against GT (SE(3) alignment, no scale)."""
    import json

    from slam.evaluation_io import evaluate_files

    result = evaluate_files(gt, est, odometry_path=odometry)
    text = json.dumps(result, indent=2, default=float)
    if json_out:
        json_out.write_text(text)
    typer.echo(text)


@app.command("dump-config")
@user_errors
def dump_config_cmd(config: Optional[Path] = typer.Option(None, "--config", "-c", help="merge this file over the defaults")) -> None:
    """Print the full configuration (defaults, or a file merged over them) as YAML."""
    from slam.config import dump_config, load_config

    typer.echo(dump_config(load_config(config)), nl=False)
