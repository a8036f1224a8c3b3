"""The telemetry writer: a ring (``bridge.telemetry``) and the process that empties it
into each sink, JSON lines (``bridge.telemetry``) or Rerun (``bridge.viewer``)."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Iterable, Sequence
from contextlib import ExitStack, suppress
from multiprocessing.connection import Connection
from pathlib import Path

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


def _write(ring: TelemetryRing, dests: list[str], scene: Scene | None, service: Connection) -> None:
    """The writer process: records to every sink until the service's end of the link
    closes, then the rest. The kernel closes a dead process's descriptors: the writer
    of a killed service drains and ends too."""
    # a terminal's Ctrl-C goes to the whole process group: the service stops, then closes
    # its end, and the writer drains rather than die with records in the ring
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
            # a pipe, not an Event: setting an Event waits on each of its waiters, and
            # a service killed in its wait never answers; a dead reader is an error here
            with suppress(OSError):
                service.send_bytes(b"ready")
            while True:
                done = service.poll()  # read before the last take: nothing is left
                rows = ring.take()
                for sink in sinks:
                    sink.write(rows)
                if done:
                    break
                time.sleep(POLL_S)
    finally:
        ring.close()


class TelemetryWriter:
    """A ring and the process that empties it into each of ``dests``: JSON-lines files,
    or with ``scene`` Rerun recordings (``.rrd``) and live Rerun viewers (``bridge.viewer``)."""

    def __init__(
        self, dests: Sequence[str | Path], capacity: int, scene: Scene | None = None
    ) -> None:
        self.dests = [str(d) for d in dests]
        self.ring = TelemetryRing(capacity)
        ctx = mp.get_context("spawn")
        self._link, theirs = ctx.Pipe()
        self._proc = ctx.Process(
            target=_write, args=(self.ring, self.dests, scene, theirs), daemon=True
        )
        self._proc.start()
        theirs.close()  # (the writer's alone: its end closes when the writer ends)
        # until its sink is open: a Rerun writer takes a second or two to start, in which
        # the ring (1024 records: 0.34 s at 3 kHz) filled and the loop dropped the rest
        self._link.poll(START_TIMEOUT_S)  # (ready, or ended)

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
        self._link.close()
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
