"""The geometric segmenter on real sensors: fixed HDL-64E constants against estimated ones.

    python -m slam.bench.sensor_estimation [--real DIR] [--every 10]

1. SemanticKITTI (DIR/semantickitti_frames: 32 HDL-64E scans, 4 per sequence, point labels):
   per-attribute IoU, summed over all points as slam/bench/segmentation_iou.py does, of the
   segmenter with the fixed constants (1.73 m, -24.8..+2 deg, no levelling), with the estimates
   (the default) and with the raw estimates (no snapping to the reference values); one segmenter
   per sequence, since the frames of a run share a sensor. Also the estimates per sequence.
2. FAST-LIO2 keyframes (DIR/fastlio2_sc-slam_keyframes: Livox Avia HKU_1/HKU_2, Ouster OS1-64
   Riverside02; no labels): every `--every`-th scan through one segmenter per run; the running
   estimates, the share of points per attribute with fixed and estimated values, and against each
   scan's own ground plane (sensor.fit_ground_plane, a flat-floor proxy for the truth): the share
   of the points within 0.15 m of it called GROUND and the share of GROUND points more than 0.5 m
   off it.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from loopclosure.semantics.attributes import ATTRIBUTE_NAMES, GROUND
from loopclosure.semantics.geometric import GeometricSegmenter
from loopclosure.semantics.sensor import REFERENCE_FOV_DEG, REFERENCE_HEIGHT_M, fit_ground_plane
from slam.bench.real_data import REAL_DATA
from slam.bench.real_segmentation import measure_with, pooled, sequences

FIXED = {"sensor_height_m": REFERENCE_HEIGHT_M, "vertical_fov_deg": REFERENCE_FOV_DEG, "level_tilt_deg": None}
MODES = {"fixed": FIXED, "estimated": {}, "raw estimates": {}}


def _segmenter(mode: str) -> GeometricSegmenter:
    seg = GeometricSegmenter(**MODES[mode])
    if mode == "raw estimates":
        seg.sensor.height_tolerance = seg.sensor.fov_tolerance = 0.0
    return seg


def kitti(root: Path) -> None:
    seqs = sequences(root)
    print(f"SemanticKITTI: {sum(len(list((s / 'velodyne').glob('*.bin'))) for s in seqs)} scans, {len(seqs)} sequences")
    print("| constants | ground | structure | object | dynamic | mIoU |\n|---|---|---|---|---|---|")
    estimates = []
    for mode in MODES:
        per_seq, _, used = measure_with(lambda: _segmenter(mode), seqs)
        if mode == "estimated":
            estimates = [(n, seg.sensor.height_estimate, seg.sensor.fov_estimate, seg.state) for n, seg in used.items()]
        iou = pooled(per_seq, list(per_seq))
        print(f"| {mode} | " + " | ".join(f"{v:.4f}" for v in iou) + f" | {iou.mean():.4f} |")
    for name, h, fov, st in estimates:
        print(f"  seq {name}: estimated height {h:.3f} m, band {fov[0]:.1f}..{fov[1]:.2f} deg; "
              f"used {st.height_m:.2f} m, {st.fov_deg[0]:.1f}..{st.fov_deg[1]:.1f} deg")
    print(f"  mean estimated height {np.mean([e[1] for e in estimates]):.3f} m")


def keyframes(root: Path, every: int) -> None:
    from slam.datasets.folder import read_scan_file

    names = [ATTRIBUTE_NAMES[a] for a in range(5)]
    print(f"\nFAST-LIO2 keyframes, every {every}th scan; shares of points " + "/".join(names))
    for run in sorted(p for p in root.iterdir() if (p / "Scans").is_dir()):
        files = sorted((run / "Scans").glob("*.pcd"))[::every]
        clouds = [read_scan_file(f)[0][:, :3].astype(np.float32) for f in files]
        planes = [fit_ground_plane(c) for c in clouds]
        for mode in ("fixed", "estimated"):
            seg, shares, recall, false = _segmenter(mode), [], [], []
            heights, tops = [], []
            for c, plane in zip(clouds, planes):
                pred = seg.segment(c)
                shares.append(np.bincount(pred, minlength=5) / len(pred))
                heights.append(seg.state.height_m)
                tops.append(seg.state.fov_deg[1])
                if plane is not None:
                    d = np.abs(c @ plane.normal + plane.height)
                    recall.append(np.mean(pred[d < 0.15] == GROUND))
                    if np.any(pred == GROUND):
                        false.append(np.mean(d[pred == GROUND] > 0.5))
            s = np.mean(shares, axis=0)
            est = ""
            if mode == "estimated":
                fov = seg.sensor.fov_estimate
                tilts = [p.tilt_deg for p in planes if p is not None]
                est = (f"; estimate at the end: height {seg.sensor.height_estimate:.2f} m (used: median "
                       f"{np.median(heights):.2f}, {min(heights):.2f}..{max(heights):.2f}), band {fov[0]:.1f}.."
                       f"{fov[1]:.1f} deg (top used {min(tops):.1f}..{max(tops):.1f}), "
                       f"median tilt {np.median(tilts):.1f} deg")
            print(f"  {run.name} {mode:9s} ({len(clouds)} scans): " + "/".join(f"{v:.3f}" for v in s)
                  + f"; near-plane points called ground {np.mean(recall):.3f}, "
                  f"ground off the plane {np.mean(false):.3f}{est}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--real", type=Path, default=REAL_DATA,
                   help="the folder holding semantickitti_frames/ and fastlio2_sc-slam_keyframes/")
    p.add_argument("--every", type=int, default=10, help="keyframe scans: use every this many")
    args = p.parse_args(argv)
    kitti(args.real / "semantickitti_frames")
    keyframes(args.real / "fastlio2_sc-slam_keyframes", args.every)


if __name__ == "__main__":
    main()
