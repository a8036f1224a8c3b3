"""The telemetry writer: a ring (``bridge.telemetry``) and the process that empties it
into each sink, JSON lines (``bridge.telemetry``) or Rerun (``bridge.viewer``)."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Iterable, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from meshimp.bridge.telemetry import POLL_S, START_TIMEOUT_S, JsonLines, TelemetryRing
from meshimp.bridge.viewer import RerunSink, Scene, is_rerun
from meshimp.geometry.errors import shown

log = logging.getLogger("meshimp.bridge")


def open_sink(dest: str, scene: Scene | None) -> JsonLines | RerunSink:
    """Rerun for a ``.rrd`` file or a viewer's address (``bridge.viewer``), else JSON lines."""
    from meshimp.bridge.viewer import RerunSink

    if not is_rerun(dest):
        return JsonLines(dest)
    if scene is None:
        raise ValueError(f"telemetry {shown(dest)}: a Rerun recording needs the scene to draw")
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
    # a terminal's Ctrl-C goes to the whole process group: the service stops, then sets
    # ``stop``, and the writer drains rather than die with records in the ring
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    ring = TelemetryRing(capacity, ring_path)
    orphan = False
    try:
        with ExitStack() as opened:
            sinks = []
            for dest in dests:
                try:
                    sink = open_sink(dest, scene)
                except (OSError, ValueError) as exc:  # one line, not a traceback
                    log.error("telemetry writer: cannot write to %s: %s", shown(dest), exc)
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
