"""Single-producer single-consumer rings in shared memory between the control thread and
the writer process: monotonically increasing write and read counters; a full ring drops
the item and counts it (or, lossless, the producer waits).
"""

from __future__ import annotations

from multiprocessing import shared_memory

import numpy as np

from rtcore.records import row_writer

# -- shared-memory rings --------------------------------------------------------------------
_CTL_WORDS = 16         # int64: write count, read count, dropped, closed, ready, epoch (set, value), then
#                         the live view's port, clients, messages sent and dropped (the writer's report)
_W, _R, _DROPPED, _CLOSED, _READY, _EPOCH_SET, _EPOCH, _LIVE_PORT, _LIVE_CLIENTS, _LIVE_SENT, _LIVE_DROPPED = range(11)
_CTL_BYTES = 8 * _CTL_WORDS

FRAME_DTYPE = np.dtype([("after_row", "<i8"), ("stamp_ns", "<i8"), ("id", "<u4"),
                        ("dlc", "u1"), ("flags", "u1"), ("data", "<u8")])
FRAME_RX, FRAME_EXTENDED, FRAME_ERROR, FRAME_REMOTE = 1, 2, 4, 8


class ShmRing:
    """Single-producer / single-consumer ring of fixed-size items in shared memory.

    ``item_shape`` () for structured items, (width,) for float64 rows. The producer writes
    the item, then publishes ``write``; the consumer copies items [read, write) and then
    publishes ``read``. Counters only grow, so ``write - read`` is the fill level. (Store
    order: CPython's stores reach memory in program order on x86-64's TSO.)
    """

    def __init__(self, dtype, capacity: int, item_shape=(), name: str | None = None):
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        self.item_shape = tuple(item_shape)
        item_bytes = self.dtype.itemsize * int(np.prod(self.item_shape, dtype=np.int64))
        size = _CTL_BYTES + self.capacity * item_bytes
        self.owner = name is None
        if self.owner:
            self.shm = shared_memory.SharedMemory(create=True, size=size)
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            _untrack(self.shm)
        self.ctl = self.shm.buf[:_CTL_BYTES].cast("q")
        self.data = np.ndarray((self.capacity, *self.item_shape), self.dtype, self.shm.buf, _CTL_BYTES)
        self._w = self.ctl[_W]
        # Float64 rows go in by struct (rtcore.records.row_writer), structured items by numpy.
        self._write_row = None
        if not self.dtype.names and self.dtype == np.float64 and len(self.item_shape) == 1:
            self._write_row = row_writer(self.item_shape[0])
            self._buf = self.shm.buf
            self._item_bytes = item_bytes

    @property
    def name(self) -> str:
        return self.shm.name

    def spec(self) -> tuple:
        return (self.dtype.descr if self.dtype.names else self.dtype.str, self.capacity, self.item_shape, self.name)

    @classmethod
    def attach(cls, spec: tuple) -> ShmRing:
        dtype, capacity, shape, name = spec
        return cls(np.dtype(dtype if isinstance(dtype, str) else [tuple(d) for d in dtype]), capacity,
                   shape, name=name)

    # producer -------------------------------------------------------------------------
    def try_put(self, item) -> bool:
        """Write one item unless the ring is full (then False; the caller counts the drop)."""
        w = self._w
        if w - self.ctl[_R] >= self.capacity:
            return False
        if self._write_row is not None:
            self._write_row(self._buf, _CTL_BYTES + (w % self.capacity) * self._item_bytes, *item)
        else:
            self.data[w % self.capacity] = item
        self._w = w + 1
        self.ctl[_W] = w + 1
        return True

    def full(self) -> bool:
        return self._w - self.ctl[_R] >= self.capacity

    # consumer -------------------------------------------------------------------------
    def pending(self) -> int:
        return self.ctl[_W] - self.ctl[_R]

    def drain(self, limit: int) -> np.ndarray:
        """Copy out up to ``limit`` items and release their slots."""
        r, w = self.ctl[_R], self.ctl[_W]
        n = min(w - r, limit)
        if n <= 0:
            return self.data[:0].copy()
        i = r % self.capacity
        j = i + n
        if j <= self.capacity:
            out = self.data[i:j].copy()
        else:
            out = np.concatenate([self.data[i:], self.data[: j - self.capacity]])
        self.ctl[_R] = r + n
        return out

    def close(self) -> None:
        self.data = self._buf = self._write_row = None
        if self.ctl is not None:
            self.ctl.release()
            self.ctl = None
        self.shm.close()
        if self.owner:
            self.shm.unlink()


def _untrack(shm: shared_memory.SharedMemory) -> None:
    # Python 3.11 registers an attached segment with the resource tracker as if it owned it,
    # which would unlink it (and warn) when the writer exits; the recorder owns it.
    try:
        from multiprocessing import resource_tracker

        resource_tracker.unregister(shm._name, "shared_memory")
    except (ImportError, KeyError, OSError):
        return




