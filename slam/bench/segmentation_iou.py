"""Per-attribute IoU and time of the segmenters on held-out synthetic scans and local maps.

    python -m slam.bench.segmentation_iou [--quick] [--seeds 2000 2001] [--data DIR]

Protocol: sequences simulated with seeds 2001 and 2002 by default (the learned segmenter trains on
500-504, the geometric thresholds were tuned on 2000, the other benchmarks use 0, 1 and 1000+); every `--every`-th scan is a sample centre, used as a single
scan and as a 5-scan local map (ground-truth poses, 0.3 m voxels, 60 m radius, in the centre scan's
sensor frame) and, unless --quick, as a 20-scan map (the pipeline's 20 m window). IoU is summed over
all points of all clouds per attribute; UNKNOWN predictions count as wrong. Time is the median ms per
cloud on one thread (pin the process with `taskset -c 0` for a one-core figure). The last line times
the geometric segmenter on 100k-point local maps (20 scans at 0.2 m voxels, thinned to 100k points
in their voxel order; best of three runs per map, median over maps).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from loopclosure.semantics.attributes import ATTRIBUTE_NAMES, attribute_overlap, attributes_from_labels
from loopclosure.semantics.base import get_segmenter
from slam.training.labelled import LabelledCloud, LabelledSequence

ATTRS = (0, 1, 2, 3)  # ground, structure, object, dynamic
SOURCES = ("labels", "geometric", "learned")


def clouds(seq: LabelledSequence, centres: range, kind: str) -> list[LabelledCloud]:
    if kind == "scan":
        return [seq.scan(k) for k in centres]
    return [seq.local_map(k, int(kind.removeprefix("map"))) for k in centres]


def measure(segmenter, samples: list[LabelledCloud]) -> tuple[np.ndarray, float, float]:
    """(IoU per attribute (4,), median ms per cloud, mean points per cloud)."""
    inter, union, times = np.zeros(len(ATTRS)), np.zeros(len(ATTRS)), []
    for c in samples:
        t = time.perf_counter()
        pred = segmenter.segment(c.points, c.labels if segmenter.name == "labels" else None, view=c.view)
        times.append(time.perf_counter() - t)
        i, u = attribute_overlap(attributes_from_labels(c.labels), pred)
        inter, union = inter + i, union + u
    return inter / np.maximum(union, 1), 1e3 * float(np.median(times)), float(np.mean([len(c.points) for c in samples]))


def time_dense_maps(seq: LabelledSequence, centres: range, size: int = 100_000) -> tuple[float, int]:
    """Median ms of the geometric segmenter on local maps cut to `size` points, and how many maps."""
    seg, times = get_segmenter("geometric"), []
    for k in centres:
        pts = seq.local_map(k, 20, voxel=0.2).points
        if len(pts) < size:
            continue
        pts = pts[np.linspace(0, len(pts) - 1, size).astype(np.int64)]  # keeps the map's voxel order
        seg.segment(pts)  # warm caches of this grid size
        best = np.inf
        for _ in range(3):  # best of three: the machine may be shared
            t = time.perf_counter()
            seg.segment(pts)
            best = min(best, time.perf_counter() - t)
        times.append(best)
    return (1e3 * float(np.median(times)) if times else float("nan")), len(times)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one short sequence, scans and 5-scan maps only")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="held-out simulation seeds (>= 2000)")
    p.add_argument("--scans", type=int, default=None, help="scans per sequence")
    p.add_argument("--every", type=int, default=None, help="sample centre spacing in scans")
    p.add_argument("--data", type=Path, default=None, help="folder for the simulated sequences (default: temporary)")
    args = p.parse_args(argv)
    seeds = args.seeds or ([2001] if args.quick else [2001, 2002])
    if min(seeds) < 2000:
        p.error("seeds below 2000 are used for training or other benchmarks")
    num_scans, every = args.scans or (30 if args.quick else 120), args.every or (6 if args.quick else 5)
    kinds = ("scan", "map5") if args.quick else ("scan", "map5", "map20")

    import torch

    torch.set_num_threads(1)
    from slam.simulation import simulate

    segmenters = {name: get_segmenter(name) for name in SOURCES}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or Path(tmp)
        seqs = [LabelledSequence(simulate(root / f"seed{s}", s, num_scans=num_scans)) for s in seeds]
        centres = range(every // 2, num_scans, every)
        header = ["source", "cloud", *(ATTRIBUTE_NAMES[a] for a in ATTRS), "mIoU", "ms/cloud", "points"]
        print(f"held-out seeds {seeds}, {len(centres)} centres each, {num_scans} scans per sequence")
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for kind in kinds:
            samples = [c for s in seqs for c in clouds(s, centres, kind)]
            for name, seg in segmenters.items():
                iou, ms, pts = measure(seg, samples)
                cells = [name, kind, *(f"{v:.3f}" for v in iou), f"{iou.mean():.3f}", f"{ms:.1f}", f"{pts:.0f}"]
                print("| " + " | ".join(cells) + " |")
        ms, n = time_dense_maps(seqs[0], centres)
        print(f"geometric on 100k-point local maps: {ms:.1f} ms median over {n} maps (one thread)")


if __name__ == "__main__":
    main()
