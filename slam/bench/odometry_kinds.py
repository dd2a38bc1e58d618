"""KISS-ICP against its pipeline with VGICP registration (`odometry.kind`), on several sequences.

    python -m slam.bench.odometry_kinds DATA [DATA ...] [--sequence 00] [--scans 500]
                                        [--kinds kiss-icp,vgicp] [--set odometry.max_num_threads=1]

For every sequence (KITTI layout) and kind: scans per second of deskew + registration (the scans
are read once, up front, through the reader pse-slam uses, so reading is not counted) and the
odometry's SE(3)-aligned ATE and KITTI relative error against the ground truth. Both kinds run on
the same frames in the same process, one after the other, so the speed ratio is the figure to
read; the machine's load moves both. Worlds to try: `pse-slam simulate` (--world town, corridor,
car_park, repeated) and real KITTI dynamics (`pse-slam simulate --along kitti_poses/01.txt`).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


from slam.config import load_config
from slam.datasets import get_dataset
from slam.evaluation.trajectory import evaluate_trajectories
from slam.odometry.kinds import make_odometry
from slam.bench.overrides import apply_overrides, parse_set
from slam.odometry.deskew import resolve_azimuth_times, sweep_times


def time_odometry(frames, dataset, cfg, odometry) -> tuple[float, dict]:
    """(scans per second, the odometry's trajectory metrics: evaluate_trajectories' "before") of
    `odometry` registering the frames (read up front) of `dataset`, deskewed as `cfg` says."""
    azimuth = resolve_azimuth_times(cfg, dataset)
    start = time.perf_counter()
    poses = np.stack([odometry.register(f.points, sweep_times(f, azimuth)).T_world_scan for f in frames])
    wall = time.perf_counter() - start
    return len(frames) / wall, evaluate_trajectories(dataset.gt_poses[: len(frames)], poses, odometry=poses)["before"]


def run_kind(frames, dataset, kind: str, overrides: dict) -> dict:
    """One odometry kind over the frames: {kind, fps, ate_m, kitti_t_pct}."""
    cfg = apply_overrides(load_config(), {**overrides, "odometry.kind": kind})
    fps, before = time_odometry(frames, dataset, cfg, make_odometry(cfg.data, cfg.odometry))
    return {"kind": kind, "fps": fps, "ate_m": before["ate_rmse_m"], "kitti_t_pct": before.get("kitti_t_err_pct")}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="+", type=Path)
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--scans", type=int, default=500)
    ap.add_argument("--kinds", default="kiss-icp,vgicp")
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.KEY=VALUE")
    args = ap.parse_args(argv)
    overrides = {}
    for text in args.set:
        key, values = parse_set(text)
        overrides[key] = values[0]
    rows = []
    for data in args.data:
        dataset = get_dataset("kitti", data, sequence=args.sequence)
        frames = [dataset[i] for i in range(min(args.scans, len(dataset)))]
        for kind in args.kinds.split(","):
            row = {"data": str(data), **run_kind(frames, dataset, kind, overrides)}
            rows.append(row)
            kitti = f", KITTI t {row['kitti_t_pct']:.2f} %" if row["kitti_t_pct"] is not None else ""
            print(f"{data} {kind}: {row['fps']:.2f} scans/s, odometry ATE {row['ate_m']:.3f} m{kitti}", flush=True)
    return rows


if __name__ == "__main__":
    main()
