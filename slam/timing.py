"""Per-stage wall-clock timing of the SLAM loop (no I/O)."""
from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np


class StageTimer:
    """Collects seconds per named stage; `summary` gives median / p95 / mean in milliseconds."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = defaultdict(list)

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.samples[stage].append(time.perf_counter() - start)

    def add(self, stage: str, seconds: float) -> None:
        """A sample timed elsewhere (e.g. in the odometry worker process)."""
        self.samples[stage].append(seconds)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for stage, values in self.samples.items():
            ms = np.asarray(values) * 1e3
            out[stage] = {"count": int(len(ms)), "median_ms": float(np.median(ms)),
                          "p95_ms": float(np.percentile(ms, 95)), "mean_ms": float(ms.mean()),
                          "total_s": float(ms.sum() / 1e3)}
        return out
