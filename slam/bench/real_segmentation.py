"""Segmenters on real scans: per-attribute IoU on the SemanticKITTI frames, tuning and held-out split.

    python -m slam.bench.real_segmentation [--real DIR] [--tuned 00 01 02 03 04 05]

DIR/semantickitti_frames holds 32 real HDL-64E scans (KITTI 00-07, 4 frames each) with point
labels. Every segmenter runs over each sequence in order (one instance per sequence: the sensor
estimates run over a sequence, as in a SLAM run). IoU is summed over all points, as
slam/bench/segmentation_iou.py does (UNKNOWN predictions count as wrong), for the sequences whose
frames chose the geometric thresholds (`--tuned`; the wall-flatness threshold was chosen on them) and for the
others, which no choice saw; the column "unlabelled ignored" follows SemanticKITTI's own evaluation,
where unlabelled and outlier points count for no class. Time is the median ms per scan on this
process's threads.
Rows: geometric (the default, with its porosity test, `porous_share` 0.01, and its rough-ground
test, `ground_roughness` 0.06 m, both chosen on the tuned sequences), geometric without the
rough-ground test, without either test, geometric with the wall-flatness test too
(`wall_normal_z` 0.3, chosen on the tuned sequences), the learned range-image network (trained on
synthetic scans only). Each scan is its own view (`Segmenter.segment`'s view).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable

import numpy as np

from loopclosure.semantics.attributes import ATTRIBUTE_NAMES, UNKNOWN, attribute_overlap, attributes_from_labels
from loopclosure.semantics.base import Segmenter, get_segmenter
from slam.datasets.kitti import read_bin, read_labels

TUNED = ("00", "01", "02", "03", "04", "05")
ROWS = {"geometric": ("geometric", {}), "geometric, no rough-ground test": ("geometric", {"ground_roughness": None}),
        "geometric, neither test": ("geometric", {"ground_roughness": None, "porous_share": None}),
        "geometric, wall test 0.3": ("geometric", {"wall_normal_z": 0.3}), "learned": ("learned", {})}


def sequences(root: Path) -> list[Path]:
    from slam.errors import DataError

    seqs = sorted(p for p in root.iterdir() if (p / "velodyne").is_dir()) if root.is_dir() else []
    if not seqs:
        raise DataError(root, "no SemanticKITTI sequences here (NN/velodyne/*.bin with NN/labels/*.label)")
    return seqs


def measure(name: str, params: dict, seqs: list[Path]) -> tuple[dict[str, tuple[np.ndarray, ...]], float]:
    """({sequence: (intersection (4,), union (4,), union without unlabelled truth (4,))}, median ms
    per scan) of one registered segmenter."""
    per_seq, ms, _ = measure_with(lambda: get_segmenter(name, **params), seqs)
    return per_seq, ms


def measure_with(make: Callable[[], Segmenter], seqs: list[Path]) -> tuple[dict, float, dict[str, Segmenter]]:
    """`measure` with a fresh segmenter from make() per sequence; also {sequence: that segmenter}
    after its last scan (its running sensor estimates)."""
    per_seq, times, used = {}, [], {}
    for seq in seqs:
        seg, inter, union, union_known = make(), np.zeros(4), np.zeros(4), np.zeros(4)
        for f in sorted((seq / "velodyne").glob("*.bin")):
            points = read_bin(f)[:, :3]
            truth = attributes_from_labels(read_labels(seq / "labels" / f"{f.stem}.label", len(points)))
            t = time.perf_counter()
            pred = seg.segment(points)  # a scan: its own view
            times.append(time.perf_counter() - t)
            i, u = attribute_overlap(truth, pred)
            known = truth != UNKNOWN  # SemanticKITTI's unlabelled and outlier points
            inter, union, union_known = inter + i, union + u, union_known + attribute_overlap(truth[known], pred[known])[1]
        per_seq[seq.name], used[seq.name] = (inter, union, union_known), seg
    return per_seq, 1e3 * float(np.median(times)), used


def pooled(per_seq: dict[str, tuple[np.ndarray, ...]], names: list[str], ignore_unlabelled: bool = False) -> np.ndarray:
    """IoU per attribute (4,) over the sequences names; ignore_unlabelled: as SemanticKITTI's own
    evaluation, points without a class (unlabelled, outlier) count for no attribute (else a
    prediction on them is wrong)."""
    inter = sum((per_seq[n][0] for n in names), np.zeros(4))
    union = sum((per_seq[n][2 if ignore_unlabelled else 1] for n in names), np.zeros(4))
    return inter / np.maximum(union, 1)


def main(argv: list[str] | None = None) -> None:
    from slam.bench.real_data import REAL_DATA

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--real", type=Path, default=None, help="the real-data folder (default: ../shared/data/real or $PSE_SLAM_REAL_DATA)")
    p.add_argument("--tuned", nargs="+", default=list(TUNED), help="sequences that chose the thresholds")
    args = p.parse_args(argv)
    seqs = sequences((args.real or REAL_DATA) / "semantickitti_frames")
    tuned = [s.name for s in seqs if s.name in args.tuned]
    held = [s.name for s in seqs if s.name not in args.tuned]
    print(f"SemanticKITTI frames: tuned on {','.join(tuned)}; held out {','.join(held)}")
    names = [ATTRIBUTE_NAMES[a] for a in range(4)]
    print("| segmenter | frames | " + " | ".join(names) + " | mIoU | mIoU, unlabelled ignored | ms/scan |\n|---|---|"
          + "---|" * 7)
    for row, (name, params) in ROWS.items():
        per_seq, ms = measure(name, params, seqs)
        for label, group in (("tuned", tuned), ("held out", held), ("all", tuned + held)):
            if group:
                v = pooled(per_seq, group)
                known = pooled(per_seq, group, ignore_unlabelled=True).mean()
                print(f"| {row} | {label} | " + " | ".join(f"{x:.3f}" for x in v) + f" | {v.mean():.3f} | {known:.3f} | {ms:.1f} |")
        print(f"| {row} | per sequence mIoU | " + ", ".join(f"{n} {pooled(per_seq, [n]).mean():.2f}" for n in per_seq)
              + " | | | | | | |")


if __name__ == "__main__":
    main()
