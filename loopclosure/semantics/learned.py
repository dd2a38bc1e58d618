"""The "learned" segmenter: a tiny range-image U-Net (`range_net`) trained on the synthetic labels.

The cloud (a scan or a local map, sensor frame) is projected to a spherical range image (nearest
point wins), the network predicts an attribute per pixel and every point takes its pixel's class.
Weights ship in loopclosure/weights/segmenter.pt and are read from there by default (never fetched);
`pse-slam train-segmenter --out loopclosure/weights/segmenter.pt` rebuilds them.
"""
from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from loopclosure.semantics.range_image import RangeImageSpec, point_classes, project

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "segmenter.pt"
TRAIN_COMMAND = "pse-slam train-segmenter --out loopclosure/weights/segmenter.pt"


def _torch():
    try:
        import torch
    except ImportError as e:
        from slam.errors import DependencyError

        raise DependencyError("the learned segmenter needs torch: pip install torch==2.13.0") from e
    return torch


def load_model(path: Path | str = DEFAULT_WEIGHTS):
    """(network in eval mode, RangeImageSpec) from a weights file written by `pse-slam train-segmenter`."""
    torch = _torch()
    from loopclosure.semantics.range_net import RangeUNet

    path = Path(path)
    if not path.is_file():
        from slam.errors import DataError

        raise DataError(path, f"no segmenter weights; train them with: {TRAIN_COMMAND}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        net = RangeUNet(channels=tuple(blob["channels"]))
        net.load_state_dict({k: v.float() for k, v in blob["state_dict"].items()})
    except (KeyError, RuntimeError, ValueError, pickle.UnpicklingError) as e:  # truncated, or another model's
        from slam.errors import DataError

        raise DataError(path, f"not a segmenter weights file ({e}); retrain with: {TRAIN_COMMAND}") from e
    return net.eval(), RangeImageSpec(**blob["spec"])


class LearnedSegmenter:
    """weights: a file from `pse-slam train-segmenter` (default: the shipped one). num_threads: torch CPU threads
    to use (torch's setting is process-wide, so None leaves it alone)."""

    name = "learned"

    def __init__(self, weights: Path | str | None = None, num_threads: int | None = None):
        self.net, self.spec = load_model(weights or DEFAULT_WEIGHTS)
        if num_threads is not None:
            _torch().set_num_threads(int(num_threads))

    def predict_image(self, image: np.ndarray) -> np.ndarray:
        """(2,H,W) uint8 attribute per pixel of the near and far layer of a range image (6,H,W)."""
        torch = _torch()
        with torch.inference_mode():
            logits = self.net(torch.from_numpy(image)[None])
        return logits[0].argmax(1).to(torch.uint8).numpy()

    def segment(self, points: np.ndarray, labels: np.ndarray | None = None,
                view: np.ndarray | None = None) -> np.ndarray:
        if len(points) == 0:
            return np.zeros(0, dtype=np.uint8)
        ri = project(points, self.spec)
        return point_classes(ri, self.predict_image(ri.image))
