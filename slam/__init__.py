"""pse-slam: LiDAR pose-graph SLAM back-end with verified loop closure.

The public API, what `examples/` use:

    from slam import SlamPipeline, load_config, get_dataset      # full SLAM, our odometry
    from slam import LoopClosureBackend                           # loop closure for your odometry
    from slam import run_sequence, evaluate_trajectories          # the runner, trajectory metrics

Names are imported when first used (PEP 562), so `import slam.geometry` stays light and this
package imports none of its modules up front.
"""
import importlib
import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

_API = {
    "SlamConfig": "slam.config", "load_config": "slam.config", "dump_config": "slam.config",
    "SlamError": "slam.errors",
    "get_dataset": "slam.datasets", "Frame": "slam.datasets.base",
    "SlamPipeline": "slam.pipeline", "ScanResult": "slam.pipeline",
    "resolve_azimuth_times": "slam.odometry.deskew",
    "LoopClosureBackend": "slam.backend", "LoopClosure": "slam.backend",
    "run_sequence": "slam.runner", "RunSummary": "slam.runner",
    "load_session": "slam.session", "Relocalizer": "slam.relocalize",
    "evaluate_trajectories": "slam.evaluation.trajectory", "ate": "slam.evaluation.trajectory",
    "simulate": "slam.simulation",
}
__all__ = sorted(_API) + ["__version__"]


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module 'slam' has no attribute {name!r}")
    return getattr(importlib.import_module(_API[name]), name)
