"""`pse-slam run`, `demo`, `relocalize` and `describe`: SLAM and loop description on a dataset."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from slam.cli.app import (DATA_ARG, DESC_OPT, LOADER_OPT, LOCAL_MAP_OPT, SAVE_RRD_OPT, SEQ_OPT, TOPIC_OPT, VIEWER_OPT,
                          cli_config, csv_list, app, user_errors, simulate_with_bar)


def _print_summary(summary) -> None:
    typer.echo(f"results: {summary.folder}")
    typer.echo(f"scans {summary.num_scans} (skipped {summary.skipped}), keyframes {summary.num_keyframes}, "
               f"loops accepted {summary.loops_accepted}, rejected {summary.loops_rejected}")
    m = summary.metrics
    for what in m.get("oracle", []):
        typer.secho(f"ORACLE: {what}", fg=typer.colors.YELLOW)
    traj = m.get("trajectory")
    if traj:
        before, after = traj["before"]["ate_rmse_m"], traj["after"]["ate_rmse_m"]
        typer.echo(f"ATE (SE(3)-aligned RMSE): before loop closure {before:.3f} m, after {after:.3f} m "
                   f"({after / before:.2f}x)" if before else f"ATE after {after:.3f} m")
        from slam.evaluation.loops import WRONG_LOOP_DEG, WRONG_LOOP_M

        typer.echo(f"wrong loops (> {WRONG_LOOP_M:g} m or > {WRONG_LOOP_DEG:g} deg off ground truth): "
                   f"{m['loops'].get('wrong', 0)}")
    if m.get("noise_fit"):  # pose_graph.fit_noise
        from slam.noise_fit import NoiseScales

        typer.echo(NoiseScales.from_dict(m["noise_fit"]).describe())
    typer.echo(f"{m['fps']:.1f} scans/s, peak memory {m['peak_memory_mb']:.0f} MB")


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

    cfg = cli_config(config, descriptor, local_map)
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
    from slam.odometry.external import load_bag_odometry, load_odometry

    ext = cfg.odometry.external
    limits = dict(max_gap_s=ext.max_gap_s, max_speed_mps=ext.max_speed_mps, max_rot_deg_per_s=ext.max_rot_deg_per_s)
    stamps = dataset.stamps()
    if topic is not None:
        if dataloader != "rosbag":
            raise ConfigError("--odometry-topic needs the rosbag dataloader (the odometry comes from the same bag)")
        return load_bag_odometry(data, topic, len(dataset), stamps, child_frame=tf_child, extrinsic=ext.T_base_lidar(),
                                 cloud_topic=getattr(dataset, "topic", None), **limits)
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
    cfg = cli_config(config, descriptor or saved.descriptor)
    indices = csv_list(scan, int)
    for line in relocalize_scans(saved, cfg, data, dataloader, sequence, topic, indices, output):
        typer.echo(line)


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

    cfg = cli_config(config, descriptor, local_map)
    simulate_with_bar(run_simulation, data_dir, seed, scans)
    dataset = get_dataset("kitti", data_dir, sequence="00")
    _print_summary(run_sequence(dataset, cfg, output, viewer=viewer, save_rrd=save_rrd))


@app.command()
@user_errors
def describe(data: Path = DATA_ARG, dataloader: str = LOADER_OPT, sequence: Optional[str] = SEQ_OPT,
             topic: Optional[str] = TOPIC_OPT, descriptor: str = typer.Option("pse-match-sc", "--descriptor"),
             output: Path = typer.Option(..., "--output", "-o", help="output .npy, one row per scan"),
             config: Optional[Path] = typer.Option(None, "--config", "-c")) -> None:
    """Compute one global descriptor per scan (rows comparable by Euclidean distance)."""
    from slam.datasets import get_dataset
    from slam.describe import describe_sequence

    cfg = cli_config(config, descriptor)
    dataset = get_dataset(dataloader, data, sequence=sequence, topic=topic)
    rows = describe_sequence(dataset, cfg, output)
    typer.echo(f"wrote {output}: {rows.shape[0]} x {rows.shape[1]} ({descriptor})")


