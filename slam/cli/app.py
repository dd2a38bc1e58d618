"""The `pse-slam` app and what every command group shares: the option definitions, the config
loader and `user_errors`, which turns a SlamError into one line on stderr and exit status 1.
A leaf of the cli package: the command modules import it, it imports none of them."""
from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Optional

import typer

from slam import __version__
from slam.errors import SlamError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="LiDAR SLAM back-end with verified loop closure (KISS-ICP-style odometry, "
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


def cli_config(config: Optional[Path], descriptor: Optional[str], local_map: Optional[str] = None):
    from slam.config import load_config

    overrides = {"loop_closure": {"descriptor": descriptor}} if descriptor else {}
    if local_map:
        overrides["local_map"] = {"kind": local_map}
    return load_config(config, **overrides)



DATA_ARG = typer.Argument(..., help="Dataset root (KITTI root or sequence folder, NCLT session, bag, scan folder).")
LOADER_OPT = typer.Option("kitti", "--dataloader", "-d", help="kitti | nclt | rosbag | folder")
SEQ_OPT = typer.Option(None, "--sequence", "-s", help="KITTI sequence id, e.g. 00")
TOPIC_OPT = typer.Option(None, "--topic", help="PointCloud2 topic of a bag (default: the only one)")
DESC_OPT = typer.Option(None, "--descriptor", help="loop descriptor: pse-match-sc (default: PSE-Match and Scan Context together), pse-match, scan-context, m2dp, fast-histogram")
LOCAL_MAP_OPT = typer.Option(None, "--local-map", help="keyframe local map: dom | accumulate | scan (default: the config's)")
VIEWER_OPT = typer.Option(False, "--viewer", help="stream the run to a live rerun viewer (rerun-sdk)")
SAVE_RRD_OPT = typer.Option(None, "--save-rrd", help="write a rerun recording of the run here (open it: rerun FILE.rrd)")
# --- pse-slam bench: benchmarks (logic in slam/bench/places.py) ---
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (place recognition, SLAM per local map).")
app.add_typer(bench_app, name="bench")


def csv_list(text: Optional[str], kind=float):
    """'0,2,4' -> [0.0, 2.0, 4.0]; None stays None (the setup's default)."""
    if text is None:
        return None
    try:
        return [kind(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated {kind.__name__} values, got {text!r}") from None



def known_world(name: str) -> str:
    """`name` if it is a world kind of the simulator (slam.simulation.params.WorldKind), else ConfigError."""
    from typing import get_args

    from slam.errors import ConfigError
    from slam.simulation.params import WorldKind

    if name not in get_args(WorldKind):
        raise ConfigError(f"unknown world {name!r} (one of {', '.join(get_args(WorldKind))})")
    return name


def int_ranges(text: str) -> list[int]:
    """'100-103,900' -> [100, 101, 102, 103, 900]."""
    out = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            lo, _, hi = part.partition("-")
            out.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise typer.BadParameter(f"expected seeds like 100-107,900, got {text!r}") from None
    return out


def simulate_with_bar(run_simulation, output: Path, seed: int, scans: Optional[int], params=None) -> Path:
    from slam.bench.progress import progress_bar

    bar, progress = progress_bar("simulate")
    try:
        return run_simulation(Path(output), seed, num_scans=scans, params=params, progress=progress)
    finally:
        bar.close()


SET_OPT = typer.Option([], "--set", help="config override section.key=value; comma-separated values sweep "
                                         "(e.g. --set loop_closure.descriptor=pse-match,scan-context)")


def print_table(title: str, columns, rows) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for i, col in enumerate(columns):
        table.add_column(col, justify="left" if i == 0 else "right", no_wrap=i == 0)
    for r in rows:
        table.add_row(*("-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v) for v in r))
    Console(width=None if Console().is_terminal else 160).print(table)
