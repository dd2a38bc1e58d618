"""Scans handed to the odometry worker through shared memory instead of the pipe.

A scan sent down a `multiprocessing` pipe is pickled (copied twice), written in pipe-sized chunks
and unpickled, costing both processes CPU time that the back-end and the odometry need (figures
in docs/results.md, "Speed and scale"). Copied into a shared-memory slot it costs the sender one
copy, and the worker reads it in place; only the slot's
name and the arrays' layout go down the pipe.

`SharedSlots` (the back-end's side) keeps one slot per scan in flight and reuses a slot once its
scan's result is back (`release_oldest`); `AttachedSlots` (the worker's side) maps slots by name
and gives the arrays as views, valid until the worker answers that scan. The worker may write
into them: it puts the deskewed sweep back in place of the raw one, for the back-end to read
(`oldest`) before it frees the slot.
"""
from __future__ import annotations

import logging
import os
from collections import deque
from multiprocessing import shared_memory

import numpy as np

logger = logging.getLogger(__name__)

_ALIGN = 64  # each array starts on a cache line
_HEADROOM = 1.25  # a new slot is this much larger than the scan it is made for (scans vary in size)
_SHM_DIR = "/dev/shm"


def _layout(arrays: list[np.ndarray]) -> tuple[list[int], int]:
    offsets, size = [], 0
    for a in arrays:
        offsets.append(size)
        size += -(-a.nbytes // _ALIGN) * _ALIGN
    return offsets, max(size, 1)


def _room_for(nbytes: int) -> bool:
    """Whether the shared-memory filesystem can take a new slot of `nbytes` and keep half its free
    space (a tmpfs that fills up kills the writer with SIGBUS, so never come close: containers
    often give /dev/shm 64 MB)."""
    try:
        st = os.statvfs(_SHM_DIR)
    except OSError:
        return os.name == "nt"  # Windows keeps shared memory in the paging file, no tmpfs to fill
    return nbytes <= st.f_bavail * st.f_frsize // 2


class SharedSlots:
    """The sender's slots. `put` copies arrays into a free slot (a new one if none is large enough)
    and returns the message that describes them, or None when shared memory cannot take them
    (send them pickled instead); `release_oldest` frees the slot of the oldest scan in flight."""

    def __init__(self) -> None:
        self._free: list[shared_memory.SharedMemory] = []
        # per scan in flight: its slot and array layout (None, None: it went through the pipe)
        self._busy: deque[tuple[shared_memory.SharedMemory | None, list | None]] = deque()
        self._retired: list[str] = []  # unlinked here; the worker is told to unmap them with the next scan

    def put(self, arrays: list[np.ndarray]) -> tuple | None:
        arrays = [np.ascontiguousarray(a) for a in arrays]
        offsets, size = _layout(arrays)
        slot = next((s for s in self._free if s.size >= size), None)
        if slot is None:
            slot = self._new(int(size * _HEADROOM))
            if slot is None:
                self._busy.append((None, None))
                return None
        else:
            self._free.remove(slot)
        specs = []
        for a, offset in zip(arrays, offsets):
            np.ndarray(a.shape, a.dtype, buffer=slot.buf, offset=offset)[...] = a
            specs.append((offset, a.shape, a.dtype.str))
        self._busy.append((slot, specs))
        retired, self._retired = self._retired, []
        return slot.name, specs, retired

    def oldest(self) -> list[np.ndarray]:
        """Views of the arrays of the oldest scan in flight (the worker may have written into
        them), valid until `release_oldest`; [] if it went through the pipe."""
        slot, specs = self._busy[0]
        return [] if slot is None else _views(slot.buf, specs)

    def _new(self, size: int) -> shared_memory.SharedMemory | None:
        if self._free:  # every free slot is too small: replace the smallest
            small = min(self._free, key=lambda s: s.size)
            self._free.remove(small)
            self._retired.append(small.name)
            self._drop(small)
        if not _room_for(size):
            logger.debug("shared memory too small for a %d-byte scan: sent through the pipe", size)
            return None
        try:
            return shared_memory.SharedMemory(create=True, size=size)
        except OSError as e:
            logger.debug("no shared memory for a scan (%s): sent through the pipe", e)
            return None

    def release_oldest(self) -> None:
        """The oldest scan's result is back: the worker is done with its slot."""
        slot, _ = self._busy.popleft()
        if slot is not None:
            self._free.append(slot)

    def close(self) -> None:
        for slot in [*self._free, *(s for s, _ in self._busy if s is not None)]:
            self._drop(slot)
        self._free, self._busy = [], deque()

    @staticmethod
    def _drop(slot: shared_memory.SharedMemory) -> None:
        slot.close()
        try:
            slot.unlink()
        except FileNotFoundError:
            pass


def _views(buf, specs: list) -> list[np.ndarray]:
    return [np.ndarray(tuple(shape), np.dtype(dtype), buffer=buf, offset=offset) for offset, shape, dtype in specs]


def _attach(name: str) -> shared_memory.SharedMemory:
    """Map the sender's slot without making it ours: before Python 3.13 attaching registers the
    segment with this process's resource tracker, which would unlink it (and warn) when the
    worker exits, though the sender owns it."""
    try:
        return shared_memory.SharedMemory(name=name, track=False)
    except TypeError:  # Python < 3.13
        from multiprocessing import resource_tracker

        slot = shared_memory.SharedMemory(name=name)
        resource_tracker.unregister(slot._name, "shared_memory")  # noqa: SLF001 - the documented workaround
        return slot


class AttachedSlots:
    """The worker's side: `arrays(message)` gives views of the arrays `SharedSlots.put` described."""

    def __init__(self) -> None:
        self._slots: dict[str, shared_memory.SharedMemory] = {}

    def arrays(self, message: tuple) -> list[np.ndarray]:
        name, specs, retired = message
        for old in retired:
            slot = self._slots.pop(old, None)
            if slot is not None:
                self._close(slot)
        if name not in self._slots:
            self._slots[name] = _attach(name)
        return _views(self._slots[name].buf, specs)

    def close(self) -> None:
        for slot in self._slots.values():
            self._close(slot)
        self._slots = {}

    @staticmethod
    def _close(slot: shared_memory.SharedMemory) -> None:
        try:
            slot.close()
        except BufferError:  # a view is still alive somewhere: the mapping goes with the process
            pass
