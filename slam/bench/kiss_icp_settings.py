"""How fast can KISS-ICP alone go on these cores? Scans per second and odometry ATE per setting.

    python -m slam.bench.kiss_icp_settings [DATA] [--sequence 00] [--scans 400]
                                           [--settings 1.0:20,1.0:10,1.5:20,1.5:10,2.0:20]

Each setting is `voxel_size:max_points_per_voxel` (odometry section). The scans are read once,
up front, so the figure is deskew + registration only, through the wrapper pse-slam uses. ATE is
the SE(3)-aligned RMSE of the odometry against the ground truth (slam.evaluation.trajectory). It shows
whether any KISS-ICP setting reaches the 10 Hz real-time target before loop closure is added.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from slam.bench.odometry_kinds import time_odometry
from slam.config import load_config
from slam.datasets import get_dataset
from slam.odometry.kinds import KissOdometry


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=Path("data/demo"))
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--scans", type=int, default=400)
    ap.add_argument("--settings", default="1.0:20,1.0:10,1.5:20,1.5:10,2.0:20")
    args = ap.parse_args(argv)
    dataset = get_dataset("kitti", args.data, sequence=args.sequence)
    n = min(args.scans, len(dataset))
    frames = [dataset[i] for i in range(n)]
    rows = []
    for setting in args.settings.split(","):
        voxel, per_voxel = setting.split(":")
        cfg = load_config(None, odometry={"voxel_size": float(voxel), "max_points_per_voxel": int(per_voxel)})
        fps, before = time_odometry(frames, dataset, cfg, KissOdometry(cfg.data, cfg.odometry))
        ate = before["ate_rmse_m"]
        rows.append({"voxel_size": float(voxel), "max_points_per_voxel": int(per_voxel), "fps": fps, "ate_m": ate})
        print(f"voxel {voxel} m, {per_voxel} points per voxel: {fps:.2f} scans/s, odometry ATE {ate:.3f} m",
              flush=True)
    return rows


if __name__ == "__main__":
    main()
