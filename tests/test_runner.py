"""The runner keeps what it computed when a run is interrupted."""
import numpy as np
import pytest

from slam.config import load_config
from slam.datasets import get_dataset
from slam.runner import run_sequence
from slam.simulation import SimParams, simulate


class _Interrupting:
    """A dataset that raises KeyboardInterrupt (Ctrl-C) when scan `at` is read."""

    def __init__(self, inner, at: int):
        self._inner, self._at = inner, at
        self.name, self.gt_poses = inner.name, inner.gt_poses

    def __len__(self):
        return len(self._inner)

    def __getitem__(self, i):
        if i == self._at:
            raise KeyboardInterrupt
        return self._inner[i]

    def stamps(self):
        return self._inner.stamps()

    def to_gt_frame(self, poses):
        return self._inner.to_gt_frame(poses)


def test_interrupted_run_keeps_its_results(tmp_path):
    simulate(tmp_path / "w", seed=4, params=SimParams(num_scans=25, num_beams=16, azimuth_steps=400))
    dataset = _Interrupting(get_dataset("kitti", tmp_path / "w", sequence="00"), at=20)
    out = tmp_path / "res"
    with pytest.raises(KeyboardInterrupt):
        # raw sweeps, said: no scan-based deskew check reads scans before the interruption
        run_sequence(dataset, load_config(None, data={"azimuth_timestamps": "always"}), out, progress=False)
    assert np.loadtxt(out / "odometry_kitti.txt").shape == (20, 12)
    assert np.loadtxt(out / "poses_kitti.txt").shape == (20, 12)
    assert np.loadtxt(out / "poses_tum.txt").shape == (20, 8)
    assert (out / "loops.csv").read_text().startswith("query,match,distance")
    assert (out / "graph.g2o").is_file() and (out / "config.yaml").is_file()
