"""Real LiDAR odometry drift, removed by loop closure: synthetic scans along KITTI ground truth,
fed with the real A-LOAM odometry of the same drive.

    python -m slam.bench.real_odometry [--sequences 00,05,08] [--output results/real_odometry]

For each sequence: a world is laid along the KITTI ground truth (`pse-slam simulate --along`) and
scanned there, so the SCANS ARE SYNTHETIC; the odometry is the real A-LOAM estimate of that drive
(../shared/data/real/kitti_poses/estimated/longruidong_myloam), so the DRIFT IS REAL. SLAM runs
with `--odometry` (index-matched, camera frame converted with the sequence's Tr), and the result
is scored against two ground truths: the KITTI file, and the poses the scans were cast from (the
same but with z put on the synthetic ground, since KITTI's ground truth disagrees with itself in
z at revisits, by metres on 08; see slam/simulation/along.py). Wrong loops (off by more than
slam.evaluation.loops.WRONG_LOOP_M or WRONG_LOOP_DEG) are counted against the cast poses: the
scans' own truth. Beside each score: the oracle bound (`slam.bench.oracle_loops.pipeline_bound`: the
same graph, its edges scaled as the run's pose_graph.fit_noise scaled them, with a perfect loop at every
revisit), as a ratio to A-LOAM's ATE over the keyframes, beside the run's ratio over every scan and
over its keyframes (the like-for-like one);
and the accepted loops' NEES against that truth (`slam.bench.nees.loop_errors`: mean 6 when their
covariance is honest).
Each sequence resumes from what it wrote (the scans, then the run, then the scores).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from slam.bench.progress import progress_bar
from slam.bench.real_data import KITTI_POSES


def run_one(seq: str, out: Path, real: Path, config) -> dict:
    from slam import geometry
    from slam.datasets import get_dataset
    from slam.odometry.external import load_odometry
    from slam.datasets.poses_io import read_kitti_poses
    from slam.evaluation.trajectory import ate, evaluate_trajectories
    from slam.odometry.edges import read_edges
    from slam.evaluation.loops import accepted_loop_errors, count_wrong_loops
    from slam.runner import run_sequence
    from slam.simulation.along import read_tr, simulate_along

    gt_file, odo_file = real / f"{seq}.txt", real / "estimated" / "longruidong_myloam" / f"{seq}.txt"
    tr = read_tr(real / "calib_Tr_velo_to_cam.txt", seq)
    world = out / f"world_{seq}"
    bar, update = progress_bar(f"scans {seq}")
    simulate_along(world, read_kitti_poses(gt_file), tr, seed=int(seq), progress=update)
    bar.close()
    dataset = get_dataset("kitti", world, sequence="00")
    results = out / f"slam_{seq}"
    if not (results / "metrics.json").is_file():
        odometry = load_odometry(odo_file, len(dataset), dataset.stamps(), match="index", to_sensor=dataset.from_gt_frame)
        run_sequence(dataset, config, results, odometry=odometry)
    est = dataset.from_gt_frame(read_kitti_poses(results / "poses_kitti.txt"))
    odo = dataset.from_gt_frame(read_kitti_poses(results / "odometry_kitti.txt"))
    loops = np.genfromtxt(results / "loops.csv", delimiter=",", names=True, dtype=None, encoding=None)
    loops = np.atleast_1d(loops)
    accepted = [(int(r["query"]), int(r["match"]), geometry.from_xyz_quat(np.array([r[k] for k in "x y z qx qy qz qw".split()])))
                for r in loops if int(r["accepted"])]
    row = {"sequence": seq, "scans": len(dataset), "loops_verified": len(loops), "loops_accepted": len(accepted)}
    from slam.bench.nees import loop_errors
    from slam.bench.oracle_loops import pipeline_bound

    edges = read_edges(results / "odometry_edges.csv")
    keyframes = [edges[0].from_scan] + [e.to_scan for e in edges] if edges else []
    scales = json.loads((results / "metrics.json").read_text()).get("noise_fit")  # pose_graph.fit_noise's, if it ran
    if scales is not None:
        scales.setdefault("applied", True)  # runs from before the misfit rule applied every fit
    row["noise_fit"] = scales
    for name, gt_file_cam in (("kitti_gt", gt_file), ("cast_poses", world / "poses" / "00_render.txt")):
        gt = dataset.from_gt_frame(read_kitti_poses(gt_file_cam)) if name == "cast_poses" else dataset.gt_poses
        traj = evaluate_trajectories(gt, est, odometry=odo)
        errors = accepted_loop_errors(accepted, gt)
        nees = [lp.nees for lp in loop_errors(results, gt)]
        bound_base, bound = pipeline_bound(read_kitti_poses(gt_file_cam), read_kitti_poses(odo_file), tr, config,
                                           scales=scales if scales and scales["applied"] else None)
        row[name] = {"ate_odometry_m": traj["before"]["ate_rmse_m"], "ate_after_m": traj["after"]["ate_rmse_m"],
                     "ratio": traj["after"]["ate_rmse_m"] / traj["before"]["ate_rmse_m"],
                     # over the run's keyframes, as the bound is: no odometry between keyframes in it
                     "keyframe_ratio": (ate(gt[keyframes], est[keyframes]).trans.rmse
                                        / ate(gt[keyframes], odo[keyframes]).trans.rmse) if keyframes else None,
                     "bound_ratio": bound / bound_base, "bound_m": bound,
                     "wrong_loops": count_wrong_loops(errors),
                     "max_loop_error_m": max((e[0] for e in errors), default=None),
                     "max_loop_error_deg": max((e[1] for e in errors), default=None),
                     "loop_nees_mean": float(np.mean(nees)) if nees else None,
                     "loop_nees_median": float(np.median(nees)) if nees else None}
    (results / "real_odometry.json").write_text(json.dumps(row, indent=2, default=float))
    return row


def _per_bound(ratio: float | None, score: dict) -> str:
    return "-" if ratio is None else f"{ratio / score['bound_ratio']:.2f}"


def _nees(score: dict) -> str:
    """The loop NEES cell (chi2(6): mean 6, median 5.35 for an honest covariance)."""
    mean, median = score.get("loop_nees_mean"), score.get("loop_nees_median")
    return "-" if mean is None else f"{mean:.1f} / {median:.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", default="00,05,08")
    parser.add_argument("--output", type=Path, default=Path("results/real_odometry"))
    parser.add_argument("--real", type=Path, default=KITTI_POSES, help="the kitti_poses folder of the real data")
    parser.add_argument("--config", type=Path, default=None)
    args = parser.parse_args()
    if not (args.real / "estimated" / "longruidong_myloam").is_dir():
        print(f"skipped: {args.real} has no A-LOAM estimates (the real data is not on this machine)")
        return 0
    from slam.config import load_config

    config = load_config(args.config)
    rows = [run_one(seq.strip(), args.output, args.real, config) for seq in args.sequences.split(",")]
    print("| seq | truth | scans | loops acc/verified | ATE A-LOAM (m) | oracle bound | ATE after (m) | after/A-LOAM | "
          "after/bound | after/bound, keyframes | wrong loops | loop NEES mean / median |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for name in ("cast_poses", "kitti_gt"):
            k = r[name]
            print(f"| {r['sequence']} | {name} | {r['scans']} | {r['loops_accepted']}/{r['loops_verified']} | "
                  f"{k['ate_odometry_m']:.3f} | {k['bound_ratio']:.2f}x | {k['ate_after_m']:.3f} | {k['ratio']:.2f}x | "
                  f"{k['ratio'] / k['bound_ratio']:.2f} | {_per_bound(k.get('keyframe_ratio'), k)} | "
                  f"{k['wrong_loops']} | {_nees(k)} |")
    from slam.noise_fit import NoiseScales

    for r in rows:
        fit = r.get("noise_fit")
        print(f"{r['sequence']}: " + ("edge noise as configured (no fit)" if not fit else
              NoiseScales.from_dict(fit).describe()
              + (f", median chi2 {fit['chi2_median']:.2f}; the bound uses them" if fit["applied"] else "")))
    (args.output / "summary.json").write_text(json.dumps(rows, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
