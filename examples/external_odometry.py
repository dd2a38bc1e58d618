"""Plug the loop closer into an odometry you already have (no KISS-ICP), then save the map.

    python examples/external_odometry.py [WORLD_DIR] [--scans N]

Builds (or reuses) the built-in synthetic town in WORLD_DIR (default data/demo), makes a drifting
"odometry of your own" from its ground truth (a heading bias of 0.5 deg per 100 m and a 1 % scale
error, as a LOAM-like odometry drifts), and drives `LoopClosureBackend` from a plain Python loop:
one call per scan with its stamp, points and odometry pose. Prints every accepted loop as it is
found, the trajectory error before and after, and saves a session that `pse-slam relocalize` or a
later `pse-slam run --session` can use.

Frames: the points are in the LiDAR frame; the poses given and returned are 4x4 T_world_lidar.
"""
import argparse
from pathlib import Path

import numpy as np

from slam import LoopClosureBackend, ate, geometry, get_dataset, simulate


def drifting_odometry(gt: np.ndarray, yaw_bias_deg_per_m: float = 0.005, scale: float = 1.01) -> np.ndarray:
    """(N,4,4) odometry that integrates the ground-truth steps with a heading bias and a scale error."""
    out = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:]):
        step = geometry.inv(a) @ b
        dist = np.linalg.norm(step[:3, 3])
        step[:3, 3] *= scale
        step[:3, :3] = geometry.rot_z(np.radians(yaw_bias_deg_per_m * dist)) @ step[:3, :3]
        out.append(geometry.orthonormalize(out[-1] @ step))
    return np.stack(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("world", nargs="?", default="data/demo", type=Path)
    parser.add_argument("--scans", type=int, default=None, help="scans of the synthetic drive (default: all)")
    parser.add_argument("--session", type=Path, default=Path("runs/example_session"), help="where to save the map")
    args = parser.parse_args()

    simulate(args.world, seed=0, num_scans=args.scans)
    dataset = get_dataset("kitti", args.world, sequence="00")
    odometry = drifting_odometry(dataset.gt_poses)  # stands in for your own odometry
    stamps = dataset.stamps()

    backend = LoopClosureBackend()
    for i in range(len(dataset)):
        frame = dataset[i]
        for loop in backend.add(stamps[i], frame.points, odometry[i], labels=frame.labels):
            if loop.accepted:
                t = loop.T_match_query[:3, 3]
                print(f"loop: scan {loop.query_scan} -> {loop.match_scan}, offset {np.round(t, 2)} m")
    backend.finish()

    poses = backend.trajectory()
    accepted = sum(loop.accepted for loop in backend.loops)
    before, after = ate(dataset.gt_poses, odometry).trans.rmse, ate(dataset.gt_poses, poses).trans.rmse
    print(f"{len(poses)} scans, {accepted} loops accepted; ATE your odometry {before:.2f} m -> after loop closure {after:.2f} m")
    print(f"saved the map to {backend.save_session(args.session)} "
          f"(try: pse-slam relocalize {args.session} {args.world} --sequence 00 --scan 0,500)")


if __name__ == "__main__":
    main()
