"""Telemetry out of the loop: a ring of fixed-size records in shared memory, written by
the loop and read by a writer *process*, which writes them as JSON lines or, through
``bridge.viewer``, to a Rerun recording or a live Rerun viewer.

Why not a queue to a side thread: the thread needs the GIL for every record it formats,
and the loop then waits for it. Measured with ``bench bridge --busy-poll`` and a writer
thread formatting JSON lines to /dev/null (2026-12-14, docs/benchmarks.md): p99 461-498
us against 198-265 us without it. Here the loop's share is a few stores into shared
memory; the formatting and the file are another process's.

One producer (the loop), one consumer (the writer): the producer writes a record, then
advances ``head``; the consumer copies records up to ``head``, then advances ``tail``.
Each counter has one writer and is one aligned 8-byte store, which x86-64 and AArch64
make atomic; numpy's stores happen in program order, and x86-64 keeps stores in order
(on a weakly ordered machine a record could be read before it is complete: this is
telemetry, not control). A full ring drops the record, and the loop counts it.
"""

from __future__ import annotations

import json
import logging
import mmap
import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Iterable, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from bridge.protocol import N_JOINTS

if TYPE_CHECKING:
    from bridge.viewer import RerunSink, Scene

# a record: t, seq, q, tau, rho, rho_d (6 wide: 5 coordinates, 6 with roll), wrench,
# then how many task coordinates there are and whether the wrench is valid
Q, TAU = slice(2, 2 + N_JOINTS), slice(9, 9 + N_JOINTS)
RHO, RHO_D, WRENCH = 16, 22, slice(28, 34)
MAX_TASK = RHO_D - RHO
N_TASK, WRENCH_VALID = 34, 35
WIDTH = 36
POLL_S = 0.002  # the writer's sleep between reads
START_TIMEOUT_S = 60.0  # the longest the service waits for its writer to start
log = logging.getLogger("meshimp.bridge")
# shared memory as a file in RAM where there is one (Linux), else the temp directory
_SHM_DIR = "/dev/shm" if os.path.isdir("/dev/shm") else None


class TelemetryRing:
    """Shared-memory ring of ``capacity`` records; ``put`` (the loop) never blocks."""

    def __init__(self, capacity: int, path: str | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"telemetry capacity must be >= 1, got {capacity}")
        size = 8 * (2 + capacity * WIDTH)
        self.owner = path is None
        if path is None:
            fd, path = tempfile.mkstemp(prefix="meshimp-telemetry-", dir=_SHM_DIR)
            os.ftruncate(fd, size)  # zeros: head = tail = 0
        else:
            fd = os.open(path, os.O_RDWR)
        try:
            self._map = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self.path, self.capacity = path, capacity
        self._counters: NDArray[np.int64] = np.ndarray((2,), np.int64, self._map)  # head, tail
        self._rows: NDArray[np.float64] = np.ndarray(
            (capacity, WIDTH), np.float64, self._map, offset=16
        )

    def put(
        self,
        t: float,
        seq: int,
        q: NDArray[np.float64],
        tau: NDArray[np.float64],
        rho: NDArray[np.float64],
        rho_d: NDArray[np.float64],
        wrench: NDArray[np.float64] | None,
    ) -> bool:
        """Store one record; False (nothing stored) when the ring is full."""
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
        row[N_TASK], row[WRENCH_VALID] = n, wrench is not None
        self._counters[0] = head + 1
        return True

    def take(self) -> NDArray[np.float64]:
        """The consumer's side: every record stored since the last ``take``, in order,
        one row each (columns as in this module's header; ``record`` reads one)."""
        head, tail = int(self._counters[0]), int(self._counters[1])
        idx = np.arange(tail, head) % self.capacity
        rows = self._rows[idx].copy()
        self._counters[1] = head
        return rows

    def close(self) -> None:
        del self._counters, self._rows  # views must go before the map
        self._map.close()
        if self.owner:
            os.unlink(self.path)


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
    }


class JsonLines:
    """The JSON-lines sink: a record a line."""

    def __init__(self, path: str) -> None:
        self._fh = open(path, "w")

    def write(self, rows: NDArray[np.float64]) -> None:
        for r in rows:
            self._fh.write(json.dumps(record(r)) + "\n")

    def close(self) -> None:
        self._fh.close()


def open_sink(dest: str, scene: Scene | None) -> JsonLines | RerunSink:
    """Rerun for a ``.rrd`` file or a viewer's address (``bridge.viewer``), else JSON lines."""
    from bridge.viewer import RerunSink, is_rerun

    if not is_rerun(dest):
        return JsonLines(dest)
    if scene is None:
        raise ValueError(f"telemetry {dest}: a Rerun recording needs the scene to draw")
    return RerunSink(dest, scene)


def _write(
    ring_path: str,
    capacity: int,
    dests: list[str],
    scene: Scene | None,
    stop: Any,
    ready: Any,
    parent: int,
) -> None:
    """The writer process: records to every sink until ``stop`` is set, then the rest; if
    the service dies without setting it, the rest and the ring's file too."""
    ring = TelemetryRing(capacity, ring_path)
    orphan = False
    try:
        with ExitStack() as opened:
            sinks = []
            for dest in dests:
                try:
                    sink = open_sink(dest, scene)
                except (OSError, ValueError) as exc:  # one line, not a traceback
                    log.error("telemetry writer: cannot write to %s: %s", dest, exc)
                    raise SystemExit(1) from None
                opened.callback(sink.close)
                sinks.append(sink)
            ready.set()
            while True:
                orphan = os.getppid() != parent
                done = stop.is_set() or orphan  # read before the last take: nothing is left
                rows = ring.take()
                for sink in sinks:
                    sink.write(rows)
                if done:
                    break
                time.sleep(POLL_S)
    finally:
        ring.close()
        if orphan:
            os.unlink(ring_path)


class TelemetryWriter:
    """A ring and the process that empties it into each of ``dests``: JSON-lines files,
    or with ``scene`` Rerun recordings (``.rrd``) and live Rerun viewers (``bridge.viewer``)."""

    def __init__(
        self, dests: Sequence[str | Path], capacity: int, scene: Scene | None = None
    ) -> None:
        self.dests = [str(d) for d in dests]
        self.ring = TelemetryRing(capacity)
        ctx = mp.get_context("spawn")
        self._stop, ready = ctx.Event(), ctx.Event()
        self._proc = ctx.Process(
            target=_write,
            args=(self.ring.path, capacity, self.dests, scene, self._stop, ready, os.getpid()),
            daemon=True,
        )
        self._proc.start()
        # until its sink is open: a Rerun writer takes a second or two to start, in which
        # the ring (1024 records: 0.34 s at 3 kHz) filled and the loop dropped the rest
        deadline = time.monotonic() + START_TIMEOUT_S
        while not ready.wait(0.05) and self._proc.is_alive() and time.monotonic() < deadline:
            pass

    @property
    def pid(self) -> int:
        pid = self._proc.pid
        assert pid is not None  # (started in __init__)
        return pid

    def keep_off(self, cpus: Iterable[int]) -> None:
        """Run the writer on any CPU but these (the loop's), if there is another."""
        pid = self.pid
        rest = os.sched_getaffinity(pid) - set(cpus)
        if rest:
            os.sched_setaffinity(pid, rest)

    def close(self, timeout: float = 10.0) -> None:
        """Let the writer empty the ring and finish the file."""
        self._stop.set()
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        if self._proc.exitcode != 0:  # the loop counted what it could not store
            log.error(
                "telemetry writer ended with exit code %s; incomplete: %s (the service's "
                "telemetry_drops counts the records it could not store)",
                self._proc.exitcode,
                ", ".join(self.dests),
            )
        self.ring.close()
