"""`pse-slam simulate`: synthetic KITTI-layout sequences (the town, aliasing worlds, worlds laid along given poses)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from slam.cli.app import app, known_world, simulate_with_bar, user_errors


@app.command()
@user_errors
def simulate(output: Path = typer.Argument(..., help="folder to write the KITTI-layout world into"),
             seed: int = typer.Option(0, help="world seed (same seed, same bytes)"),
             scans: Optional[int] = typer.Option(None, help="number of scans (default: the full route)"),
             traffic: int = typer.Option(0, help="moving cars on the route (half oncoming, half ahead)"),
             world: str = typer.Option("town", "--world", help="town, another world family (suburb, "
                                                              "industrial: slam/simulation/families.py), or a "
                                                              "perceptual-aliasing world: repeated (identical "
                                                              "blocks), corridor or car_park"),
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
    from slam.errors import ConfigError
    from slam.simulation import SimParams
    from slam.simulation import simulate as run_simulation

    known_world(world)
    if along is not None:
        if world != "town":
            raise ConfigError("--world is not available with --along")
        seq = _simulate_along(output, seed, scans, traffic, along, calib, calib_sequence)
    else:
        seq = simulate_with_bar(run_simulation, output, seed, scans, SimParams(traffic_cars=traffic, world=world))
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

    return simulate_with_bar(run, output, seed, scans)
