"""A service loop stopped while it waits for a state (SIGSTOP, a long host stall, a
debugger), states queued meanwhile: the state watchdog counts the windows that ran out
before it takes any of them.

Two tiers: a real service process over a real UDP link, stopped with SIGSTOP while it
waits and continued with SIGCONT while the arm, this process, keeps sending; and the loop
over the in-process transport, its wait stalled by a sleep inside the transport's read
(what SIGSTOP does to it, in one process), which also covers the INACTIVE shadow and the
8-bit seq wrapping.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import SEQ_AMBIGUOUS, Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.bridge.udp import UdpTransport
from meshimp.loopback import free_port
from tests.test_service import RATE, Arm, FixedTorque, _commands, _cycles, _enabled

# a window long enough for time.sleep on a loaded machine: a wait of 15 periods (5 ms),
# FAULT at the 10th consecutive miss, 50.3 ms after the last valid state
LIMITS = {"wait_factor": 15.0, "missed_cycles": 10}
WAIT = 15.0 / RATE
FAULT_AFTER = 1 / RATE + 10 * WAIT


class StoppedInWait(InprocTransport):
    """The service's end of an in-process link whose next read is stopped: ``stop(s,
    during)`` makes it run ``during()`` (the arm sending meanwhile) and return only ``s``
    seconds after it began, with what is queued by then."""

    def stop(self, seconds: float, during: Callable[[], None]) -> None:
        self._stop = (seconds, during)

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        if (stop := self.__dict__.pop("_stop", None)) is not None:
            end = time.monotonic() + stop[0]
            stop[1]()
            time.sleep(max(end - time.monotonic(), 0.0))
        return super()._recv_raw(timeout)


def _stopped(active: bool, seconds: float, queued: int) -> tuple[ServiceLoop, Arm, FixedTorque]:
    """A loop at 3 kHz (``LIMITS``), ACTIVE or INACTIVE after states 0-2, whose next wait
    is stopped for ``seconds`` while the arm sends ``queued`` states; that cycle run."""
    ours, theirs = StoppedInWait.pair()
    ctl = FixedTorque()
    loop = ServiceLoop(ours, ctl, RATE, WatchdogLimits(**LIMITS))  # type: ignore[arg-type]
    loop.configure()
    if active:
        loop.enable()
    arm = Arm(theirs)
    _cycles(loop, arm, 3)
    assert loop.state is (Lifecycle.ACTIVE if active else Lifecycle.INACTIVE)
    # (at once: the stopped wait begins well before the deadline)
    ours.stop(seconds, lambda: [arm.send_state() for _ in range(queued)])
    loop.run_cycle()
    return loop, arm, ctl


def _silence_ms(reason: str) -> float:
    """The silence a state watchdog FAULT names: "no state for 503 ms ..."."""
    assert reason.startswith("no state for "), reason
    return float(reason.split()[3])


@pytest.mark.parametrize(
    "queued",
    [1, 256, 257],
    ids=["one-queued", "seq-wrapped-to-the-last", "seq-wrapped-to-the-next"],
)
def test_a_wait_stopped_for_ten_windows_while_active_faults_and_answers_no_queued_state(
    queued: int,
) -> None:
    """The loop stopped in its wait for 10 times its FAULT window while ``queued``
    states came: one (a lockstep arm waits for its answer), or 256 or 257, whose newest
    carries the seq of the last state answered or of the one after it (the 8-bit seq
    wrapped). The loop FAULTs, naming the silence, and answers no state with controller
    torque."""
    loop, arm, ctl = _stopped(True, 10 * FAULT_AFTER, queued)
    _cycles(loop, arm, 5)
    answers = [(fid, a) for fid, a in arm.answers() if fid != P.TORQUE_ID or a.seq > 2]  # type: ignore[attr-defined]
    assert loop.state is Lifecycle.FAULT and not _enabled(answers), loop.status
    assert ctl.calls == 3  # the controller never ran on a state after the stop
    assert P.CMD_BRAKE in _commands(answers)
    reason = str(loop.status.last_fault)
    assert _silence_ms(reason) >= 1e3 * 10 * FAULT_AFTER - 1, reason  # (rounded to the ms)
    assert reason.endswith("consecutive cycles without a valid state (limit 10)"), reason


@pytest.mark.parametrize(
    ("seconds", "counted"),
    [(FAULT_AFTER / 5, False), ((SEQ_AMBIGUOUS + 10) / RATE, True)],
    ids=["within-the-seq-horizon", "past-it"],
)
def test_a_wait_stopped_for_less_than_the_window_does_not_fault(
    seconds: float, counted: bool
) -> None:
    """Stopped for less than the FAULT window: the queued state is answered with
    controller torque. Within SEQ_AMBIGUOUS periods the clock counts nothing (a
    streaming arm's seq gap would: a host's hiccup with the next state waiting is no
    stall); past them the waits that ran out are counted, missed and late."""
    loop, arm, _ = _stopped(True, seconds, 1)
    _cycles(loop, arm, 3)
    s = loop.status
    assert loop.state is Lifecycle.ACTIVE, s.last_fault
    assert [a.seq for a in _enabled(arm.answers())] == [0, 1, 2, 3, 4, 5, 6]
    if counted:
        assert 1 <= s.timeouts < 10 and s.missed == s.late == s.timeouts, s
    else:
        assert s.timeouts == s.missed == s.late == 0, s


@pytest.mark.parametrize(
    ("seconds", "queued", "answered"),
    [(FAULT_AFTER, 1, 3), (2 * SEQ_AMBIGUOUS * WAIT, 256, 2)],
    ids=["window", "past-seq-ambiguous"],
)
def test_a_wait_stopped_while_inactive_counts_misses_and_the_shadow_reads_on(
    seconds: float, queued: int, answered: int
) -> None:
    """INACTIVE: the same stops FAULT nothing; their waits are missed cycles (and late:
    a state then came), and past SEQ_AMBIGUOUS of them the newest queued state is taken
    as a first one, never as a duplicate, though its seq is the last answered's (256
    queued). It is answered with zero torque, the controller runs in shadow on it, and
    enable then works."""
    loop, arm, ctl = _stopped(False, seconds, queued)
    s = loop.status
    torques = [a for fid, a in arm.answers() if fid == P.TORQUE_ID]
    assert loop.state is Lifecycle.INACTIVE and s.faults == 0
    assert [(a.seq, a.flags) for a in torques[3:]] == [(answered, 0)], s  # type: ignore[attr-defined]
    assert s.duplicates == 0 and ctl.calls == 4
    assert s.missed == s.late == s.timeouts >= (seconds - 1 / RATE) / WAIT - 1, s
    loop.enable()
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE and len(_enabled(arm.answers())) == 3


# -- a real service process, stopped and continued ---------------------------------------

SERVICE = """
import json, sys, threading
from meshimp.bridge.service import ServiceLoop, WatchdogLimits
from meshimp.bridge.udp import UdpTransport
from tests.test_service import FixedTorque
local, peer, key, rate, limits = json.loads(sys.argv[1])
link = UdpTransport(tuple(local), tuple(peer), key)
assert link.connect(60.0), "no UDP session with the arm"
loop = ServiceLoop(link, FixedTorque(), rate, WatchdogLimits(**limits))
loop.configure()
loop.enable()
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
print("ready", flush=True)
while not done.is_set():
    loop.run_cycle()
print(json.dumps(loop.snapshot()), flush=True)
"""
# 100 Hz, a wait of 2 periods, FAULT at the 10th miss: 210 ms after the last valid state
# (a loaded machine's scheduling stays well inside it between two lockstep cycles)
PROC_RATE, PROC_LIMITS = 100.0, {"wait_factor": 2.0, "missed_cycles": 10}
PROC_FAULT_AFTER = (1 + 2.0 * 10) / PROC_RATE


class LockstepArm:
    """The arm in this process: numbered states from enabled drives; every torque
    frame it receives kept in ``torques``."""

    def __init__(self, link: UdpTransport) -> None:
        self.link, self.seq = link, 0
        self.torques: list[P.TorqueFrame] = []

    def send(self) -> int:
        zero = np.zeros(7)
        st = P.ArmState(self.seq % 256, P.STATUS_ENABLED, zero, zero, zero, np.zeros(6))
        self.link.send(P.STATE_ID, P.encode_state(st))
        self.seq += 1
        return (self.seq - 1) % 256

    def step(self) -> P.TorqueFrame | None:
        """One state, then the answer to it."""
        return self.answer(self.send(), 5.0)

    def answer(self, seq: int, wait: float) -> P.TorqueFrame | None:
        """The answer to state ``seq`` (other frames kept), or None after ``wait`` s."""
        end = time.monotonic() + wait
        while (frame := self.link.recv(max(end - time.monotonic(), 0.0))) is not None:
            if frame[0] == P.TORQUE_ID:
                self.torques.append(P.decode_torque(frame[1]))
                if self.torques[-1].seq == seq:
                    return self.torques[-1]
        return None


def _in_its_wait(pid: int) -> None:
    """Returns once the service process's main thread, its loop, sleeps: in the wait for
    a state, the one place the loop blocks (the arm sends nothing meanwhile)."""
    end = time.monotonic() + 10.0
    while Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "S":
        assert time.monotonic() < end, "the service's loop never waits"
        time.sleep(0.0005)


@pytest.mark.parametrize(
    ("stall", "queued"),
    [(10 * PROC_FAULT_AFTER, 1), (10 * PROC_FAULT_AFTER, 256), (PROC_FAULT_AFTER / 4, 1)],
    ids=["long-one-queued", "long-seq-wrapped", "short"],
)
def test_a_service_process_stopped_while_active(stall: float, queued: int, udp_key: Path) -> None:
    """SIGSTOP of the service process ACTIVE in its wait, ``queued`` states sent meanwhile,
    SIGCONT after ``stall``: 10 times the FAULT window FAULTs it, naming the silence, and
    no state sent from the stop on gets controller torque; a quarter of it does not."""
    pa, pb = free_port(), free_port()
    args = [("127.0.0.1", pb), ("127.0.0.1", pa), str(udp_key), PROC_RATE, PROC_LIMITS]
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVICE, json.dumps(args)],
        cwd=Path(__file__).resolve().parents[1],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdin is not None and proc.stdout is not None
    link = UdpTransport(("127.0.0.1", pa), ("127.0.0.1", pb), udp_key)
    try:
        assert link.connect(60.0), "no UDP session with the service process"
        assert proc.stdout.readline() == "ready\n"
        arm = LockstepArm(link)
        before = [arm.step() for _ in range(10)]
        assert all(a is not None and a.flags & P.FLAG_ENABLE for a in before[3:]), before
        _in_its_wait(proc.pid)
        os.kill(proc.pid, signal.SIGSTOP)
        t0, first = time.monotonic(), arm.seq % 256
        try:
            for k in range(queued):
                arm.send()
                time.sleep(max(t0 + (k + 1) * stall / queued - time.monotonic(), 0.0))
        finally:
            stopped = time.monotonic() - t0  # (the service may run before kill returns)
            os.kill(proc.pid, signal.SIGCONT)
        arm.torques.clear()
        # the answer to the newest queued state, before any other state comes (with 256
        # queued it may be taken as a duplicate of the last one answered: no answer)
        queued_answer = arm.answer((arm.seq - 1) % 256, 5.0 if queued == 1 else 1.0)
        after = [arm.step() for _ in range(10)]
        proc.stdin.close()
        status = json.loads(proc.stdout.readline())
    finally:
        link.close()
        proc.wait(timeout=30)
    if stall < PROC_FAULT_AFTER:  # (and within the seq's horizon: not counted)
        assert status["state"] == "active" and status["faults"] == 0, status
        assert queued_answer is not None and queued_answer.flags & P.FLAG_ENABLE
        assert all(a is not None and a.flags & P.FLAG_ENABLE for a in after), after
        # the clock counts nothing; the wait's own timeout may have run out once, as it
        # always could (whether the resumed poll sees the queued state or its timeout first)
        assert status["timeouts"] <= 1, status
        return
    assert status["state"] == "fault", status
    assert not [t for t in arm.torques if t.flags & P.FLAG_ENABLE], arm.torques
    assert _silence_ms(status["last_fault"]) >= 1e3 * stopped - 1, status["last_fault"]
    if queued == 1:  # the state queued was taken and answered with zero torque
        assert queued_answer is not None and queued_answer.seq == first, arm.torques
