"""systemd's notify protocol and watchdog (deploy/meshimp.service: Type=notify,
WatchdogSec): a fake service manager on a real AF_UNIX datagram socket, the real
``meshimp run`` process and the emulator (``meshimp sim``) as the arm."""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from meshimp.bridge import ctl
from meshimp.notify import Notifier
from tests.services import ROOT, meshimp, reaped
from tests.test_hil import config  # noqa: F401 - the fixture

WATCHDOG_USEC = 400_000  # pets expected every 100 ms


# the kernel's time of a datagram's send (SOL_SOCKET; Python's socket module lacks the
# name): this process, descheduled, reads several at once, and its own clock would put
# them together and the gap before them
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


class Manager:
    """The service manager's end: a datagram socket the service sends to. ``log``:
    (the kernel's CLOCK_REALTIME at the send, the message), in the order sent."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + address[1:].encode() if address.startswith("@") else address)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.address = address
        self.log: list[tuple[float, str]] = []

    def _take(self) -> str:
        data, ancillary, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(16))
        sec, nsec = next(
            struct.unpack("qq", d[:16])
            for level, kind, d in ancillary
            if (level, kind) == (socket.SOL_SOCKET, SO_TIMESTAMPNS)
        )
        self.log.append((sec + nsec * 1e-9, data.decode()))
        return self.log[-1][1]

    def read(self, until: float) -> None:
        """Collect messages until the monotonic time ``until``, then what is queued (this
        process may have been descheduled past ``until``)."""
        while select.select([self.sock], [], [], max(until - time.monotonic(), 0.0))[0]:
            self._take()

    def wait_for(self, text: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if select.select([self.sock], [], [], end - time.monotonic())[0]:
                if text in self._take().splitlines():
                    return
        raise AssertionError(f"no {text!r} in {timeout} s; got {[m for _, m in self.log]}")

    def pets(self, after: int = 0) -> list[float]:
        """The send times of the pets logged after the first ``after`` messages."""
        return [t for t, m in self.log[after:] if m == "WATCHDOG=1"]


# A loop that stops completing cycles while the process lives on: run_cycle blocks for
# good once the file exists (the control socket's thread keeps answering). It says so on
# the manager's socket from the loop's thread, so that the log's order (not a clock)
# shows which pets came after: the service may be descheduled for a while before it
# sees the file.
_HANG = """
import os, socket, sys, time
from pathlib import Path
from meshimp.bridge import service
flag = Path(sys.argv[1])
cycle = service.ServiceLoop.run_cycle
def run_cycle(self):
    if flag.exists():
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(b"X-TEST-HUNG=1", os.environ["NOTIFY_SOCKET"])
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
        with reaped(*procs):
            yield
    finally:
        manager.sock.close()


PETS = 20  # collected while active


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_ready_status_and_pets_come_from_the_running_loop(
    config: Path,  # noqa: F811
    tmp_path: Path,
    abstract: bool,
) -> None:
    """READY=1 with STATUS=inactive once the loop reads states, STATUS=active after the
    enable handshake, WATCHDOG=1 again and again from the loop but at most every quarter
    of WATCHDOG_USEC (a pet a cycle would be 6000 a second here), STOPPING=1 on SIGTERM.
    That a pet follows the first completed cycle a quarter after the last is the
    notifier's (``test_a_pet_follows_the_first_cycle_due``): a gap between two pets
    here also spans whatever time the machine did not run the service, which is not the
    code's to bound."""
    address = f"@meshimp-test-{os.getpid()}" if abstract else str(tmp_path / "notify")
    manager = Manager(address)
    sim = meshimp("sim", "--config", str(config), "--duration", "60")
    env = {"NOTIFY_SOCKET": address, "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    run = _service(env, "run", "--config", str(config), "--enable")
    with _ended(manager, run, sim):
        manager.wait_for("READY=1", timeout=600)  # (start-up: numba's kernels)
        assert "STATUS=inactive" in manager.log[-1][1].splitlines()
        manager.wait_for("STATUS=active", timeout=120)
        active = len(manager.log)
        deadline = time.monotonic() + 120.0
        while len(manager.pets(after=active)) < PETS:
            assert time.monotonic() < deadline, f"not {PETS} pets in 120 s: {manager.log}"
            manager.read(until=time.monotonic() + 0.1)
        pets = manager.pets(after=active)
        interval = WATCHDOG_USEC / 4e6
        # the kernel's send times: the loop takes the clock at most every interval and
        # sends before it takes it again, so pets i and j were sent more than (j - i - 1)
        # intervals apart however the processes were scheduled (less a clock slew's ppm)
        crowded = [
            (i, j, pets[j] - pets[i])
            for i in range(len(pets))
            for j in range(i + 2, len(pets))
            if pets[j] - pets[i] <= (j - i - 1) * interval * (1 - 1e-3)
        ]
        assert crowded == [], (crowded[:5], pets)
        run.send_signal(signal.SIGTERM)
        manager.wait_for("STOPPING=1", timeout=60)
        out, err = run.communicate(timeout=60)
        # a clean stop, its status said; exit 1 if it FAULTed on the way (the service
        # stopped long enough here faults, as it should, and is not under test)
        status = json.loads(out)
        assert run.returncode == (1 if status["faults"] else 0), err


def test_a_pet_follows_the_first_cycle_due(monkeypatch: pytest.MonkeyPatch) -> None:
    """``pet()`` after each cycle (on the loop's clock, here a fake one): WATCHDOG=1 at
    the first, then at the first call a quarter of WATCHDOG_USEC after the last sent;
    none between; a send the manager did not take is tried again at the next cycle."""
    import meshimp.notify

    now = [1000.0]
    monkeypatch.setattr(meshimp.notify.time, "monotonic", lambda: now[0])
    notifier = Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    delivered = [True]
    sent: list[float] = []

    def send(message: str) -> bool:
        if delivered[0]:
            sent.append(now[0])
        return delivered[0]

    monkeypatch.setattr(notifier, "send", send)
    interval = WATCHDOG_USEC / 4e6
    for _ in range(3000):  # a cycle every 1/3000 s, a second
        notifier.pet()
        now[0] += 1 / 3000
    assert sent[0] == 1000.0 and len(sent) == 10
    gaps = [b - a for a, b in zip(sent, sent[1:], strict=False)]
    assert all(interval <= gap < interval + 1 / 2999 for gap in gaps), gaps
    delivered[0] = False  # the manager's queue full
    now[0] = sent[-1] + interval
    notifier.pet()
    delivered[0] = True
    now[0] += 1 / 3000
    notifier.pet()
    assert sent[-1] == now[0]  # the next cycle, not an interval later
    now[0] += 10.0  # no cycle for 10 s (a stalled arm or process): the first one after
    notifier.pet()
    assert sent[-1] == now[0]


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
    sim = meshimp("sim", "--config", str(config), "--duration", "60")
    env = {"NOTIFY_SOCKET": manager.address, "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    run = _service(env, "run", "--config", str(config), "--enable", hang=flag)
    with _ended(manager, run, sim):
        manager.wait_for("STATUS=active", timeout=120)
        manager.wait_for("WATCHDOG=1", timeout=120)
        flag.touch()
        manager.wait_for("X-TEST-HUNG=1", timeout=120)
        hung = len(manager.log)
        before = ctl.send(sock, {"cmd": "status"}, 60.0)["status"]
        # the loop stays hung until the file goes: a second of this process's time is
        # at least that of the service's, ten intervals
        manager.read(until=time.monotonic() + 1.0)
        assert run.poll() is None
        after = ctl.send(sock, {"cmd": "status"}, 60.0)["status"]
        assert after["cycles"] == before["cycles"], "the loop was not hung"
        assert manager.pets(after=hung) == [], "pets without completed cycles"
        flag.unlink()  # the loop resumes, and so do the pets
        manager.wait_for("WATCHDOG=1", timeout=120)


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
