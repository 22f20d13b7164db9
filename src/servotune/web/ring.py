"""The loop -> web channel: a bounded, drop-oldest ring of tick rows in shared memory.

The loop writes one row per tick (:class:`Publisher`, an engine observer); the web
process reads whatever is new at its own pace (:class:`RingReader`). Nothing in the loop
waits: a write is a few stores into a NumPy row and one counter store, no lock, no system
call, no pickling. When the reader falls behind by more than the ring's capacity the oldest
rows are simply overwritten and the reader counts them as lost. A reader that dies or is
slow cannot hold the writer up, because the writer never looks at it.

Ordering: the writer stores the row, then the counter; the reader loads the counter, then
the rows below it, then the counter again, and drops the rows that may have been
overwritten while it copied (x86 and ARM64 keep this store order for aligned 8-byte NumPy
stores made from one thread, which is all this needs).
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np

__all__ = ["COLUMNS", "MODE_CODES", "SampleRing", "RingReader", "Publisher"]

#: the row layout; ``vel`` is the first extra measured channel (nan when there is none),
#: ``wall`` the wall-clock time the row was written (s since the epoch, for latency figures)
COLUMNS = ("k", "t", "r", "y", "u", "v", "lateness", "vel", "mode", "held", "wall")
_K, _T, _R, _Y, _U, _V, _LATE, _VEL, _MODE, _HELD, _WALL = range(len(COLUMNS))

#: mode strings of TickSample.mode as numbers in the ring
MODE_CODES = {"run": 0, "hold": 1, "profile": 2, "estop": 3, "fault": 4, "safe": 5}
MODE_NAMES = {v: k for k, v in MODE_CODES.items()}

_HEADER = 8  # int64 words before the rows: [0] rows written so far


@dataclass(frozen=True)
class RingInfo:
    """What a reader needs to attach: the shared-memory name and the ring's shape."""

    name: str
    capacity: int
    ncols: int


class SampleRing:
    """Owner side of the shared-memory ring (created by the loop process, unlinked by it).

    Parameters
    ----------
    capacity : int
        Rows kept; at 1 kHz the default 65536 is a minute of samples, far more than the
        web side ever lags behind.
    """

    def __init__(self, capacity: int = 65536) -> None:
        if not isinstance(capacity, int) or capacity < 16:
            raise ValueError(f"capacity: expected an integer >= 16, got {capacity!r}")
        ncols = len(COLUMNS)
        size = 8 * (_HEADER + capacity * ncols)
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self.capacity = capacity
        self.header = np.ndarray((_HEADER,), dtype=np.int64, buffer=self._shm.buf)
        self.rows = np.ndarray((capacity, ncols), dtype=np.float64, buffer=self._shm.buf,
                               offset=8 * _HEADER)
        self.header[:] = 0
        self.rows[:] = math.nan  # touch every page now: the loop allocates nothing later
        self.written = 0
        self._buf = self._shm.buf
        self._row0 = 8 * _HEADER
        self._row_bytes = 8 * ncols
        self._pack_row = struct.Struct(f"={ncols}d").pack_into
        self._pack_count = struct.Struct("=q").pack_into

    @property
    def info(self) -> RingInfo:
        return RingInfo(self._shm.name, self.capacity, len(COLUMNS))

    def write(self, row: tuple[float, ...]) -> None:
        """Store one row (in :data:`COLUMNS` order) and publish it."""
        n = self.written
        # struct stores into the shared buffer: about a fifth cheaper than NumPy's
        # item assignment of a tuple, and this runs every tick
        self._pack_row(self._buf, self._row0 + (n % self.capacity) * self._row_bytes, *row)
        n += 1
        self.written = n
        self._pack_count(self._buf, 0, n)

    def close(self) -> None:
        """Release and remove the shared memory (owner only; readers keep their mapping)."""
        self.header = self.rows = self._buf = None  # drop the views before closing
        try:
            self._shm.close()
        finally:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass


class RingReader:
    """Reader side: attach by name and take the rows written since the last call."""

    def __init__(self, info: RingInfo) -> None:
        self._shm = shared_memory.SharedMemory(name=info.name)
        self.capacity = info.capacity
        self.header = np.ndarray((_HEADER,), dtype=np.int64, buffer=self._shm.buf)
        self.rows = np.ndarray((info.capacity, info.ncols), dtype=np.float64,
                               buffer=self._shm.buf, offset=8 * _HEADER)
        self.next = int(self.header[0])  # start with what comes next, not the history
        self.lost = 0

    def take(self) -> np.ndarray:
        """Rows written since the last call (a copy, oldest first); counts overwritten ones."""
        n = int(self.header[0])
        start = self.next
        if n - start > self.capacity:
            self.lost += n - self.capacity - start
            start = n - self.capacity
        if n <= start:
            return self.rows[:0].copy()
        idx = np.arange(start, n) % self.capacity
        out = self.rows[idx]
        n2 = int(self.header[0])
        # rows the writer may have overwritten while we copied: drop them
        unsafe = n2 - self.capacity - start
        if unsafe > 0:
            self.lost += unsafe
            out = out[unsafe:]
        self.next = n
        return out

    def close(self) -> None:
        self.header = self.rows = None
        self._shm.close()


class Publisher:
    """Engine observer that writes every tick into a :class:`SampleRing`; never blocks.

    Parameters
    ----------
    ring : SampleRing
    velocity : callable, optional
        ``velocity() -> float`` for the ``vel`` column of ticks without a measured second
        channel (default nan).
    """

    def __init__(self, ring: SampleRing, velocity: Any = None) -> None:
        self.ring = ring
        # the velocity channel when the rig has no second sensor: e.g. a cascade's own
        # derived velocity (a cheap attribute read, no computation in the tick)
        self.velocity = velocity or (lambda: math.nan)
        self._wall = time.time
        self._codes = MODE_CODES
        self.started = False
        self.info: Any = None
        self.end: Any = None

    def on_start(self, info: Any) -> None:
        self.info = info
        self.end = None
        self.started = True

    def on_tick(self, s: Any) -> None:
        # SampleRing.write inlined (same module): the row goes straight into the struct
        # store, without a tuple and a call in between (2.7 -> 1.9 us a tick)
        k, t, r, y, u, v, _d, late, _tr, _tu, _tw, held, safe, mode, extra = s
        ring = self.ring
        n = ring.written
        ring._pack_row(ring._buf, ring._row0 + (n % ring.capacity) * ring._row_bytes,
                       k, t, r, y, u, v, late, extra[0] if extra else self.velocity(),
                       5 if safe else self._codes.get(mode, 0), 1.0 if held else 0.0,
                       self._wall())
        n += 1
        ring.written = n
        ring._pack_count(ring._buf, 0, n)

    def on_stop(self, end: Any) -> None:
        self.end = end
