"""Peers on the same sequence: pse-slam, its odometry alone, KISS-ICP alone, and KISS-SLAM.

    python -m slam.bench.peers [DATA] [--sequence 00] [--scans 300] [--peers-venv /tmp/peers]

DATA is a KITTI-layout root (default data/demo, the `pse-slam simulate` town). KISS-SLAM pins
older numpy/pydantic, so it is never a dependency: it runs from its own virtual environment
(created with `python -m venv VENV && VENV/bin/pip install kiss-slam` unless --no-install), in a
child process that reads the same .bin scans and gives each point its azimuth time, as ours does.
Its poses are scored as they come (`ate_m`) and also moved back by half of each scan's motion
(`ate_mid_sweep_m`), in case they refer to the end of the sweep (the ground truth is at mid-sweep).
When KISS-SLAM cannot be installed, it is skipped.

Wall time: the scan loop, reading included, after imports. ATE: SE(3)-aligned RMSE of sensor
positions against the ground truth (slam.evaluation.trajectory). Ratios are against pse-slam.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

KISS_SLAM_CHILD = r'''
import sys, time
from pathlib import Path
import numpy as np
from kiss_slam.config import load_config
from kiss_slam.slam import KissSLAM

velodyne, n, out = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
files = sorted(velodyne.glob("*.bin"))[:n]
slam = KissSLAM(load_config(None))
start = time.perf_counter()
for f in files:
    pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    stamps = (np.pi - np.arctan2(pts[:, 1], pts[:, 0])) / (2.0 * np.pi)
    slam.process_scan(pts, stamps)
slam.generate_new_node()
slam.local_map_graph.erase_last_local_map()
poses, _ = slam.fine_grained_optimization()
wall = time.perf_counter() - start
np.save(out, np.asarray(poses))
print("WALL", wall, "CLOSURES", len(slam.get_closures()))
'''


def _ate(gt: np.ndarray, poses: np.ndarray) -> float:
    from slam.evaluation.trajectory import evaluate_trajectories

    return float(evaluate_trajectories(gt[: len(poses)], poses)["after"]["ate_rmse_m"])


def run_pse_slam(dataset, cfg, n: int, out: Path) -> dict:
    from slam.runner import run_sequence

    summary = run_sequence(dataset, cfg, out / "pse-slam", progress=False, max_scans=n)
    m = summary.metrics
    return {"wall_s": m["wall_s"], "ate_m": m["trajectory"]["after"]["ate_rmse_m"],
            "ate_odometry_m": m["trajectory"]["before"]["ate_rmse_m"], "loops": summary.loops_accepted}


def run_odometry(dataset, cfg, n: int, kind: str) -> dict:
    """One odometry kind alone (vgicp: ours; kiss-icp: KISS-ICP), through the wrapper pse-slam
    uses (same settings, same mid-sweep deskew)."""
    from slam.bench.pipeline import odometry_baseline

    timing, poses = odometry_baseline(dataset, cfg.model_copy(update={"odometry": cfg.odometry.model_copy(
        update={"kind": kind})}), n)
    return {"wall_s": timing["wall_s"], "ate_m": _ate(dataset.gt_poses, poses)}


def _peers_python(venv: Path, install: bool) -> tuple[Path | None, str]:
    py = venv / "bin" / "python"
    check = [str(py), "-c", "import kiss_slam"]
    if py.is_file() and subprocess.run(check, capture_output=True).returncode == 0:
        return py, "ok"
    if not install:
        return None, f"kiss-slam not found in {venv} (--no-install given)"
    steps = [[sys.executable, "-m", "venv", str(venv)], [str(py), "-m", "pip", "install", "-q", "kiss-slam"]]
    for step in steps:
        res = subprocess.run(step, capture_output=True, text=True, timeout=1800)
        if res.returncode != 0:
            return None, f"cannot install kiss-slam into {venv}: {(res.stderr or res.stdout).strip()[-300:]}"
    return (py, "installed") if subprocess.run(check, capture_output=True).returncode == 0 else (None, "import failed")


def _to_mid_sweep(poses: np.ndarray) -> np.ndarray:
    """End-of-sweep poses -> mid-sweep: back by half of each scan's motion (the first: the second's)."""
    from slam import geometry

    out = poses.copy()
    for i in range(len(poses)):
        a, b = (i - 1, i) if i else (0, 1)
        delta = geometry.inv(poses[a]) @ poses[b]
        half_back = geometry.interpolate_poses(np.eye(4), geometry.inv(delta), np.array([0.5]))[0]
        out[i] = poses[i] @ half_back
    return out


def run_kiss_slam(py: Path, velodyne: Path, n: int, gt: np.ndarray) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        child, out = Path(tmp) / "child.py", Path(tmp) / "poses.npy"
        child.write_text(KISS_SLAM_CHILD)
        res = subprocess.run([str(py), str(child), str(velodyne), str(n), str(out)], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"kiss-slam failed: {res.stderr.strip()[-500:]}")
        fields = res.stdout.split()
        poses = np.load(out)
    wall = float(fields[fields.index("WALL") + 1])
    return {"wall_s": wall, "ate_m": _ate(gt, poses), "ate_mid_sweep_m": _ate(gt, _to_mid_sweep(poses)),
            "loops": int(fields[fields.index("CLOSURES") + 1])}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", type=Path, default=Path("data/demo"))
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--scans", type=int, default=300)
    ap.add_argument("--peers-venv", type=Path, default=Path("/tmp/peers"))
    ap.add_argument("--no-install", action="store_true", help="do not try to create the peers' venv")
    ap.add_argument("--output", type=Path, default=None, help="folder (default results/peers/<time>)")
    args = ap.parse_args(argv)

    from slam.config import load_config
    from slam.datasets import get_dataset

    cfg = load_config()
    dataset = get_dataset("kitti", args.data, sequence=args.sequence)
    n = min(args.scans, len(dataset))
    out = args.output or Path("results/peers") / time.strftime("%Y%m%d_%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    rows = {"pse-slam": run_pse_slam(dataset, cfg, n, out),
            f"{cfg.odometry.kind} (our odometry)": run_odometry(dataset, cfg, n, cfg.odometry.kind)}
    if cfg.odometry.kind != "kiss-icp":
        rows["kiss-icp (odometry)"] = run_odometry(dataset, cfg, n, "kiss-icp")
    py, why = _peers_python(args.peers_venv, not args.no_install)
    if py is None:
        print(f"kiss-slam skipped: {why}")
    else:
        velodyne = Path(args.data) / "sequences" / args.sequence / "velodyne"
        rows["kiss-slam"] = run_kiss_slam(py, velodyne, n, dataset.gt_poses)
    ref = rows["pse-slam"]
    print(f"{n} scans of {args.data} sequence {args.sequence}; ratios against pse-slam")
    print(f"{'method':<22}{'wall s':>9}{'scans/s':>9}{'ATE m':>9}{'wall x':>9}{'ATE x':>8}{'loops':>7}")
    for name, r in rows.items():
        r["fps"] = n / r["wall_s"]
        r["wall_ratio"], r["ate_ratio"] = r["wall_s"] / ref["wall_s"], r["ate_m"] / ref["ate_m"]
        print(f"{name:<22}{r['wall_s']:>9.1f}{r['fps']:>9.2f}{r['ate_m']:>9.3f}{r['wall_ratio']:>9.2f}"
              f"{r['ate_ratio']:>8.2f}{str(r.get('loops', '-')):>7}")
    report = {"data": str(args.data), "sequence": args.sequence, "scans": n, "methods": rows,
              "skipped": None if py else why}
    (out / "peers.json").write_text(json.dumps(report, indent=2))
    print(f"report: {out / 'peers.json'}")
    return report


if __name__ == "__main__":
    main()
