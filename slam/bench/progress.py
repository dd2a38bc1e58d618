"""A tqdm bar fed by `progress(done, total)` callbacks, the form simulate, run_sequence's helpers and the
benchmarks report progress in (the command line's bars too)."""
from __future__ import annotations

from typing import Callable


def progress_bar(desc: str, unit: str = "scan", show: bool = True) -> tuple[object, Callable[[int, int], None]]:
    """(the tqdm bar, to close when done; update(done, total), which sets and redraws it)."""
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit=unit, dynamic_ncols=True, disable=not show)

    def update(done: int, total: int) -> None:
        bar.total, bar.n = total, done
        bar.refresh()

    return bar, update
