"""The odometry (`odometry.kind`: KISS-ICP or its VGICP variant) in its own process, a few scans
ahead of the back-end.

KISS-ICP's and small_gicp's Python bindings hold the GIL (two threads running KISS-ICP take twice
the time of one), so the back-end (local maps, descriptors, ICP verification, iSAM2) can only run
beside the odometry in another process. The worker registers scans in the order they are
submitted and hands results back in that order: the poses are those of the same odometry in
this process fed the same scans (up to the round-off of parallel sums, ~1e-13 m). Scans travel
through shared memory (`slam.odometry.transport`): the worker deskews each in place, and leaves the
local map's subset to the back-end unless the back-end is behind (on two cores the worker is the
slower of the two outside revisits, see `BackgroundOdometry.submit`).

`InlineOdometry` is the same interface without a process (the library default, and the
fallback when the worker cannot start).
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import queue
import subprocess
import sys
import threading
import time
import traceback
from collections import deque

import numpy as np

from slam.config import DataConfig, OdometryConfig
from slam.errors import SlamError
from slam.odometry.kinds import OdometryResult, make_odometry
from slam.odometry.transport import AttachedSlots, SharedSlots

logger = logging.getLogger(__name__)

_POLL_S = 0.5  # how often a waiting back-end checks that the worker is still alive
_BEHIND = 2  # results waiting unread that make the back-end the slower side (see submit)


def _register(model, points: np.ndarray, timestamps: np.ndarray | None,
              reduction: tuple[float, float] | None) -> OdometryResult:
    """model.register, then only the deskewed points an accumulated local map keeps when
    `reduction` = (max_range, voxel_size) is given (`local_map.scan_subset`)."""
    out = model.register(points, timestamps)
    if reduction is None:
        return out
    from slam.local_maps.builders import scan_subset

    kept = scan_subset(out.points, *reduction)
    return OdometryResult(out.T_world_scan, out.points[kept], out.sigma, kept, out.covariance)


class InlineOdometry:
    """`submit` registers at once; `result` returns the results in submission order with the
    seconds each registration took. reduction: see `_register`."""

    def __init__(self, data: DataConfig, odometry: OdometryConfig, reduction: tuple[float, float] | None = None):
        self._odometry = make_odometry(data, odometry)
        self._reduction = reduction
        self._done: deque[tuple[OdometryResult, float]] = deque()

    def submit(self, points: np.ndarray, timestamps: np.ndarray | None) -> None:
        start = time.perf_counter()
        out = _register(self._odometry, points, timestamps, self._reduction)
        self._done.append((out, time.perf_counter() - start))

    def result(self) -> tuple[OdometryResult, float]:
        return self._done.popleft()

    @property
    def in_flight(self) -> int:
        return len(self._done)

    def prime(self, scans: list[tuple[np.ndarray, np.ndarray]]) -> None:
        self._odometry.prime(scans)

    def close(self) -> None:
        pass


def _serve(conn, data: dict, odometry: dict, reduction: list | None = None) -> None:
    """The worker's loop: ("shared", slot message: see `scan_transport`, subset wanted) ->
    ("deskewed", T, sigma, kept, seconds, covariance), the points left in the slot; ("scan", points, times),
    pickled -> ("ok", T, points, sigma, kept, seconds, covariance); ("prime", scans) -> nothing; None -> exit. An
    exception is sent back as ("error", text)."""
    slots = AttachedSlots()
    try:
        model = make_odometry(DataConfig(**data), OdometryConfig(**odometry))
        reduction = None if reduction is None else tuple(reduction)
        while (msg := conn.recv()) is not None:
            if msg[0] == "prime":
                model.prime(msg[1])
            else:
                conn.send(_answer(model, msg, slots, reduction))
    except EOFError:  # the parent went away
        return
    except BaseException:  # noqa: BLE001 - everything goes back to the parent, which raises it
        conn.send(("error", traceback.format_exc()))
    finally:
        slots.close()


def _answer(model, msg: tuple, slots: AttachedSlots, reduction: tuple[float, float] | None) -> tuple:
    """Register one scan message. A scan in a shared slot gets its deskewed sweep written back
    in place, and the answer ("deskewed", T, sigma, kept, seconds, covariance) carries no points: the
    back-end reads them from the slot. It takes the local map's subset itself (kept None),
    unless the message asks the worker to (the back-end is behind: see
    `BackgroundOdometry.submit`). Views of the slot live only in this call: the slot may be
    refilled (or unmapped) once the answer is sent."""
    if msg[0] == "shared":
        points, *times = slots.arrays(msg[1])
        start = time.perf_counter()
        out = model.register(points, times[0] if times else None)
        if out.points.shape == points.shape:
            if out.points is not points:
                points[...] = out.points
            kept = None
            if msg[2] and reduction is not None:  # the back-end is behind: the subset is ours to take
                from slam.local_maps.builders import scan_subset

                kept = scan_subset(points, *reduction)
            return "deskewed", out.T_world_scan, out.sigma, kept, time.perf_counter() - start, out.covariance
        return "ok", out.T_world_scan, out.points, out.sigma, None, time.perf_counter() - start, out.covariance
    _, points, times = msg
    start = time.perf_counter()
    out = _register(model, points, times, reduction)
    return "ok", out.T_world_scan, out.points, out.sigma, out.kept, time.perf_counter() - start, out.covariance


class BackgroundOdometry:
    """The odometry in a child process (`python -m slam.odometry.worker`, so the caller's script is
    never re-imported, guarded or not). `submit` does not wait (a thread sends the scans),
    `result` waits for the oldest; the caller bounds how many are in flight (each holds its
    scan twice, as sent and as deskewed)."""

    def __init__(self, data: DataConfig, odometry: OdometryConfig, reduction: tuple[float, float] | None = None):
        self._conn, theirs = mp.Pipe()
        args = json.dumps({"data": data.model_dump(), "odometry": odometry.model_dump(), "reduction": reduction})
        try:
            self._process = subprocess.Popen([sys.executable, "-m", "slam.odometry.worker", str(theirs.fileno()), args],
                                             pass_fds=[theirs.fileno()])
        finally:
            theirs.close()
        # one thread sends scans, one takes replies as soon as they come: the worker never waits
        # for the back-end to read (a reply of a few MB does not fit in the pipe)
        self._slots = SharedSlots()  # the scans in flight, read by the worker in place
        self._outbox: queue.Queue = queue.Queue()
        self._inbox: queue.Queue = queue.Queue()
        for loop, name in ((self._send_loop, "send"), (self._receive_loop, "receive")):
            threading.Thread(target=loop, name=f"pse-slam-odometry-{name}", daemon=True).start()
        self.in_flight = 0

    def _send_loop(self) -> None:
        while True:
            msg = self._outbox.get()
            try:
                self._conn.send(msg)
            except (OSError, TypeError, ValueError):  # the worker is gone (result() says why) or close() closed the pipe
                return
            if msg is None:
                return

    def _receive_loop(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                self._inbox.put(("gone",))
                return
            self._inbox.put(msg)
            if msg[0] == "error":
                return

    def submit(self, points: np.ndarray, timestamps: np.ndarray | None) -> None:
        """Copy the scan into a shared-memory slot for the worker (through the pipe, pickled,
        when shared memory has no room: see `scan_transport`).

        Which side takes the local map's subset of it (`reduction`) follows which side is
        behind: the worker when results are waiting here unread (the back-end is the slower,
        in a revisit's ICP), else the back-end (the worker is the slower, everywhere else)."""
        points = np.asarray(points, dtype=np.float64)  # the slot takes the deskewed sweep back
        shared = self._slots.put([points] if timestamps is None else [points, timestamps])
        behind = self._inbox.qsize() >= _BEHIND
        self._outbox.put(("scan", points, timestamps) if shared is None else ("shared", shared, behind))
        self.in_flight += 1

    def result(self) -> tuple[OdometryResult, float]:
        if self.in_flight == 0:
            raise RuntimeError("no scan submitted")
        while True:
            try:
                msg = self._inbox.get(timeout=_POLL_S)
                break
            except queue.Empty:
                if self._process.poll() is not None and self._inbox.empty():
                    raise SlamError(f"the odometry worker died (exit code {self._process.returncode})") from None
        if msg[0] == "gone":
            raise SlamError(f"the odometry worker died (exit code {self._process.wait()})")
        if msg[0] == "error":
            self.close()
            raise SlamError(f"the odometry worker failed:\n{msg[1]}")
        self.in_flight -= 1
        if msg[0] == "deskewed":  # the sweep is back in its slot, deskewed
            _, T, sigma, kept, seconds, covariance = msg
            sweep = self._slots.oldest()[0]
            points = sweep.copy() if kept is None else sweep[kept]
        else:
            _, T, points, sigma, kept, seconds, covariance = msg
        self._slots.release_oldest()
        return OdometryResult(T, points, sigma, kept, covariance), seconds

    def prime(self, scans: list[tuple[np.ndarray, np.ndarray]]) -> None:
        self._outbox.put(("prime", scans))

    def close(self) -> None:
        """Stop the worker: at once if scans are still in flight (an interrupted run), else
        after its last reply."""
        if self._conn.closed:
            return
        if self._process.poll() is None and self.in_flight:
            self._process.kill()
            self._process.wait()
        if self._process.poll() is None:
            self._outbox.put(None)
            try:
                self._process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        self._conn.close()
        self._slots.close()


def get_odometry_worker(data: DataConfig, odometry: OdometryConfig, background: bool,
                        reduction: tuple[float, float] | None = None):
    """BackgroundOdometry when `background` (falls back to InlineOdometry, with a warning, if
    the process cannot start), else InlineOdometry. reduction: see `_register`."""
    if background:
        try:
            return BackgroundOdometry(data, odometry, reduction)
        except OSError as e:
            logger.warning("odometry worker process not started (%s): the odometry runs in this process", e)
    return InlineOdometry(data, odometry, reduction)


if __name__ == "__main__":  # the worker process: fd of its end of the pipe, configs as JSON
    import signal
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops this worker
    _config = json.loads(sys.argv[2])
    _serve(Connection(int(sys.argv[1])), _config["data"], _config["odometry"], _config.get("reduction"))
