"""Shared fixtures: the real KITTI 00 frames laid out as a KITTI sequence (skipped when absent)."""
from pathlib import Path

import pytest

from slam.bench.real_data import REAL_DATA as REAL
KITTI00_FRAMES = (0, 1, 2, 3, 4, 5, 15)


@pytest.fixture
def real_kitti00(tmp_path: Path) -> Path:
    """A tmp KITTI root whose sequence 00 links the seven real scans, with calib.txt and poses."""
    frames = REAL / "kitti00_frames" / "velodyne"
    calib = REAL / "kitti_poses" / "calib_Tr_velo_to_cam.txt"
    if not frames.is_dir() or not calib.is_file():
        pytest.skip(f"real KITTI 00 data absent ({REAL}; set PSE_SLAM_REAL_DATA)")
    seq = tmp_path / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for scan in sorted(frames.glob("*.bin")):
        (seq / "velodyne" / scan.name).symlink_to(scan)
    tr_line = next(line for line in calib.read_text().splitlines() if line.startswith("00 "))
    (seq / "calib.txt").write_text("Tr: " + tr_line[3:] + "\n")
    gt_lines = (REAL / "kitti_poses" / "00.txt").read_text().splitlines()
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "00.txt").write_text("\n".join(gt_lines[i] for i in KITTI00_FRAMES) + "\n")
    return tmp_path
