"""The service config the two-process tests (``meshimp run`` + ``meshimp sim`` over UDP
on loopback) start from: tests/test_hil.py, tests/test_redteam_s17_bus.py; and the
waits that let a lockstep pair ride out a process the machine does not run for a
while (``ride_out_stalls``)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import pytest
import yaml

from meshimp.bridge.buslock import ENV as LOCK_ENV
from meshimp.bridge.buslock import BusLockError, hold_bus
from meshimp.bridge.transport import BusConfig
from meshimp.bridge.udp import write_key

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A UDP port on loopback nobody holds now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def private_locks(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """A lock directory of this test's own (``$MESHIMP_LOCK_DIR``): the machine's
    /run/lock holds other helpers' and services' locks."""
    path = tmp_path / "locks"
    path.mkdir(mode=0o755)
    monkeypatch.setenv(LOCK_ENV, str(path))
    return path


@contextlib.contextmanager
def shared_locks(monkeypatch: pytest.MonkeyPatch, prefix: str) -> Iterator[Path]:
    """A lock directory as Debian's /run/lock (1777, root's: every user may write it,
    sticky), ``$MESHIMP_LOCK_DIR``, outside root's tmp_path (which other users cannot
    enter); removed with what was left in it."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    path.chmod(0o1777)
    monkeypatch.setenv(LOCK_ENV, str(path))
    try:
        yield path
    finally:
        for leftover in path.iterdir():
            leftover.unlink()
        path.rmdir()


def hold_and_report(pipe: Connection, umask: int = 0o022) -> None:
    """In a child, as a service: ``hold_bus`` can0's controller lock, report ("held",
    path) or ("refused", why) on ``pipe``, then hold it until told, and end without a
    release, as if killed."""
    os.umask(umask)
    try:
        held = hold_bus(BusConfig(transport="socketcan", channel="can0"), "controller")
    except BusLockError as exc:
        pipe.send(("refused", str(exc)))
        return
    pipe.send(("held", str(held.path)))
    pipe.recv()
    os._exit(0)


def hil_config(
    tmp_path: Path, bus: dict[str, Any] | None = None, name: str = "hil.yaml", force: float = 3.0
) -> Path:
    """A config file in ``tmp_path``: hands-on at ``force`` on the bundled phantom, 3 kHz
    lockstep over UDP on two free loopback ports with a fresh key (or ``bus``)."""
    key = tmp_path / "udp.key"
    if not key.exists():
        write_key(key)
    cfg = {
        "robot": {"model": str(ROOT / "config/robots/miro.xml")},
        "surface": {"mesh": str(ROOT / "config/phantoms/torso.obj"), "position": [0.55, 0.0, 0.0]},
        "control": {
            "rate_hz": 3000,
            "stiffness": [0, 0, 1000, 50, 50],
            "initial_mode": "hands_on",
            "modes": {"hands_on": {"force_n": force, "k_object": 3000}},
        },
        "bus": bus
        or {
            "transport": "udp",
            "local": ["127.0.0.1", free_port()],
            "peer": ["127.0.0.1", free_port()],
            "key_file": str(key),
        },
        # lockstep runs slower than real time: wait up to 100 ms per cycle before a miss
        "watchdog": {"missed_cycles": 3, "wait_factor": 300, "overrun_budget": 0.01},
        "emulator": {"timing": "lockstep", "wait_s": 0.05, "t_wd": 0.003, "k_object": 3000},
    }
    path = tmp_path / name
    path.write_text(yaml.safe_dump(cfg))
    return path


# Either process of a lockstep pair may go unscheduled for a second on a loaded 2-core
# machine. The limits as deployed FAULT on that, as a real arm must; a test that is not
# about timing or the watchdogs rides it out with these waits (missed_cycles stays 3):
# - a stopped arm: the service waits a second for each state before a miss, a silence
#   of 3 s before the FAULT;
# - a stopped service: the arm waits half a second for each answer, so the service
#   finds a state per half second queued, the stale ones misses (and its own windows
#   count the stop by its clock, a second each): stopped up to 1.5 s it goes on. The
#   drives' watchdog counts arm time, three cycles, inside t_wd.
# A state the arm does not get answered costs it the whole wait: a sim must not run on
# after its service (``stop``), nor a test inject much corruption.
RIDE_OUT_S = {"service": 1.0, "arm": 0.5}


def ride_out_stalls(config: Path) -> Path:
    """The lockstep config file ``config`` with ``RIDE_OUT_S``'s waits (rewritten in
    place; returned)."""
    cfg = yaml.safe_load(config.read_text())
    config.write_text(yaml.safe_dump(riding_out_stalls(cfg)))
    return config


def riding_out_stalls(cfg: dict[str, Any]) -> dict[str, Any]:
    """A lockstep service config (as a dict) with ``RIDE_OUT_S``'s waits, the rest as
    it was."""
    assert cfg["emulator"]["timing"] == "lockstep", "realtime: the waits are the arm's period"
    periods = RIDE_OUT_S["service"] * float(cfg["control"]["rate_hz"])
    return {
        **cfg,
        "watchdog": {**cfg.get("watchdog", {}), "wait_factor": min(periods, 10_000.0)},
        "emulator": {**cfg["emulator"], "wait_s": RIDE_OUT_S["arm"]},
    }


def demo_rides_out_stalls(monkeypatch: pytest.MonkeyPatch) -> None:
    """``meshimp.demo``'s pair (``demo.run``, in this process) on ``RIDE_OUT_S``'s waits:
    its config as ``loopback_config`` writes it, then ``ride_out_stalls``. (The demo
    stops its sim itself once the service is done.)"""
    from meshimp import demo

    written = demo.loopback_config

    def patient(tmp: Path, source: Path = demo.DEMO_CONFIG) -> Path:
        return ride_out_stalls(written(tmp, source))

    monkeypatch.setattr(demo, "loopback_config", patient)


def stop(sim: subprocess.Popen[str], timeout: float = 120.0) -> str:
    """Ends a ``meshimp sim`` that outlived its service (SIGTERM: it writes its truth
    and its summary as at the end of a ``--duration``): its stdout. A lockstep arm
    with nobody answering steps once per wait, so it is stopped, not given a
    duration longer than the service's."""
    sim.send_signal(signal.SIGTERM)
    out, _ = sim.communicate(timeout=timeout)
    return out


def ended(
    run: subprocess.Popen[str], sim: subprocess.Popen[str], timeout: float = 600.0
) -> tuple[str, str, str]:
    """The service's stdout and stderr once it ended (its ``--duration``), then the sim
    stopped (``stop``), its stdout; whatever fails on the way, neither is left running.

    Raises:
        AssertionError: the service did not end within ``timeout`` s (a lower bound),
            with its status and the sim's summary as each wrote it on SIGTERM: a bare
            ``TimeoutExpired`` said nothing of whether the pair crawled, never had a
            session, or waited for an arm that never sent a state."""
    with reaped(run, sim):
        try:
            out, err = run.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"the service did not end within {timeout:g} s; {_said_at_the_end(run, sim)}"
            ) from None
        return out, err, stop(sim)


def _said_at_the_end(run: subprocess.Popen[str], sim: subprocess.Popen[str]) -> str:
    """What the service and the sim write on SIGTERM (status, summary), or why nothing."""
    said = []
    for name, proc in (("service", run), ("sim", sim)):
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGCONT)  # (stopped, it would hold the SIGTERM pending)
            proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=60.0)
        except subprocess.TimeoutExpired:
            said.append(f"{name}: nothing within 60 s of SIGTERM")
            continue
        said.append(f"{name}: {out.strip()[-2000:] or '(no output)'} {err.strip()[-1500:]}")
    return "; ".join(said)


def meshimp(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """``python -m meshimp *args`` from the checkout, its output piped (text), with
    ``env`` added to this process's environment."""
    return subprocess.Popen(
        [sys.executable, "-m", "meshimp", *args],
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=None if env is None else {**os.environ, **env},
    )


@contextlib.contextmanager
def reaped(*procs: subprocess.Popen[str]) -> Iterator[None]:
    """However the block ends, what still runs is killed (a failed wait left a pair
    running for good) and every process reaped."""
    try:
        yield
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=60)
