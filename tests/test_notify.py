"""systemd's notify protocol and watchdog (deploy/meshimp.service: Type=notify,
WatchdogSec): a fake service manager on a real AF_UNIX datagram socket, the real
``meshimp run`` process and the emulator (``meshimp sim``) as the arm."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from meshimp.bridge import ctl
from meshimp.notify import Notifier
from tests.test_hil import ROOT, _meshimp, config  # noqa: F401 - the fixture

WATCHDOG_USEC = 400_000  # pets expected every 100 ms


class Manager:
    """The service manager's end: a datagram socket the service sends to."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + address[1:].encode() if address.startswith("@") else address)
        self.address = address
        self.log: list[tuple[float, str]] = []

    def read(self, until: float) -> None:
        """Collect messages until the monotonic time ``until``."""
        while (left := until - time.monotonic()) > 0:
            if select.select([self.sock], [], [], left)[0]:
                self.log.append((time.monotonic(), self.sock.recv(4096).decode()))

    def wait_for(self, text: str, timeout: float) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if select.select([self.sock], [], [], end - time.monotonic())[0]:
                t, msg = time.monotonic(), self.sock.recv(4096).decode()
                self.log.append((t, msg))
                if text in msg.splitlines():
                    return t
        raise AssertionError(f"no {text!r} in {timeout} s; got {[m for _, m in self.log]}")

    def pets(self, since: float = 0.0) -> list[float]:
        return [t for t, m in self.log if m == "WATCHDOG=1" and t >= since]


# A loop that stops completing cycles while the process lives on: run_cycle blocks for
# good once the file exists (the control socket's thread keeps answering).
_HANG = """
import sys, time
from pathlib import Path
from meshimp.bridge import service
flag = Path(sys.argv[1])
cycle = service.ServiceLoop.run_cycle
def run_cycle(self):
    while flag.exists():
        time.sleep(0.01)
    cycle(self)
service.ServiceLoop.run_cycle = run_cycle
from meshimp.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _service(env: dict[str, str], *argv: str, hang: Path | None = None) -> subprocess.Popen[str]:
    prefix = ["-m", "meshimp"] if hang is None else ["-c", _HANG, str(hang)]
    return subprocess.Popen(
        [sys.executable, *prefix, *argv],
        cwd=ROOT,
        env={**os.environ, **env},
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


@contextlib.contextmanager
def _ended(manager: Manager, *procs: subprocess.Popen[str]) -> Iterator[None]:
    """However the block ends: what still runs killed, every process reaped, the
    manager's socket closed."""
    try:
        yield
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.communicate()
        manager.sock.close()


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_ready_status_and_pets_come_from_the_running_loop(
    config: Path,  # noqa: F811
    tmp_path: Path,
    abstract: bool,
) -> None:
    """READY=1 with STATUS=inactive once the loop reads states, STATUS=active after the
    enable handshake, WATCHDOG=1 at a quarter of WATCHDOG_USEC while cycles complete,
    STOPPING=1 on SIGTERM."""
    address = f"@meshimp-test-{os.getpid()}" if abstract else str(tmp_path / "notify")
    manager = Manager(address)
    sim = _meshimp("sim", "--config", str(config), "--duration", "60")
    env = {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    run = _service(env, "run", "--config", str(config), "--enable")
    with _ended(manager, run, sim):
        manager.wait_for("READY=1", timeout=120)
        assert "STATUS=inactive" in manager.log[-1][1].splitlines()
        active = manager.wait_for("STATUS=active", timeout=10)
        window = 2.0
        manager.read(until=active + window)
        pets = manager.pets(since=active)
        gaps = [b - a for a, b in zip([active, *pets], pets, strict=False)]
        interval = WATCHDOG_USEC / 4e6
        # rate-limited to a quarter of the timeout (a pet a cycle would be 6000 here),
        # counted rather than timed: the receiving side may read two at once when it
        # was descheduled; and never a gap systemd would kill for
        assert window / interval / 3 <= len(pets) <= window / interval + 2, manager.log
        assert max(gaps) < WATCHDOG_USEC / 1e6, gaps
        run.send_signal(signal.SIGTERM)
        manager.wait_for("STOPPING=1", timeout=5)
        out, err = run.communicate(timeout=10)
        assert run.returncode == 0, err


def test_a_hung_loop_stops_petting_while_the_process_lives(
    config: Path,  # noqa: F811
    tmp_path: Path,
) -> None:
    """The pet comes from the loop's own thread: when run_cycle stops returning, no
    WATCHDOG=1 follows (systemd would kill and restart the service), though the process
    and its control-socket thread are alive."""
    sock = tmp_path / "ctl.sock"
    config.write_text(config.read_text() + f"control_socket: {sock}\n")
    manager = Manager(str(tmp_path / "notify"))
    flag = tmp_path / "hang"
    sim = _meshimp("sim", "--config", str(config), "--duration", "60")
    env = {"NOTIFY_SOCKET": manager.address, "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    run = _service(env, "run", "--config", str(config), "--enable", hang=flag)
    with _ended(manager, run, sim):
        manager.wait_for("STATUS=active", timeout=120)
        manager.read(until=time.monotonic() + 0.3)
        assert manager.pets(), manager.log
        flag.touch()
        hung = time.monotonic() + 0.1  # a cycle in progress may still finish
        manager.read(until=hung + 1.0)
        assert run.poll() is None
        assert ctl.send(sock, {"cmd": "status"})["status"]["state"] == "active"
        assert manager.pets(since=hung) == [], "pets without completed cycles"
        flag.unlink()  # the loop resumes, and so do the pets
        manager.read(until=time.monotonic() + 0.5)
        assert manager.pets(since=hung)


def test_a_manager_that_never_reads_never_stalls_the_loop(tmp_path: Path) -> None:
    """The manager's queue full: sends fail at once and are counted, never wait."""
    manager = Manager(str(tmp_path / "notify"))
    notifier = Notifier({"NOTIFY_SOCKET": manager.address})
    start = time.monotonic()
    for _ in range(5000):
        notifier.send("STATUS=x" * 100)
    assert time.monotonic() - start < 5.0  # (blocking would never return)
    assert notifier.dropped > 0 and notifier.sent > 0
    manager.sock.close()
    notifier.send("WATCHDOG=1")  # the manager gone: counted, not raised
    notifier.close()


def test_without_systemd_or_with_another_processs_watchdog_nothing_is_sent() -> None:
    assert not Notifier({}).watchdog
    Notifier({}).pet()  # no socket: a no-op
    other = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}
    assert not Notifier(other).watchdog
    mine = {**other, "WATCHDOG_PID": str(os.getpid())}
    assert Notifier(mine).watchdog and Notifier(mine).interval == pytest.approx(250e-6)
