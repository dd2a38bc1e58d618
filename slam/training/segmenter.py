"""Train the "learned" segmenter on synthetic labelled sequences and write its weights file.

    pse-slam train-segmenter --out loopclosure/weights/segmenter.pt

Simulates short sequences (seeds 500-504: never the evaluation seeds 0, 1 or >= 1000), turns them
into range images of single scans and of local-map-like clouds (3-5 and 8-20 consecutive scans
merged with the ground-truth poses, voxelised at 0.3 m, cropped at 60 m, as `slam.local_maps.builders`
builds them), and trains `RangeUNet` with class-balanced cross-entropy on random azimuth crops,
turns and mirror images. Seeded; one thread by default (the time it takes: docs/results.md).
"""
from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from slam.errors import ConfigError
from loopclosure.semantics.attributes import attributes_from_labels
from loopclosure.semantics.range_image import RangeImageSpec, pixel_labels, project

log = logging.getLogger(__name__)
IGNORE = 255


def build_samples(sequence_dirs: list[Path], spec: RangeImageSpec, every: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(images (S,6,H,W) float16, labels (S,2,H,W) uint8) from every `every`-th scan of each sequence:
    the scan itself, a 3-5 scan map and (every other time) an 8-20 scan map around it."""
    from tqdm import tqdm

    from slam.training.labelled import LabelledSequence

    images, labels = [], []
    with tqdm(total=len(sequence_dirs), desc="range images", unit="sequence") as bar:
        for d in sequence_dirs:
            seq = LabelledSequence(d)  # one at a time: it caches its voxelised scans
            for i, k in enumerate(range(0, len(seq), every)):
                clouds = [seq.scan(k), seq.local_map(k, int(rng.integers(3, 6)))]
                if i % 2 == 0:
                    clouds.append(seq.local_map(k, int(rng.integers(8, 21))))
                for c in clouds:
                    ri = project(c.points, spec)
                    images.append(ri.image.astype(np.float16))
                    labels.append(pixel_labels(ri, attributes_from_labels(c.labels), spec, IGNORE))
            bar.update()
    return np.stack(images), np.stack(labels)


def class_weights(labels: np.ndarray, num_classes: int) -> np.ndarray:
    """Inverse square-root frequency weights (num_classes,), mean 1 over the classes present."""
    freq = np.bincount(labels[labels != IGNORE].ravel(), minlength=num_classes).astype(np.float64)
    w = np.where(freq > 0, 1.0 / np.sqrt(np.maximum(freq, 1.0)), 0.0)
    return (w / w[freq > 0].mean()).astype(np.float32)


def augment_batch(images: np.ndarray, labels: np.ndarray, idx: np.ndarray, crop: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random turn (circular shift in azimuth), mirror image and azimuth crop of samples idx."""
    x, y = [], []
    width = images.shape[-1]
    for i in idx:
        img, lab = images[i], labels[i]
        if rng.random() < 0.5:  # mirror: azimuth -> -azimuth
            img, lab = img[..., ::-1], lab[..., ::-1]
        start = int(rng.integers(width))
        cols = (start + np.arange(crop)) % width
        x.append(img[..., cols].astype(np.float32))
        y.append(lab[..., cols])
    return np.stack(x), np.stack(y).astype(np.int64)


def train(images: np.ndarray, labels: np.ndarray, channels: tuple[int, ...], steps: int, batch: int,
          lr: float, crop: int, seed: int):
    """Train a RangeUNet; returns it (eval mode) and the final smoothed loss."""
    import torch
    from torch.nn import functional as F
    from tqdm import tqdm

    from loopclosure.semantics.range_net import NUM_CLASSES, RangeUNet

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 2])
    net = RangeUNet(channels=channels)
    weight = torch.from_numpy(class_weights(labels, NUM_CLASSES))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    smooth = None
    with tqdm(range(steps), desc="training", unit="step") as bar:
        for _ in bar:
            x, y = augment_batch(images, labels, rng.integers(len(images), size=batch), crop, rng)
            logits = net(torch.from_numpy(x)).transpose(1, 2)  # (B,classes,layers,H,W)
            loss = F.cross_entropy(logits, torch.from_numpy(y), weight=weight, ignore_index=IGNORE)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            smooth = loss.item() if smooth is None else 0.95 * smooth + 0.05 * loss.item()
            bar.set_postfix(loss=f"{smooth:.3f}")
    return net.eval(), smooth


def save(net, spec: RangeImageSpec, out: Path, meta: dict) -> None:
    import dataclasses

    import torch

    out.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": 1, "channels": list(net.channels), "spec": dataclasses.asdict(spec),
            "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()}, "meta": meta}
    tmp = out.with_name(out.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, out)


def train_segmenter(out: Path, seeds: list[int], scans: int = 120, every: int = 2, steps: int = 3000,
                    batch: int = 8, crop: int = 256, lr: float = 4e-3, channels: tuple[int, ...] = (8, 16, 32, 64),
                    seed: int = 0, threads: int = 1, data: Path | None = None) -> dict:
    """Simulate `scans` scans per seed (in `data`, default a temporary folder), train, write the
    weights file `out`; returns its metadata. Seeds 0, 1 and >= 1000 are kept for evaluation."""
    if any(s in (0, 1) or s >= 1000 for s in seeds):
        raise ConfigError("seeds 0, 1 and >= 1000 are kept for evaluation")
    import torch

    from slam.simulation import simulate

    torch.set_num_threads(threads)
    start, spec = time.perf_counter(), RangeImageSpec()
    with tempfile.TemporaryDirectory() as tmp:
        root = data or Path(tmp)
        dirs = [simulate(root / f"seed{s}", s, num_scans=scans) for s in seeds]
        images, labels = build_samples(dirs, spec, every, np.random.default_rng([seed, 1]))
    log.info("%d range images (%.0f s so far)", len(images), time.perf_counter() - start)
    net, loss = train(images, labels, tuple(channels), steps, batch, lr, crop, seed)
    meta = {"seeds": list(seeds), "scans": scans, "samples": len(images), "steps": steps, "batch": batch,
            "crop": crop, "final_loss": round(float(loss), 4), "seconds": round(time.perf_counter() - start, 1),
            "threads": threads}
    save(net, spec, out, meta)
    log.info("wrote %s (%.0f kB) after %.0f s", out, out.stat().st_size / 1e3, meta["seconds"])
    return meta
