"""How far can a pose graph take real odometry with perfect loops? An upper bound for the A-LOAM check.

    python -m slam.bench.oracle_loops [--sequences 00,05,08] [--radius 4] [--stride 3]

For each KITTI sequence: the real A-LOAM odometry (../shared/data/real/kitti_poses/estimated/
longruidong_myloam) as odometry edges between every `stride`-th pose, and a loop taken from the
ground truth itself at every revisit (for each node, the nearest node more than 300 scans older
within `radius` m), i.e. loops with no error at every place a loop could be. The graph is solved
with GTSAM LM for several odometry noise models (rotation / translation sigma per sqrt(m)) and
loop sigmas; printed: ATE (SE(3)-aligned RMSE) of the odometry and of each solution, and the
ratio. Pure pose-graph arithmetic: seconds per sequence.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from slam import geometry
from slam.bench.real_data import KITTI_POSES
from slam.datasets.poses_io import read_kitti_poses
from slam.evaluation.trajectory import ate

MODELS = [(0.05, 0.02, 0.1, 0.5), (0.02, 0.05, 0.1, 0.5), (0.1, 0.02, 0.1, 0.5), (0.05, 0.02, 0.5, 2.0)]


def solve(gt, odo, nodes, loops, rot_deg, trans_m, loop_m, loop_deg):
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in nodes:
        values.insert(k, gtsam.Pose3(odo[k]))
    graph.add(gtsam.PriorFactorPose3(nodes[0], gtsam.Pose3(odo[nodes[0]]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for a, b in zip(nodes[:-1], nodes[1:]):
        T = geometry.inv(odo[a]) @ odo[b]
        s = np.sqrt(max(np.linalg.norm(T[:3, 3]), 0.1))
        sig = np.r_[[np.radians(rot_deg) * s] * 3, [trans_m * s] * 3]
        graph.add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(T), gtsam.noiseModel.Diagonal.Sigmas(sig)))
    loop_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[np.radians(loop_deg)] * 3, [loop_m] * 3])
    for q, m in loops:
        graph.add(gtsam.BetweenFactorPose3(m, q, gtsam.Pose3(geometry.inv(gt[m]) @ gt[q]), loop_noise))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return ate(gt[nodes], np.stack([result.atPose3(k).matrix() for k in nodes])).trans.rmse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", default="00,05,08")
    ap.add_argument("--radius", type=float, default=4.0)
    ap.add_argument("--stride", type=int, default=3)
    args = ap.parse_args()
    if not KITTI_POSES.is_dir():
        raise SystemExit(f"{KITTI_POSES}: the real KITTI poses are absent")
    for seq in args.sequences.split(","):
        gt = read_kitti_poses(KITTI_POSES / f"{seq}.txt")
        odo = read_kitti_poses(KITTI_POSES / "estimated" / "longruidong_myloam" / f"{seq}.txt")
        n = min(len(gt), len(odo))
        gt, odo = gt[:n], odo[:n]
        nodes = list(range(0, n, args.stride))
        pos = gt[nodes][:, :3, 3]
        tree, best = cKDTree(pos), {}
        for i, k in enumerate(nodes):
            for j in tree.query_ball_point(pos[i], args.radius):
                d = float(np.linalg.norm(pos[i] - pos[j]))
                if k - nodes[j] > 300 and (k not in best or d < best[k][1]):
                    best[k] = (nodes[j], d)
        loops = [(k, m) for k, (m, _) in best.items()]
        base = ate(gt[nodes], odo[nodes]).trans.rmse
        print(f"{seq}: {len(loops)} ground-truth loops (queries at scans {min(best)}-{max(best)}); "
              f"A-LOAM ATE {base:.2f} m")
        for model in MODELS:
            err = solve(gt, odo, nodes, loops, *model)
            print(f"  odometry {model[0]} deg, {model[1]} m per sqrt(m); loops {model[2]} m, {model[3]} deg: "
                  f"{err:.2f} m ({err / base:.2f}x)")


if __name__ == "__main__":
    main()
