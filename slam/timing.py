"""Per-stage wall-clock timing of the SLAM loop (no I/O)."""
from __future__ import annotations

import resource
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


def peak_memory_mb() -> dict[str, float]:
    """Peak resident memory (MB) of this process and of its largest finished child process (the
    odometry worker, once closed), and their sum: an upper bound of the two together."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return {"peak_memory_mb": own + child, "peak_memory_main_mb": own, "peak_memory_worker_mb": child}
