"""Where the real data lies for the benchmarks that read it: `../shared/data/real` beside the
checkout (its licences forbid copying it into the repo), or $PSE_SLAM_REAL_DATA."""
from __future__ import annotations

import os
from pathlib import Path

REAL_DATA = Path(os.environ.get("PSE_SLAM_REAL_DATA", Path(__file__).resolve().parents[3] / "shared" / "data" / "real"))
KITTI_POSES = REAL_DATA / "kitti_poses"
