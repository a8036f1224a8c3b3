"""The telemetry writer: a ring (``bridge.telemetry``) and the process that empties it
into each sink, JSON lines (``bridge.telemetry``) or Rerun (``bridge.viewer``)."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import signal
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import ExitStack, suppress
from multiprocessing import reduction
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from meshimp.bridge.telemetry import POLL_S, START_TIMEOUT_S, JsonLines, TelemetryRing
from meshimp.bridge.viewer import RerunSink, Scene, is_rerun
from meshimp.geometry.errors import shown

log = logging.getLogger("meshimp.bridge")
# s the writer has, once told to stop, to drain and finish its sinks; then the kernel
# ends it (SIGALRM). Within the unit's TimeoutStopSec (5 s), the loop's brake before it
CLOSE_S = 3.0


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
    closes, then the rest, within CLOSE_S. The kernel closes a dead process's
    descriptors: the writer of a killed service drains and ends too. A sink that
    cannot be written is left (one line), the others go on; the exit code says so."""
    # a terminal's Ctrl-C goes to the whole process group: the service stops, then closes
    # its end, and the writer drains rather than die with records in the ring
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    failed: list[str] = []  # sinks that could not be written or finished
    try:
        with ExitStack() as opened:
            sinks = {}
            for dest in dests:
                try:
                    sink = open_sink(dest, scene)
                except (OSError, ValueError) as exc:  # one line, not a traceback
                    log.error("telemetry writer: cannot write to %s: %s", shown(dest), exc)
                    raise SystemExit(1) from None
                opened.callback(_finish, dest, sink, failed)
                sinks[dest] = sink
            # a pipe, not an Event: setting an Event waits on each of its waiters, and
            # a service killed in its wait never answers; a dead reader is an error here
            with suppress(OSError):
                service.send_bytes(b"ready")
            while True:
                done = service.poll()  # read before the last take: nothing is left
                rows = ring.take()
                for dest, sink in list(sinks.items()):
                    if not _attempt("write to", dest, sink.write, rows):
                        del sinks[dest]
                        failed.append(dest)
                if done:
                    # the sinks' close waits on Rerun's flush, which a viewer that
                    # accepts and never answers holds for ever: SIGALRM's default action
                    # ends the process in any wait (no handler could run in native code)
                    signal.setitimer(signal.ITIMER_REAL, CLOSE_S)
                    break
                time.sleep(POLL_S)
    finally:
        ring.close()
    if failed:
        raise SystemExit(1)


def _finish(dest: str, sink: JsonLines | RerunSink, failed: list[str]) -> None:
    if not _attempt("finish", dest, sink.close):
        failed.append(dest)


def _attempt(what: str, dest: str, call: Callable[..., None], *args: Any) -> bool:
    """``call(*args)``; its failure to write (a full disk, a file-size limit: an OSError,
    or Rerun's RuntimeError "File-writer thread shut down prematurely") is one line."""
    try:
        call(*args)
    except (OSError, RuntimeError) as exc:
        log.error("telemetry writer: cannot %s %s: %s", what, shown(dest), exc)
        return False
    return True


class _Handed:
    """An object for the spawned writer, pickled into a memfd and handed over as its
    descriptor. The spawn's arguments go through a pipe (64 KiB), which
    ``Process.start`` writes only as fast as the child reads, its imports first: a
    scene (a patient's mesh) is megabytes, and a child killed meanwhile left the
    service blocked in that write for ever (CPython keeps the child's end open during
    it, gh-118981)."""

    def __init__(self, obj: object) -> None:
        self.fd = os.memfd_create("meshimp-telemetry-scene", os.MFD_CLOEXEC)
        with open(self.fd, "wb", closefd=False) as f:
            pickle.dump(obj, f)

    def __reduce__(self) -> tuple[Any, ...]:
        return _unpickle, (reduction.DupFd(self.fd),)


def _unpickle(fd: Any) -> Any:
    with open(fd.detach(), "rb") as f:
        f.seek(0)  # (the parent's write left the shared offset at the end)
        return pickle.load(f)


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
        handed = None if scene is None else _Handed(scene)
        self._proc = ctx.Process(
            target=_write, args=(self.ring, self.dests, handed, theirs), daemon=True
        )
        self._proc.start()
        theirs.close()  # (the writer's alone: its end closes when the writer ends)
        if handed is not None:
            os.close(handed.fd)
        # until its sink is open: a Rerun writer takes a second or two to start, in which
        # the ring (1024 records: 0.34 s at 3 kHz) filled and the loop dropped the rest
        if not self._link.poll(START_TIMEOUT_S):  # (ready, or ended)
            log.warning(
                "telemetry writer not ready after %g s: the loop drops (and counts) the "
                "records its ring cannot hold until it is",
                START_TIMEOUT_S,
            )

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

    def close(self) -> None:
        """Let the writer empty the ring and finish its sinks, CLOSE_S at most."""
        self._link.close()
        self._proc.join(CLOSE_S + 1.0)  # (its own alarm ends it at CLOSE_S)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        code = self._proc.exitcode
        if code == -signal.SIGALRM:
            log.error(
                "telemetry writer did not finish within %g s (a Rerun viewer that does not "
                "answer?); incomplete: %s",
                CLOSE_S,
                ", ".join(self.dests),
            )
        elif code != 0:  # the loop counted what it could not store
            log.error(
                "telemetry writer ended with exit code %s; incomplete: %s (the service's "
                "telemetry_drops counts the records it could not store)",
                code,
                ", ".join(self.dests),
            )
        self.ring.close()
