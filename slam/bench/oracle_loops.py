"""How far can a pose graph take real odometry with perfect loops? An upper bound for the A-LOAM check.

    python -m slam.bench.oracle_loops [--sequences 00,05,08] [--radius 4] [--stride 3]
    python -m slam.bench.oracle_loops --pipeline [--config FILE] [--truth 08=WORLD/poses/00_render.txt]
    python -m slam.bench.oracle_loops --pipeline --grid --sequences 06,07,09

For each KITTI sequence: the real A-LOAM odometry (../shared/data/real/kitti_poses/estimated/
longruidong_myloam) as odometry edges between every `stride`-th pose, and a loop taken from the
ground truth itself at every revisit (for each node, the nearest node more than 300 scans older
within `radius` m), i.e. loops with no error at every place a loop could be. The graph is solved
with GTSAM LM for several odometry noise models (rotation / translation sigma per sqrt(m)) and
loop sigmas; printed: ATE (SE(3)-aligned RMSE) of the odometry and of each solution, and the
ratio. Pure pose-graph arithmetic: seconds per sequence.

--pipeline: the graph the SLAM run builds instead: poses in the LiDAR frame (the sequence's Tr),
keyframes as `keyframes.distance_m` / `angle_deg` select them, and each edge with the noise the
pipeline gives an external odometry without covariances (`slam.pose_graph.external_edge_information`:
the drift model, else the fixed pose_graph.odom_* model), beside the fixed model alone; loops of
LOOP_SIGMAS. --truth SEQ=FILE scores (and takes the loops from) another poses file in KITTI's camera
frame, e.g. the cast poses of `slam.bench.real_odometry`'s world (poses/00_render.txt).
--grid (with --pipeline): the fit of the drift model (odometry.external.drift_*): every pair of
GRID_ROT x GRID_TRANS rates, loops of GRID_LOOP; printed: each sequence's ratio to A-LOAM and their
sum, and the pair with the least sum.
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
LOOP_SIGMAS = [(0.05, 0.2), (0.1, 0.5), (0.3, 1.0)]  # --pipeline: loop sigmas (m, deg)
GRID_ROT, GRID_TRANS = [0.005, 0.01, 0.02, 0.05], [0.02, 0.05, 0.1]  # --grid: deg, m per sqrt(m)
GRID_LOOP = (0.2, 1.0)


def sqrt_model(rot_deg, trans_m):
    """Edge information of a random walk: sigmas rot_deg (deg) and trans_m (m) per sqrt(m) travelled
    (at least 0.1 m): the pipeline's drift model (`slam.pose_graph.random_walk_information`) at these rates."""
    from slam.pose_graph import random_walk_information

    return lambda T: random_walk_information(rot_deg, trans_m, 0.1, T)


def solve(gt, odo, nodes, loops, information, loop_m, loop_deg):
    """ATE (m) of the graph: odometry edges between consecutive nodes, each with information(T_rel)
    (6,6), and a ground-truth loop (sigmas loop_m, loop_deg) for each (query, match)."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in nodes:
        values.insert(k, gtsam.Pose3(odo[k]))
    graph.add(gtsam.PriorFactorPose3(nodes[0], gtsam.Pose3(odo[nodes[0]]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for a, b in zip(nodes[:-1], nodes[1:]):
        T = geometry.inv(odo[a]) @ odo[b]
        graph.add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(T), gtsam.noiseModel.Gaussian.Information(information(T))))
    loop_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[np.radians(loop_deg)] * 3, [loop_m] * 3])
    for q, m in loops:
        graph.add(gtsam.BetweenFactorPose3(m, q, gtsam.Pose3(geometry.inv(gt[m]) @ gt[q]), loop_noise))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return ate(gt[nodes], np.stack([result.atPose3(k).matrix() for k in nodes])).trans.rmse


def select_keyframes(odo, distance_m: float, angle_deg: float) -> list[int]:
    """Indices of the keyframes `slam.keyframes.KeyframeSelector` picks on poses odo (N,4,4): the
    first, then each pose this far or turned this much from the last keyframe."""
    from slam.keyframes import KeyframeSelector

    selector, nodes = KeyframeSelector(distance_m, angle_deg), []
    for k, T in enumerate(odo):
        if selector.is_keyframe(T):
            selector.accept(T)
            nodes.append(k)
    return nodes


def revisit_loops(gt, nodes, radius: float) -> list[tuple[int, int]]:
    """(query, match): for each node, the nearest node more than 300 scans older within radius m."""
    pos = gt[nodes][:, :3, 3]
    tree, best = cKDTree(pos), {}
    for i, k in enumerate(nodes):
        for j in tree.query_ball_point(pos[i], radius):
            d = float(np.linalg.norm(pos[i] - pos[j]))
            if k - nodes[j] > 300 and (k not in best or d < best[k][1]):
                best[k] = (nodes[j], d)
    return [(k, m) for k, (m, _) in best.items()]


def pipeline_graph(gt_cam, odo_cam, tr, config) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(truth, odometry) (N,4,4) in the LiDAR frame and the keyframes the SLAM run would take
    (config a SlamConfig) from poses in KITTI's camera frame (tr Velodyne -> camera)."""
    n = min(len(gt_cam), len(odo_cam))
    gt, odo = geometry.change_frame(gt_cam[:n], tr), geometry.change_frame(odo_cam[:n], tr)
    return gt, odo, select_keyframes(odo, config.keyframes.distance_m, config.keyframes.angle_deg)


def pipeline_bound(gt_cam, odo_cam, tr, config, radius: float = 4.0, scales: dict | None = None) -> tuple[float, float]:
    """(ATE of the odometry, bound) in m, over the keyframes the SLAM run would take: the graph
    `--pipeline` builds (`pipeline_graph`) with a perfect loop at every revisit, solved with each
    of LOOP_SIGMAS; the least. scales: a run's metrics.json "noise_fit" (pose_graph.fit_noise): the
    edges' rotation and translation covariances scaled by it, as that run's graph had them at the end."""
    from slam.noise_fit import NoiseScales
    from slam.pose_graph import external_edge_information

    gt, odo, nodes = pipeline_graph(gt_cam, odo_cam, tr, config)
    loops = revisit_loops(gt, nodes, radius)
    base = ate(gt[nodes], odo[nodes]).trans.rmse
    D = np.eye(6) if scales is None else NoiseScales.from_dict(scales).edge_weights()
    return base, min(solve(gt, odo, nodes, loops, lambda T: D @ external_edge_information(config, T)[0] @ D, lm, ld)
                     for lm, ld in LOOP_SIGMAS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sequences", default="00,05,08")
    ap.add_argument("--radius", type=float, default=4.0)
    ap.add_argument("--stride", type=int, default=3)
    ap.add_argument("--pipeline", action="store_true", help="keyframes and edge noise as the SLAM run's (see above)")
    ap.add_argument("--config", type=Path, default=None, help="--pipeline: the config (default: the defaults)")
    ap.add_argument("--grid", action="store_true", help="--pipeline: fit the drift model's rates (see above)")
    ap.add_argument("--truth", action="append", default=[], metavar="SEQ=FILE",
                    help="score sequence SEQ against this KITTI poses file (camera frame) instead of its ground truth")
    args = ap.parse_args()
    if not KITTI_POSES.is_dir():
        raise SystemExit(f"{KITTI_POSES}: the real KITTI poses are absent")
    truths = dict(t.split("=", 1) for t in args.truth)
    grid: dict[tuple[float, float], list[float]] = {}
    for seq in args.sequences.split(","):
        gt = read_kitti_poses(Path(truths.get(seq, KITTI_POSES / f"{seq}.txt")))
        odo = read_kitti_poses(KITTI_POSES / "estimated" / "longruidong_myloam" / f"{seq}.txt")
        n = min(len(gt), len(odo))
        gt, odo = gt[:n], odo[:n]
        if args.pipeline:
            from slam.config import load_config
            from slam.pose_graph import external_edge_information, odometry_information
            from slam.simulation.along import read_tr

            config = load_config(args.config)
            gt, odo, nodes = pipeline_graph(gt, odo, read_tr(KITTI_POSES / "calib_Tr_velo_to_cam.txt", seq), config)
            runs = [(f"pipeline ({external_edge_information(config, np.eye(4))[1]})",
                     lambda T: external_edge_information(config, T)[0], lm, ld) for lm, ld in LOOP_SIGMAS]
            runs += [("fixed pose_graph.odom_*", lambda T: odometry_information(config.pose_graph, T), lm, ld)
                     for lm, ld in LOOP_SIGMAS]
        else:
            nodes = list(range(0, n, args.stride))
            runs = [(f"odometry {r} deg, {t} m per sqrt(m)", sqrt_model(r, t), lm, ld) for r, t, lm, ld in MODELS]
        loops = revisit_loops(gt, nodes, args.radius)
        base = ate(gt[nodes], odo[nodes]).trans.rmse
        if args.pipeline and args.grid:
            from slam.pose_graph import random_walk_information

            least = config.odometry.external.drift_min_distance_m
            for r in GRID_ROT:
                for t in GRID_TRANS:
                    err = solve(gt, odo, nodes, loops, lambda T: random_walk_information(r, t, least, T), *GRID_LOOP)
                    grid.setdefault((r, t), []).append(err / base)
            print(f"{seq}: A-LOAM ATE {base:.2f} m; ratios " + " ".join(f"{r}/{t}: {v[-1]:.2f}" for (r, t), v in grid.items()),
                  flush=True)
            continue
        print(f"{seq}: {len(nodes)} nodes, {len(loops)} ground-truth loops (queries at scans "
              f"{min(q for q, _ in loops)}-{max(q for q, _ in loops)}); A-LOAM ATE {base:.2f} m"
              + (f" (truth {truths[seq]})" if seq in truths else ""))
        best = None
        for name, information, loop_m, loop_deg in runs:
            err = solve(gt, odo, nodes, loops, information, loop_m, loop_deg)
            best = err if name.startswith("pipeline") and (best is None or err < best) else best
            print(f"  {name}; loops {loop_m} m, {loop_deg} deg: {err:.2f} m ({err / base:.2f}x)")
        if best is not None:
            print(f"  bound (pipeline noise, best loop sigma): {best:.2f} m ({best / base:.2f}x)")
    if grid:
        (r, t), v = min(grid.items(), key=lambda kv: sum(kv[1]))
        print(f"sum of ratios over {args.sequences}: " + " ".join(f"{a}/{b}: {sum(w):.2f}" for (a, b), w in grid.items()))
        print(f"least: drift_rot_deg_per_sqrt_m {r}, drift_trans_m_per_sqrt_m {t} (sum {sum(v):.2f})")


if __name__ == "__main__":
    main()
