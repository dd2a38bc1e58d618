"""Scans to the odometry worker through shared memory: same arrays, slots reused, pipe fallback."""
import numpy as np
import pytest

import slam.odometry.transport as transport
from slam.config import load_config
from slam.odometry.worker import BackgroundOdometry, InlineOdometry
from slam.odometry.transport import AttachedSlots, SharedSlots


def test_arrays_arrive_as_sent_and_slots_are_reused(monkeypatch):
    # both sides in one process share one resource tracker: attach without untracking the
    # sender's segments (the worker, another process, untracks them from its own tracker)
    monkeypatch.setattr(transport, "_attach", lambda name: transport.shared_memory.SharedMemory(name=name))
    rng = np.random.default_rng(0)
    sender, receiver = SharedSlots(), AttachedSlots()
    try:
        a, t = rng.normal(size=(1000, 3)).astype(np.float32), rng.uniform(size=1000)
        first = sender.put([a, t])
        got_a, got_t = receiver.arrays(first)
        assert got_a.dtype == np.float32 and np.array_equal(got_a, a) and np.array_equal(got_t, t)
        second = sender.put([a[:10]])  # the first slot is still in flight: a second one
        assert second[0] != first[0] and np.array_equal(receiver.arrays(second)[0], a[:10])
        del got_a, got_t
        sender.release_oldest()
        third = sender.put([a[:500]])  # fits the freed first slot: no new segment
        assert third[0] == first[0] and np.array_equal(receiver.arrays(third)[0], a[:500])
        sender.release_oldest()
        sender.release_oldest()
        big = rng.normal(size=(50000, 3))
        fourth = sender.put([big])  # larger than every free slot: the smallest is retired
        assert fourth[2] and fourth[0] not in (first[0], second[0])
        assert np.array_equal(receiver.arrays(fourth)[0], big)
    finally:
        receiver.close()
        sender.close()


def test_without_room_the_scan_goes_through_the_pipe(monkeypatch):
    monkeypatch.setattr(transport, "_room_for", lambda nbytes: False)
    sender = SharedSlots()
    assert sender.put([np.zeros((10, 3))]) is None
    sender.release_oldest()  # the pipe-sent scan still counts as in flight
    sender.close()


@pytest.mark.parametrize("room, behind", [(True, False), (True, True), (False, False)])
def test_the_worker_reads_shared_and_piped_scans_alike(monkeypatch, room, behind):
    """behind: the back-end has results waiting unread, so the worker takes the subset."""
    import slam.odometry.worker as worker

    monkeypatch.setattr(worker, "_BEHIND", 0 if behind else 10**6)
    if not room:
        monkeypatch.setattr(transport, "_room_for", lambda nbytes: False)
    cfg = load_config(None)
    rng = np.random.default_rng(3)
    ground = np.c_[rng.uniform(-30, 30, (20000, 2)), np.full(20000, -1.7)]
    walls = np.c_[rng.uniform(-30, 30, 8000), np.full(8000, 12.0), rng.uniform(-1.7, 4, 8000)]
    ends = np.c_[np.full(8000, 25.0), rng.uniform(-12, 12, 8000), rng.uniform(-1.7, 4, 8000)]
    scan = np.vstack([ground, walls, walls * [1, -1, 1], ends, ends * [-1, 1, 1]])  # a closed yard
    times = np.linspace(0.0, 1.0, len(scan))
    inline = InlineOdometry(cfg.data, cfg.odometry)
    background = BackgroundOdometry(cfg.data, cfg.odometry, reduction=(30.0, 0.5))
    try:
        for k in range(4):
            moved = scan - [0.3 * k, 0.0, 0.0]
            inline.submit(moved, times)
            background.submit(moved, times)
        for _ in range(4):
            want, got = inline.result()[0], background.result()[0]
            np.testing.assert_allclose(got.T_world_scan, want.T_world_scan, atol=1e-6)
            if room and not behind:  # the deskewed sweep came back through its slot, whole: the back-end subsets it
                assert got.kept is None
                np.testing.assert_array_equal(got.points, want.points)
            else:  # the worker took the subset (read from the slot, or sent down the pipe)
                assert got.kept is not None and 0 < len(got.kept) < len(scan)
                np.testing.assert_array_equal(got.points, want.points[got.kept])
        assert want.T_world_scan[0, 3] > 0.5  # it registered the motion (0.9 m)
    finally:
        background.close()
