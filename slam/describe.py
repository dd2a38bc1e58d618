"""`pse-slam describe`: one descriptor row per scan of a sequence."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from loopclosure.descriptors.base import get_descriptor
from loopclosure.types import LocalMap
from slam.config import SlamConfig
from slam.datasets.base import Dataset
from slam.errors import BadScanError, SlamError
from slam.loop_closer import descriptor_params


def describe_sequence(dataset: Dataset, config: SlamConfig, output: Path, progress: bool = True) -> np.ndarray:
    """(N, D) float32 descriptors of every scan (its own points as the local map), saved to `output`.

    An unreadable scan gets a row of NaN so rows stay aligned with scan indices.
    """
    descriptor = get_descriptor(config.loop_closure.descriptor, **descriptor_params(config.loop_closure))
    rows: list[np.ndarray | None] = []
    for i in tqdm(range(len(dataset)), desc="describe", unit="scan", disable=not progress):
        try:
            frame = dataset[i]
        except BadScanError:
            rows.append(None)
            continue
        rows.append(descriptor.describe(LocalMap(frame.points, frame.labels, view=frame.points)).vector)
    width = next((len(r) for r in rows if r is not None), None)
    if width is None:
        raise SlamError(f"{getattr(dataset, 'name', 'dataset')}: no readable scan to describe")
    out = np.stack([np.full(width, np.nan, np.float32) if r is None else r for r in rows]).astype(np.float32)
    np.save(output, out)
    return out
