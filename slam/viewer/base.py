"""The viewer side channel: a `Viewer` protocol, a do-nothing `NullViewer`, and `get_viewer`, which
the runner calls once. The real one (rerun) is in slam/viewer/rerun_stream.py and is imported only when
asked for, so a run without `--viewer` / `--save-rrd` never imports rerun and pays one no-op
method call per scan.

Frames: the runner's world is the first scan's sensor frame (the odometry's world), as in the
pipeline; ground truth is handed over in that same frame.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from slam.config import ViewerConfig
    from slam.datasets.base import Frame


class Viewer(Protocol):
    """What the runner tells a viewer: the run's start, every scan after the pipeline took it, the end."""

    def start(self, gt_world: np.ndarray | None) -> None:
        """gt_world: (N,4,4) ground-truth sensor poses in the run's world frame, or None."""

    def on_scan(self, index: int, frame: "Frame", result, pipeline) -> None:
        """Scan `index` (frame: sensor-frame points) was processed by the SlamPipeline `pipeline`;
        result is the ScanResult it produced."""

    def on_finish(self, pipeline) -> None:
        """The sequence ended and the last loops were closed: show the final estimate."""

    def close(self) -> None:
        """Flush and release the sinks (the recording file is complete after this)."""


class NullViewer:
    """Logging off: every hook does nothing."""

    def start(self, gt_world: np.ndarray | None) -> None:
        pass

    def on_scan(self, index: int, frame, result, pipeline) -> None:
        pass

    def on_finish(self, pipeline) -> None:
        pass

    def close(self) -> None:
        pass


def get_viewer(config: "ViewerConfig", spawn: bool = False, save_rrd: Path | None = None) -> Viewer:
    """NullViewer unless a live viewer (`spawn`) or a recording file (`save_rrd`, .rrd) is asked for.
    Raises DependencyError when rerun-sdk is not installed."""
    if not spawn and save_rrd is None:
        return NullViewer()
    from slam.viewer.rerun_stream import RerunViewer

    return RerunViewer(spawn=spawn, save_rrd=save_rrd, scan_every=config.scan_every,
                       max_scan_points=config.max_scan_points, max_map_points=config.max_map_points,
                       projection=(config.projection_grid, config.projection_max_range_m, config.projection_zoom))
