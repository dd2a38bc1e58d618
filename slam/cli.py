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


def _config(config: Optional[Path], descriptor: Optional[str], local_map: Optional[str] = None):
    from slam.config import load_config

    overrides = {"loop_closure": {"descriptor": descriptor}} if descriptor else {}
    if local_map:
        overrides["local_map"] = {"kind": local_map}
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
DESC_OPT = typer.Option(None, "--descriptor", help="loop descriptor: pse-match (default), scan-context, m2dp, fast-histogram")
LOCAL_MAP_OPT = typer.Option(None, "--local-map", help="keyframe local map: dom | accumulate | scan (default: the config's)")
VIEWER_OPT = typer.Option(False, "--viewer", help="stream the run to a live rerun viewer (rerun-sdk)")
SAVE_RRD_OPT = typer.Option(None, "--save-rrd", help="write a rerun recording of the run here (open it: rerun FILE.rrd)")


@app.command()
@user_errors
def run(data: Path = DATA_ARG, dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT,
        topic: Optional[str] = TOPIC_OPT, config: Optional[Path] = typer.Option(None, "--config", "-c"),
        output: Optional[Path] = typer.Option(None, "--output", "-o", help="results folder (default results/<time>_<name>)"),
        descriptor: Optional[str] = DESC_OPT, local_map: Optional[str] = LOCAL_MAP_OPT,
        odometry: Optional[Path] = typer.Option(
            None, "--odometry", help="your odometry instead of ours: a KITTI or TUM pose file (frame: see "
                                     "--odometry-frame), paired with scans by index or timestamp (odometry.external.match)"),
        odometry_frame: str = typer.Option("gt", help="frame of the --odometry poses: gt = the dataset's ground-truth "
                                                      "frame (KITTI: left camera), sensor = the LiDAR"),
        odometry_topic: Optional[str] = typer.Option(
            None, help="rosbag: take the odometry from this nav_msgs/Odometry or tf topic of the same bag"),
        tf_child: Optional[str] = typer.Option(None, help="with a tf --odometry-topic: the child frame (the LiDAR's)"),
        session: Optional[Path] = typer.Option(None, "--session", help="a saved session to close loops into (kept fixed)"),
        save_session: Optional[Path] = typer.Option(None, "--save-session", help="save this run (joined with --session) here"),
        start_scan: int = typer.Option(0, "--start-scan", help="skip the scans before this index"),
        max_scans: Optional[int] = typer.Option(None, "--max-scans", help="stop after this many scans"),
        resume: bool = typer.Option(False, "--resume", help="go on with the interrupted run in --output "
                                    "(same options): what it wrote is replayed, not recomputed"),
        viewer: bool = VIEWER_OPT, save_rrd: Optional[Path] = SAVE_RRD_OPT,
        progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Run full SLAM with loop closure on a sequence and write the results folder."""
    from slam.datasets import get_dataset
    from slam.datasets.base import Subsequence
    from slam.runner import run_sequence
    from slam.session import load_session

    cfg = _config(config, descriptor, local_map)
    dataset = get_dataset(dataloader, data, sequence=sequence, topic=topic)
    if start_scan:
        dataset = Subsequence(dataset, start_scan)
    external = _external_odometry(dataset, data, dataloader, cfg, odometry, odometry_frame, odometry_topic, tf_child)
    saved = load_session(session) if session is not None else None
    _print_summary(run_sequence(dataset, cfg, output, progress=progress, max_scans=max_scans, odometry=external,
                                session=saved, save_to=save_session, viewer=viewer, save_rrd=save_rrd,
                                resume=resume))


def _external_odometry(dataset, data: Path, dataloader: str, cfg, path: Optional[Path], frame: str,
                       topic: Optional[str], tf_child: Optional[str]):
    """The ExternalOdometry the options ask for (a pose file or a bag topic), or None for our odometry (`odometry.kind`)."""
    from slam.errors import ConfigError

    if path is None and topic is None:
        return None
    if path is not None and topic is not None:
        raise ConfigError("give either --odometry FILE or --odometry-topic TOPIC, not both")
    if frame not in ("gt", "sensor"):
        raise ConfigError(f"--odometry-frame must be gt or sensor, not {frame!r}")
    from slam.datasets.odometry_source import load_bag_odometry, load_odometry

    ext = cfg.odometry.external
    limits = dict(max_gap_s=ext.max_gap_s, max_speed_mps=ext.max_speed_mps, max_rot_deg_per_s=ext.max_rot_deg_per_s)
    stamps = dataset.stamps()
    if topic is not None:
        if dataloader != "rosbag":
            raise ConfigError("--odometry-topic needs the rosbag dataloader (the odometry comes from the same bag)")
        return load_bag_odometry(data, topic, len(dataset), stamps, child_frame=tf_child, **limits)
    to_sensor = dataset.from_gt_frame if frame == "gt" else None
    return load_odometry(path, len(dataset), stamps, match=ext.match, to_sensor=to_sensor, **limits)


@app.command()
@user_errors
def relocalize(session: Path = typer.Argument(..., help="a session folder saved by `pse-slam run --save-session`"),
               data: Path = typer.Argument(..., help="a scan file (.bin/.pcd/.ply) or a dataset (as for `run`)"),
               dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT, topic: Optional[str] = TOPIC_OPT,
               scan: Optional[str] = typer.Option(None, "--scan", help="dataset scan indices, e.g. 0,10,20 (default: all)"),
               config: Optional[Path] = typer.Option(None, "--config", "-c"),
               descriptor: Optional[str] = DESC_OPT,
               output: Optional[Path] = typer.Option(None, "--output", "-o", help="also write the answers to this CSV")) -> None:
    """Pose of single scans in a saved map (map frame, LiDAR), or "lost" when no saved place verifies."""
    from slam.relocalize import relocalize_scans
    from slam.session import load_session

    saved = load_session(session)
    cfg = _config(config, descriptor or saved.descriptor)
    indices = _csv_list(scan, int)
    for line in relocalize_scans(saved, cfg, data, dataloader, sequence, topic, indices, output):
        typer.echo(line)


@app.command()
@user_errors
def simulate(output: Path = typer.Argument(..., help="folder to write the KITTI-layout world into"),
             seed: int = typer.Option(0, help="world seed (same seed, same bytes)"),
             scans: Optional[int] = typer.Option(None, help="number of scans (default: the full route)"),
             traffic: int = typer.Option(0, help="moving cars on the route (half oncoming, half ahead)"),
             world: str = typer.Option("town", "--world", help="town, or a perceptual-aliasing world: repeated "
                                                              "(identical blocks), corridor or car_park"),
             along: Optional[Path] = typer.Option(
                 None, "--along", help="lay the world along this KITTI pose file (left-camera frame, e.g. a "
                                       "ground truth) and drive it, instead of the town and its route"),
             calib: Optional[Path] = typer.Option(
                 None, "--calib", help="with --along: a KITTI calib.txt (its Tr: line) or a table of lines "
                                       "'SEQ 12 numbers' (Tr, Velodyne -> left camera)"),
             calib_sequence: Optional[str] = typer.Option(
                 None, "--calib-sequence", help="the line of a Tr table to use (default: the pose file's name, "
                                                "e.g. 08 for 08.txt)")) -> None:
    """Write a synthetic sequence (64-beam scans, labels, ground truth) in the KITTI layout: the town (or an
    aliasing world, --world) and its route, or a world laid along given poses (--along)."""
    from typing import get_args

    from slam.errors import ConfigError
    from slam.simulation import SimParams, WorldKind
    from slam.simulation import simulate as run_simulation

    if world not in get_args(WorldKind):
        raise ConfigError(f"unknown world {world!r} (one of {', '.join(get_args(WorldKind))})")
    if along is not None:
        if world != "town":
            raise ConfigError("--world is not available with --along")
        seq = _simulate_along(output, seed, scans, traffic, along, calib, calib_sequence)
    else:
        seq = _simulate_with_bar(run_simulation, output, seed, scans, SimParams(traffic_cars=traffic, world=world))
    typer.echo(f"wrote {seq}  (run it: pse-slam run {output} --sequence 00)")


def _simulate_along(output: Path, seed: int, scans: Optional[int], traffic: int, poses_file: Path,
                    calib: Optional[Path], calib_sequence: Optional[str]) -> Path:
    from slam.datasets.poses_io import read_kitti_poses
    from slam.errors import ConfigError
    from slam.simulation.along import read_tr, simulate_along

    if calib is None:
        raise ConfigError("--along needs --calib (Tr, Velodyne -> camera, of the poses' sequence)")
    if traffic:
        raise ConfigError("--traffic is not available with --along")
    poses = read_kitti_poses(poses_file)
    tr = read_tr(calib, calib_sequence or poses_file.stem)

    def run(out: Path, seed: int, num_scans: Optional[int], params, progress) -> Path:
        return simulate_along(out, poses, tr, seed, params=params, num_scans=num_scans, progress=progress)

    return _simulate_with_bar(run, output, seed, scans)


def _simulate_with_bar(run_simulation, output: Path, seed: int, scans: Optional[int], params=None) -> Path:
    from tqdm import tqdm

    bar = tqdm(desc="simulate", unit="scan", dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        return run_simulation(Path(output), seed, num_scans=scans, params=params, progress=progress)
    finally:
        bar.close()


@app.command()
@user_errors
def demo(output: Optional[Path] = typer.Option(None, "--output", "-o", help="results folder"),
         data_dir: Path = typer.Option(Path("data/demo"), help="where the synthetic world is written (reused if present)"),
         seed: int = typer.Option(0), scans: Optional[int] = typer.Option(None),
         descriptor: Optional[str] = DESC_OPT, local_map: Optional[str] = LOCAL_MAP_OPT,
         config: Optional[Path] = typer.Option(None, "--config", "-c"),
         viewer: bool = VIEWER_OPT, save_rrd: Optional[Path] = SAVE_RRD_OPT) -> None:
    """Build the built-in synthetic world and run everything on it, offline."""
    from slam.datasets import get_dataset
    from slam.runner import run_sequence
    from slam.simulation import simulate as run_simulation

    cfg = _config(config, descriptor, local_map)
    _simulate_with_bar(run_simulation, data_dir, seed, scans)
    dataset = get_dataset("kitti", data_dir, sequence="00")
    _print_summary(run_sequence(dataset, cfg, output, viewer=viewer, save_rrd=save_rrd))


@app.command()
@user_errors
def describe(data: Path = DATA_ARG, dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT,
             topic: Optional[str] = TOPIC_OPT, descriptor: str = typer.Option("pse-match", "--descriptor"),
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
    from slam.report import write_comparison, write_report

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


# --- pse-slam bench: benchmarks (logic in slam/bench_places.py) ---
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (place recognition, SLAM per local map).")
app.add_typer(bench_app, name="bench")


def _csv_list(text: Optional[str], kind=float):
    """'0,2,4' -> [0.0, 2.0, 4.0]; None stays None (the setup's default)."""
    if text is None:
        return None
    try:
        return [kind(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError:
        raise typer.BadParameter(f"expected comma-separated {kind.__name__} values, got {text!r}") from None


@bench_app.command("places")
@user_errors
def bench_places(output: Optional[Path] = typer.Option(None, "--output", "-o", help="results folder (default "
                                                       "results/bench_places/<time>); an existing one resumes"),
                 seeds: Optional[str] = typer.Option(None, help="world seeds, comma-separated (default 1000,1001)"),
                 spacing: Optional[float] = typer.Option(None, help="minimum distance between places, m (default 25)"),
                 shifts: Optional[str] = typer.Option(None, help="query shifts, m (default 0,2,4,6,8,10)"),
                 turns: Optional[str] = typer.Option(None, help="query turns, deg (default 0,45,90,135,180)"),
                 max_places: Optional[int] = typer.Option(None, "--max-places", help="places per world (default all)"),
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

    from slam.bench_places import make_setup, resolve_methods, run_bench

    setup = make_setup(quick, seeds=_csv_list(seeds, int), spacing_m=spacing, shifts_m=_csv_list(shifts),
                       turns_deg=_csv_list(turns), max_places=max_places, local_maps=_csv_list(local_maps, str))
    names = resolve_methods(quick, _csv_list(methods, str))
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

    from slam.bench_local_maps import COLUMNS, compare_local_maps
    from slam.datasets import get_dataset

    kinds = _csv_list(local_maps, str)
    cfg = _config(config, descriptor, kinds[0])  # validates the kind names through the config
    for k in kinds[1:]:
        _config(config, descriptor, k)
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

    table = Table(title="place recognition: recall averaged over shifts 0-8 m x turns 0-135 deg; "
                        "R@1 all: every cell; ms: describe() wall time per map")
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


def _int_ranges(text: str) -> list[int]:
    """'100-103,900' -> [100, 101, 102, 103, 900]."""
    out = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            lo, _, hi = part.partition("-")
            out.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise typer.BadParameter(f"expected seeds like 100-107,900, got {text!r}") from None
    return out


@app.command()
@user_errors
def train(out: Path = typer.Option(Path("runs/pse_match"), "--out", "-o", help="checkpoints, best.pt, history; "
                                   "an existing folder resumes"),
          weights_out: Optional[Path] = typer.Option(None, "--weights-out", help="copy the best weights here "
                                                     "(loopclosure/weights/pse_match.pt ships with the package)"),
          config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML of TrainConfig fields"),
          worlds: str = typer.Option("100-107", help="training world seeds (never >= 1000: the benchmark's)"),
          val_world: Optional[int] = typer.Option(900, "--val-world", help="validation world seed (recall each epoch)"),
          sequence: list[Path] = typer.Option([], "--sequence", help="KITTI-layout sequence folder with ground "
                                              "truth (and labels/), used as well as / instead of worlds"),
          segmenters: str = typer.Option("labels", help="attribute sources of the training grids, comma-separated"),
          cache: Path = typer.Option(Path("runs/place_cache"), help="where ray-cast place worlds are kept"),
          refine: bool = typer.Option(False, "--refine", help="fine-tune --init (default: the shipped weights) "
                                      "on two worlds/sequences only, at a quarter of the learning rate"),
          init: Optional[Path] = typer.Option(None, "--init", help="start from these weights"),
          tiny: bool = typer.Option(False, "--tiny", help="tiny worlds and network, a few steps (seconds; for tests)"),
          resume: bool = typer.Option(True, help="continue from OUT/checkpoint.pt when present"),
          progress: bool = typer.Option(True, help="show progress bars")) -> None:
    """Train the PSE-Match network on synthetic worlds (and/or sequences); prints validation recall per epoch."""
    import yaml
    from tqdm import tqdm

    from loopclosure.training.train import Trainer, TrainConfig
    from slam.errors import ConfigError
    from slam.training import TINY_RECIPE, WorldRecipe, place_set, sequence_place_set, world_cache

    try:
        fields = yaml.safe_load(config.read_text()) or {} if config else {}
        cfg = TrainConfig(**fields)
    except (OSError, yaml.YAMLError, ValueError) as e:
        raise ConfigError(f"{config}: {e}") from None
    seeds = _int_ranges(worlds)
    if any(s >= 1000 for s in seeds) or (val_world is not None and val_world >= 1000):
        raise ConfigError("seeds >= 1000 belong to the place-recognition benchmark; train on others")
    recipe = WorldRecipe()
    if tiny:
        recipe = TINY_RECIPE
        cfg = cfg.model_copy(update={"epochs": 2, "steps_per_epoch": 3, "batch": 4, "negatives": 1, "network": {
            "grid": 24, "channels": (4, 4), "resolutions": (24, 12), "bandwidths": (12, 6), "clusters": 4,
            "dim": 32, **cfg.network}})
        seeds = seeds[:2]
    if refine:
        init = init or Path("default")
        cfg = cfg.model_copy(update={"lr": cfg.lr / 4})
    if init is not None:
        from loopclosure.descriptors.pse_match import weights_path
        from loopclosure.model import load_model

        init = weights_path(init)
        net = load_model(init)[0].cfg
    else:
        from loopclosure.model import ModelConfig

        net = ModelConfig(**cfg.network)
    bars: dict[str, tqdm] = {}

    def report(what: str, done: int, total: int) -> None:
        if not progress:
            return
        bar = bars.get(what) or bars.setdefault(what, tqdm(total=total, desc=what, leave=False))
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    sets = []
    for name in (s.strip() for s in segmenters.split(",") if s.strip()):
        sets += [place_set(world_cache(cache, s, recipe, report), name, net.grid, net.max_range, net.zoom, report)
                 for s in seeds]
        sets += [sequence_place_set(p, name, net.grid, net.max_range, net.zoom, progress=report) for p in sequence]
    if refine:
        sets = sets[:2]
    if not sets:
        raise ConfigError("nothing to train on: give --worlds or --sequence")
    val = None
    if val_world is not None:
        val = place_set(world_cache(cache, val_world, recipe, report), segmenters.split(",")[0].strip(),
                        net.grid, net.max_range, net.zoom, report)
    typer.echo(f"training on {len(sets)} place sets ({sum(len(s) for s in sets)} maps), "
               f"validating on {'world %d' % val_world if val is not None else 'nothing'}")
    trainer = Trainer(cfg, sets, val, out, init_weights=init, progress=progress)
    meta = {"command": "pse-slam train " + " ".join(f"{k}={v}" for k, v in dict(
        worlds=worlds, val_world=val_world, segmenters=segmenters, refine=refine, tiny=tiny).items()),
            "recipe": recipe.__dict__}
    history = trainer.run(resume=resume, weights_out=weights_out, meta=meta)
    if history:
        typer.echo(f"best validation: {trainer.best:.3f}; weights: {out / 'best.pt'}"
                   + (f" -> {weights_out}" if weights_out else ""))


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

    from slam.bench_sessions import bench_join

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

    from slam.bench_sessions import bench_relocalize

    typer.echo(json.dumps(bench_relocalize(output, seed, queries=queries, unmapped_queries=unmapped,
                                           progress=progress), indent=2))


# `bench pipeline`, `bench scale` and `batch` live in slam/cli_perf.py and register themselves here.
from slam import cli_perf as _cli_perf  # noqa: E402,F401
