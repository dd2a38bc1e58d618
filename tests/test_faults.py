"""Faults and bad input inside a run: each is a named error or a counted, logged skip, and
nothing computed before the fault is lost (disk full, interruption, then --resume)."""
import errno
import json
import logging
import shutil

import numpy as np
import pytest

from slam.config import load_config
from slam.datasets import get_dataset
from slam.errors import OutputError
from slam.runner import run_sequence
from slam.simulation import SimParams, simulate
from verification.verifier import Verifier

TINY = SimParams(num_scans=30, num_beams=16, azimuth_steps=400)
# loops between nearby keyframes, so a 30-scan run verifies some
# The simulator's sweeps are raw (not motion-compensated): said here, so that no scan-based deskew
# check reads scans before the scan a test interrupts at (on these 30 straight scans it would not
# find the distortion, and without deskew the tiny world closes no loop). Fast Histogram: the resume
# test needs loops verified before scan 25, and on these 16-beam raw scans PSE-Match's geometric
# semantics find one loop, later (issue 21).
RAW = {"data": {"azimuth_timestamps": "always"}}
CLOSE_LOOPS = {"loop_closure": {"exclusion_keyframes": 3, "exclusion_seconds": 0.5, "descriptor": "fast-histogram"},
               **RAW}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    simulate(root, seed=3, params=TINY)
    return root


def _copy(world, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(world, data)
    return data


class _Failing:
    """A dataset that raises `error` when scan `at` is read."""

    def __init__(self, inner, at: int, error: BaseException):
        self._inner, self._at, self._error = inner, at, error
        self.name, self.gt_poses, self.azimuth_times = inner.name, inner.gt_poses, inner.azimuth_times

    def __len__(self):
        return len(self._inner)

    def __getitem__(self, i):
        if i == self._at:
            raise self._error
        return self._inner[i]

    def __getattr__(self, name):  # stamps, to_gt_frame, from_gt_frame, stamps_source
        return getattr(self._inner, name)


def test_duplicate_and_backward_timestamps_are_skipped_and_counted(world, tmp_path, caplog):
    data = _copy(world, tmp_path)
    times = data / "sequences" / "00" / "times.txt"
    t = np.loadtxt(times)
    t[5] = t[4]  # duplicate
    t[9] = t[7] - 0.05  # goes back
    np.savetxt(times, t)
    out = tmp_path / "res"
    with caplog.at_level(logging.WARNING):
        run_sequence(get_dataset("kitti", data, sequence="00"), load_config(None), out, progress=False)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["skipped_timestamps"] == 2 and metrics["skipped_scans"] == 2
    assert np.loadtxt(out / "poses_kitti.txt").shape == (30, 12)  # outputs stay aligned with scans
    assert "times.txt: scan 5: timestamp" in caplog.text and "scan 9" in caplog.text


def test_bag_topic_that_stops_half_way_is_reported(tmp_path, caplog):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    from tests.test_datasets import make_cloud

    store = get_typestore(Stores.ROS2_HUMBLE)
    string = store.types["std_msgs/msg/String"]
    rng = np.random.default_rng(0)
    path = tmp_path / "bag"
    with Writer(path, version=9) as writer:
        cloud = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        other = writer.add_connection("/status", "std_msgs/msg/String", typestore=store)
        for i in range(40):
            t = 1_000_000_000 + i * 100_000_000
            if i < 15:  # the LiDAR driver dies after 1.5 s; the bag goes on for 2.5 s more
                pts = rng.normal(size=(50, 3)).astype(np.float32)
                raw = store.serialize_cdr(make_cloud(store, pts, np.arange(50, dtype=np.uint32), 1 + i, False),
                                          "sensor_msgs/msg/PointCloud2")
                writer.write(cloud, t, raw)
            writer.write(other, t, store.serialize_cdr(string(data="x"), "std_msgs/msg/String"))
    with caplog.at_level(logging.WARNING):
        ds = get_dataset("rosbag", path)
    assert len(ds) == 15
    assert ds.ends_early_s == pytest.approx(2.5, abs=0.01)
    assert "topic /points stops 2.5 s before the bag ends" in caplog.text


def test_disk_full_is_a_named_error_and_keeps_what_was_written(world, tmp_path, monkeypatch):
    out = tmp_path / "res"
    import slam.results.writer

    calls = {"n": 0}
    real = slam.results.writer.write_kitti

    def full(path, poses):
        calls["n"] += 1
        if calls["n"] > 2:  # the first flush succeeds, a later one finds the disk full
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, poses)

    monkeypatch.setattr(slam.results.writer, "write_kitti", full)
    config = load_config(None, output={"flush_every_keyframes": 2})
    with pytest.raises(OutputError, match=r"poses_kitti.txt: cannot write results \(disk full\).*--resume"):
        run_sequence(get_dataset("kitti", world, sequence="00"), config, out, progress=False)
    kept = np.loadtxt(out / "poses_kitti.txt")  # the first flush, complete and readable
    assert kept.ndim == 2 and kept.shape[1] == 12 and 0 < len(kept) < 30
    assert len(np.loadtxt(out / "odometry_kitti.txt")) >= len(kept)


def test_interrupted_run_resumes_from_what_it_wrote(world, tmp_path, monkeypatch):
    config = load_config(None, **CLOSE_LOOPS)
    full = run_sequence(get_dataset("kitti", world, sequence="00"), config, tmp_path / "full", progress=False)
    assert full.loops_accepted > 0  # the test needs loops before the interruption
    out = tmp_path / "res"
    dataset = get_dataset("kitti", world, sequence="00")
    with pytest.raises(KeyboardInterrupt):
        run_sequence(_Failing(dataset, 25, KeyboardInterrupt()), config, out, progress=False)
    first_odometry = np.loadtxt(out / "odometry_kitti.txt")
    first_loops = (out / "loops.csv").read_text().splitlines()
    done = len(first_odometry)  # the scans read before the interruption are finished
    assert done == 25 and len(first_loops) > 1
    with open(out / "odometry_kitti.txt", "a") as f:
        f.write("1 0 0 0.5 0 1")  # killed while writing a row

    verified = []
    real_verify = Verifier.verify

    def counting(self, query_map, match_map, guesses, keys=None, **kw):
        verified.append(keys)
        return real_verify(self, query_map, match_map, guesses, keys=keys, **kw)

    monkeypatch.setattr(Verifier, "verify", counting)
    resumed = run_sequence(dataset, config, out, progress=False, resume=True)
    odometry = np.loadtxt(out / "odometry_kitti.txt")
    assert odometry.shape == (30, 12)
    np.testing.assert_array_equal(odometry[:done], first_odometry)  # kept as it was
    # the scans done before are not registered or verified again; the rest continue the odometry
    full_odometry = np.loadtxt(tmp_path / "full" / "odometry_kitti.txt")
    assert np.abs(odometry[done:, 3::4] - full_odometry[done:, 3::4]).max() < 0.3
    loops = (out / "loops.csv").read_text().splitlines()
    pairs = lambda rows: {tuple(r.split(",")[:2]) for r in rows[1:]}
    assert pairs(first_loops) <= pairs(loops)  # the loops found before are kept
    done_loops = len(first_loops) - 1
    assert len(verified) <= len(loops) - 1 - done_loops  # only new candidates went to ICP
    assert resumed.loops_accepted >= full.loops_accepted - 2
    assert np.loadtxt(out / "poses_kitti.txt").shape == (30, 12)
    assert json.loads((out / "metrics.json").read_text())["num_scans"] == 30
    with pytest.raises(Exception, match="complete"):
        run_sequence(dataset, config, out, progress=False, resume=True)


def test_resume_refuses_another_config(world, tmp_path):
    out = tmp_path / "res"
    dataset = get_dataset("kitti", world, sequence="00")
    with pytest.raises(KeyboardInterrupt):
        run_sequence(_Failing(dataset, 5, KeyboardInterrupt()), load_config(None, **RAW), out, progress=False)
    from slam.errors import ConfigError
    with pytest.raises(ConfigError, match="config.yaml: the interrupted run used another config"):
        run_sequence(dataset, load_config(None, **CLOSE_LOOPS), out, progress=False, resume=True)
