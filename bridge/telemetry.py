"""Telemetry out of the loop: a ring of fixed-size records in shared memory, written by
the loop and read by a writer *process* (``bridge.telemetry_writer``), which writes them
as JSON lines or, through ``bridge.viewer``, to a Rerun recording or a live Rerun viewer.

Why not a queue to a side thread: the thread needs the GIL for every record it formats,
and the loop then waits for it, which shows in the loop's tail latency (``meshimp bench
bridge`` with such a thread: docs/benchmarks-log.md, 2026-12-14). Here the loop's share
is a few stores into shared memory; the formatting and the file are another process's.

One producer (the loop), one consumer (the writer): the producer writes a record, then
advances ``head``; the consumer copies records up to ``head``, then advances ``tail``.
Each counter has one writer and is one aligned 8-byte store, which x86-64 and AArch64
make atomic; numpy's stores happen in program order, and x86-64 keeps stores in order
(on a weakly ordered machine a record could be read before it is complete: this is
telemetry, not control). A full ring drops the record, and the loop counts it.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import mmap
import os
from multiprocessing import reduction
from typing import Any

import numpy as np
from numpy.typing import NDArray

from meshimp.bridge.protocol import N_JOINTS
from meshimp.geometry.io import create

# a record: t, seq, q, tau, rho, rho_d (6 wide: 5 coordinates, 6 with roll), wrench,
# then how many task coordinates there are and whether the wrench is valid, then the
# tracking feed-forward's wrench on the tool and whether the law has one
Q, TAU = slice(2, 2 + N_JOINTS), slice(9, 9 + N_JOINTS)
RHO, RHO_D, WRENCH = 16, 22, slice(28, 34)
MAX_TASK = RHO_D - RHO
N_TASK, WRENCH_VALID = 34, 35
TRACKING, TRACKING_VALID = slice(36, 42), 42
WIDTH = 43
POLL_S = 0.002  # the writer's sleep between reads
START_TIMEOUT_S = 60.0  # the longest the service waits for its writer to start
log = logging.getLogger("meshimp.bridge")


class TelemetryError(OSError):
    """The telemetry ring cannot be set up (its memory cannot be had)."""


class TelemetryRing:
    """Shared-memory ring of ``capacity`` records; ``put`` (the loop) never blocks.

    The memory is a memfd: it has no name in any file system, so it goes with the last
    process that maps it, however that one ends (a file in /dev/shm outlived every
    killed service). Pickled for a spawned process (the writer), the ring hands over a
    copy of its descriptor, and the child maps the same memory.

    Raises:
        TelemetryError: the memory for ``capacity`` records cannot be allocated.
    """

    def __init__(self, capacity: int, fd: int | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"telemetry capacity must be >= 1, got {capacity}")
        size = 8 * (2 + capacity * WIDTH)
        if fd is None:
            fd = os.memfd_create("meshimp-telemetry", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
            try:  # allocated now: unbacked, the loop's first write past the memory SIGBUSes
                os.posix_fallocate(fd, 0, size)  # (zeros: head = tail = 0)
            except OSError as exc:
                os.close(fd)
                why = str(exc.strerror)
                if exc.errno == errno.EFBIG:
                    why += ": this process's file-size limit, ulimit -f"
                raise TelemetryError(
                    f"telemetry_queue {capacity}: its ring needs {size / 1e6:.3g} MB of "
                    f"shared memory, which cannot be had ({why}); a smaller "
                    "telemetry_queue"
                ) from None
            # its size for good: shrunk (through /proc/<pid>/fd, by this user) the
            # memory past the end would SIGBUS the loop at its next record
            fcntl.fcntl(fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW)
        self._fd, self.capacity = fd, capacity
        self._map = mmap.mmap(fd, size)
        self._counters: NDArray[np.int64] = np.ndarray((2,), np.int64, self._map)  # head, tail
        self._rows: NDArray[np.float64] = np.ndarray(
            (capacity, WIDTH), np.float64, self._map, offset=16
        )

    def __reduce__(self) -> tuple[Any, ...]:
        return _attach, (reduction.DupFd(self._fd), self.capacity)

    def put(
        self,
        t: float,
        seq: int,
        q: NDArray[np.float64],
        tau: NDArray[np.float64],
        rho: NDArray[np.float64],
        rho_d: NDArray[np.float64],
        wrench: NDArray[np.float64] | None,
        tracking: NDArray[np.float64] | None = None,
    ) -> bool:
        """Store one record; False (nothing stored) when the ring is full. ``wrench``:
        the F/T reading (6,), None if not valid; ``tracking``: the tracking
        feed-forward's wrench on the tool (6,, N and Nm, base frame; zeros while the
        set-point rests), None for a law without one."""
        n = len(rho)
        if n > MAX_TASK:  # (it would run into rho_d's columns)
            raise ValueError(f"telemetry: {n} task coordinates; a record holds {MAX_TASK}")
        head = int(self._counters[0])
        if head - int(self._counters[1]) >= self.capacity:
            return False
        row = self._rows[head % self.capacity]
        row[0], row[1] = t, seq
        row[Q], row[TAU] = q, tau
        row[RHO : RHO + n], row[RHO_D : RHO_D + n] = rho, rho_d
        if wrench is not None:
            row[WRENCH] = wrench
        if tracking is not None:
            row[TRACKING] = tracking
        row[N_TASK], row[WRENCH_VALID] = n, wrench is not None
        row[TRACKING_VALID] = tracking is not None
        self._counters[0] = head + 1
        return True

    def take(self) -> NDArray[np.float64]:
        """The consumer's side: every record stored since the last ``take``, in order,
        one row each (columns as in this module's header; ``record`` reads one)."""
        head, tail = int(self._counters[0]), int(self._counters[1])
        # (counters written by anyone else than the two ends: at most the ring, once)
        head = min(max(head, tail), tail + self.capacity)
        idx = np.arange(tail, head) % self.capacity
        rows = self._rows[idx].copy()
        self._counters[1] = head
        return rows

    def close(self) -> None:
        if self._map.closed:
            return
        del self._counters, self._rows  # views must go before the map
        self._map.close()
        os.close(self._fd)


def _attach(fd: Any, capacity: int) -> TelemetryRing:
    """A pickled ring in the process it was handed to (``TelemetryRing.__reduce__``)."""
    return TelemetryRing(capacity, fd.detach())


def record(r: NDArray[np.float64]) -> dict[str, Any]:
    """One row of ``take`` as the JSON-lines file has it."""
    n = int(r[N_TASK])
    return {
        "t": float(r[0]),
        "seq": int(r[1]),
        "q": r[Q].tolist(),
        "tau": r[TAU].tolist(),
        "rho": r[RHO : RHO + n].tolist(),
        "rho_d": r[RHO_D : RHO_D + n].tolist(),
        "wrench": r[WRENCH].tolist() if r[WRENCH_VALID] else None,
        "tracking_wrench": r[TRACKING].tolist() if r[TRACKING_VALID] else None,
    }


class JsonLines:
    """The JSON-lines sink: a record a line."""

    def __init__(self, path: str) -> None:
        self._fh = create(path)

    def write(self, rows: NDArray[np.float64]) -> None:
        for r in rows:
            self._fh.write(json.dumps(record(r)) + "\n")

    def close(self) -> None:
        self._fh.close()
