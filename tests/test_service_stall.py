"""A service loop stopped (SIGSTOP, a long host stall, a debugger, a suspend), states
queued meanwhile: the state watchdog counts the windows that ran out before it takes any
of them, wherever the loop was stopped (in its wait for a state, in the controller's
update, between two cycles), and never sends torque computed for a state that old.

Three tiers: a real service process over a real UDP link, stopped with SIGSTOP while it
waits and continued with SIGCONT while the arm, this process, keeps sending, or stalled
in its controller's update; the loop over the in-process transport, its wait stalled by
a sleep inside the transport's read (what SIGSTOP does to it, in one process) or its
caller sleeping between two cycles, which also covers the INACTIVE shadow and the 8-bit
seq wrapping; and a host suspend, which this machine cannot do: its clocks are
substituted (CLOCK_BOOTTIME jumps, CLOCK_MONOTONIC does not, as in a suspend).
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
from typing import Any, TypeVar

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import SEQ_AMBIGUOUS, Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.bridge.udp import UdpTransport
from meshimp.control.controller import JointState, TorqueCommand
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


def _silence_ms(reason: str, what: str = "state") -> float:
    """The silence a state watchdog FAULT names: "no state for 503 ms ...", or "no
    answer for 503 ms ..." (the loop stalled before an answer)."""
    assert reason.startswith(f"no {what} for "), reason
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


class StallOnce(FixedTorque):
    """FixedTorque whose update number ``at`` (1-based) takes ``seconds`` more: the
    loop stopped inside the controller (a debugger, SIGSTOP, a page-in storm)."""

    def __init__(self, at: int, seconds: float) -> None:
        super().__init__()
        self.at, self.seconds = at, seconds

    def update(self, state: JointState, t: float) -> TorqueCommand:
        if self.calls + 1 == self.at:
            time.sleep(self.seconds)
        return super().update(state, t)


def _active(rate: float, ctl: FixedTorque, **limits: object) -> tuple[ServiceLoop, Arm]:
    """An ACTIVE loop after states 0-2 (answered with controller torque)."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, ctl, rate, WatchdogLimits(**limits))  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE and len(_enabled(arm.answers())) == 3
    return loop, arm


def _no_torque_after_the_stall(
    loop: ServiceLoop, arm: Arm, ctl: FixedTorque, calls: int = 3
) -> str:
    """Five more cycles; the stalled loop FAULTed, answered no state after state 2 with
    controller torque and asked for the brake. Its reason."""
    _cycles(loop, arm, 5)
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and not _enabled(answers), loop.status
    assert ctl.calls == calls  # the controller ran on no state after the stall
    assert P.CMD_BRAKE in _commands(answers)
    return str(loop.status.last_fault)


@pytest.mark.parametrize(
    "queued",
    [1, 257, 513],
    ids=["one-queued", "seq-wrapped-once-to-the-next", "seq-wrapped-twice-to-the-next"],
)
def test_a_loop_stalled_between_two_cycles_with_states_queued_faults(queued: int) -> None:
    """The caller of run_cycle stalls for 10 times the FAULT window, outside the wait,
    while ``queued`` states come: one (a lockstep arm; or the oldest of many, a full
    receive buffer drops the newest datagrams), or 256k+1 from an arm in real time,
    whose newest's seq reads a gap of 1 (the 8-bit seq wrapped k times). The next cycle
    counts the windows that ran out before it takes the state: FAULT, naming the
    silence, and no torque for it."""
    ctl = FixedTorque()
    loop, arm = _active(RATE, ctl, **LIMITS)
    for _ in range(queued):
        arm.send_state()
    assert (arm.seq - 1 - 2) % 256 == 1  # (the newest state's seq gap)
    t0 = time.monotonic()
    time.sleep(10 * FAULT_AFTER)
    loop.run_cycle()
    stalled = time.monotonic() - t0
    reason = _no_torque_after_the_stall(loop, arm, ctl)
    assert _silence_ms(reason) >= 1e3 * 10 * FAULT_AFTER - 1, reason
    assert _silence_ms(reason) <= 1e3 * (stalled + FAULT_AFTER), reason
    assert reason.endswith("consecutive cycles without a valid state (limit 10)"), reason


def test_a_loop_stalled_in_its_controller_s_update_sends_no_torque_for_that_state() -> None:
    """The update of state 3 takes 10 times the FAULT window (more than SEQ_AMBIGUOUS
    periods): its torque, computed for a state that old, is not sent; the loop FAULTs
    instead, naming the silence and the update's duration, and answers state 3 and the
    ones after with zero torque."""
    ctl = StallOnce(4, 10 * FAULT_AFTER)
    loop, arm = _active(RATE, ctl, **LIMITS)
    arm.send_state()
    loop.run_cycle()
    reason = str(loop.status.last_fault)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert _silence_ms(reason, "answer") >= _update_ms(reason) >= 1e3 * 10 * FAULT_AFTER - 1
    assert reason.endswith("consecutive cycles without a valid state (limit 10)"), reason
    assert _no_torque_after_the_stall(loop, arm, ctl, calls=4) == reason  # (state 3's ran)


def test_a_stall_in_an_update_within_a_tolerant_window_is_counted_and_answered() -> None:
    """The watchdog of config/demo.yaml and the HIL tests (3 kHz, a window of 300
    periods, 3 missed cycles FAULT: 300 ms of tolerance for a loaded host): an update
    of 150 ms, past SEQ_AMBIGUOUS periods (43 ms) and the first window (100 ms) but far
    from the FAULT, is one miss, and its answer carries the controller's torque, as a
    state 150 ms late would; the next state, in lockstep, is answered as always."""
    ctl = StallOnce(4, 0.15)
    loop, arm = _active(RATE, ctl, wait_factor=300.0, missed_cycles=3)
    arm.send_state()
    loop.run_cycle()
    _cycles(loop, arm, 3)
    s = loop.status
    assert loop.state is Lifecycle.ACTIVE, s.last_fault
    assert [a.seq for a in _enabled(arm.answers())] == [3, 4, 5, 6]
    assert s.missed == s.timeouts == s.late == 1, s  # (late: state 4 said none was lost)


def _update_ms(reason: str) -> float:
    """The update's duration a FAULT before an answer names: "... update took 503 ms)"."""
    assert "; the controller's update took " in reason, reason
    return float(reason.split("; the controller's update took ")[1].split()[0])


SLOW = 300.0  # Hz: 128 periods are 427 ms, far above a sleep's overshoot under load


@pytest.mark.parametrize("where", ["between-cycles", "in-the-update"])
def test_a_hiccup_of_a_few_windows_with_the_next_state_waiting_does_not_fault(
    where: str,
) -> None:
    """A host's hiccup of 20 periods (20 windows of the deployed limits, 3 missed cycles
    FAULT), below SEQ_AMBIGUOUS periods, between two cycles or in an update, with the
    arm's next state waiting: no FAULT, every state answered with controller torque,
    the clock counts no miss (an arm in real time would have its seq gap count; the
    one update overran its budget once)."""
    hiccup = 20 / SLOW
    ctl = StallOnce(4, hiccup if where == "in-the-update" else 0.0)
    loop, arm = _active(SLOW, ctl)
    arm.send_state()
    if where == "between-cycles":
        time.sleep(hiccup)
    loop.run_cycle()  # state 3 (its update stalls in-the-update)
    _cycles(loop, arm, 3)  # (in lockstep: each state sent after the last answer)
    s = loop.status
    assert loop.state is Lifecycle.ACTIVE, s.last_fault
    assert [a.seq for a in _enabled(arm.answers())] == [3, 4, 5, 6]
    assert s.missed == s.timeouts == 0, s
    assert where == "between-cycles" or s.overruns >= 1, s


class Latent(InprocTransport):
    """The service's end of an in-process link with a lockstep arm's latency: a state
    queued is read only ``LATENCY`` s after the last answer went out (a UDP round trip,
    the arm's own cycle), decided at the read, so no sleep's overshoot can change it."""

    LATENCY = 0.001  # s, a third of a window at 300 Hz
    not_before = 0.0

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        super()._send_raw(frame_id, payload)
        if frame_id == P.TORQUE_ID:
            self.not_before = time.monotonic() + self.LATENCY

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        wait = self.not_before - time.monotonic()
        if wait > timeout:
            time.sleep(max(timeout, 0.0))
            return None
        time.sleep(max(wait, 0.0))
        return super()._recv_raw(timeout)


def test_a_hiccup_in_an_update_lets_a_lockstep_arm_s_next_state_come() -> None:
    """A lockstep arm sends its next state only on the answer, a millisecond later
    (``Latent``); an update takes 20 windows (20 periods at 300 Hz, deployed limits: 3
    missed cycles FAULT), below SEQ_AMBIGUOUS periods. The wait that follows, begun past
    the deadline, gives the state a window instead of counting at once the windows the
    loop spent in its update: no miss, no FAULT, controller torque throughout."""
    ours, theirs = Latent.pair()
    loop = ServiceLoop(ours, StallOnce(4, 20 / SLOW), SLOW)  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    _cycles(loop, arm, 8)
    s = loop.status
    assert loop.state is Lifecycle.ACTIVE, s.last_fault
    assert [a.seq for a in _enabled(arm.answers())] == list(range(8))
    assert s.missed == s.timeouts == 0 and s.overruns >= 1, s


# -- a host suspend: the clocks substituted ----------------------------------------------

SUSPEND = 30.0  # s


def _suspend(monkeypatch: pytest.MonkeyPatch) -> Callable[[], None]:
    """A function that suspends the host now: from then on CLOCK_BOOTTIME reads
    ``SUSPEND`` s later than it would, and CLOCK_MONOTONIC (time.monotonic,
    time.perf_counter) as it did, as after a real suspend (which this machine cannot
    do). Everything else runs on the real clocks."""
    real = time.clock_gettime
    jump = [0.0]

    def clock_gettime(clock: int) -> float:
        return real(clock) + (jump[0] if clock == time.CLOCK_BOOTTIME else 0.0)

    monkeypatch.setattr(time, "clock_gettime", clock_gettime)
    return lambda: jump.__setitem__(0, SUSPEND)


@pytest.mark.parametrize("where", ["in-the-wait", "between-cycles"])
def test_a_host_suspended_while_active_faults_at_the_state_queued_before_it(
    where: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The host suspends for 30 s, in the loop's wait or between two cycles, with the
    arm's state queued (sent before the suspend): the resumed loop must see 30 s of
    silence, not a fresh state (CLOCK_MONOTONIC stops in a suspend): FAULT, naming
    the silence, and no torque for it."""
    suspend = _suspend(monkeypatch)
    ours, theirs = StoppedInWait.pair()
    ctl = FixedTorque()
    loop = ServiceLoop(ours, ctl, RATE, WatchdogLimits(**LIMITS))  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    _cycles(loop, arm, 3)
    arm.answers()
    if where == "in-the-wait":
        ours.stop(0.0, lambda: (arm.send_state(), suspend()))
    else:
        arm.send_state()
        suspend()
    loop.run_cycle()
    reason = _no_torque_after_the_stall(loop, arm, ctl)
    assert _silence_ms(reason) >= 1e3 * SUSPEND, reason


@pytest.mark.parametrize("sent", [False, True], ids=["request-pending", "handshake-begun"])
def test_a_host_suspended_during_the_enable_handshake_lets_nothing_enable_after_it(
    sent: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``enable``, then a 30 s suspend (longer than enable_timeout) before the arm's
    first state, or after it (the enable command went out, the drives not yet enabled):
    the resumed loop finds the request expired (no FAULT: nothing was sent) or FAULTs
    the handshake; no enable command, no controller torque follows."""
    suspend = _suspend(monkeypatch)
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits(**LIMITS))
    loop.configure()
    arm = Arm(theirs)
    arm.status = P.STATUS_BRAKED
    loop.enable()
    if sent:
        _cycles(loop, arm, 1)
        assert _commands(arm.answers()) == [P.CMD_ENABLE]
    suspend()
    arm.status = P.STATUS_ENABLED  # (the drives ready: only the expiry stops them)
    _cycles(loop, arm, 40)  # past a resend of the enable command
    answers = arm.answers()
    assert not _enabled(answers) and P.CMD_ENABLE not in _commands(answers)
    reason = str(loop.status.last_fault)
    if sent:
        assert loop.state is Lifecycle.FAULT, loop.status
        assert reason.startswith("the arm did not enable: no state for more than"), reason
    else:
        assert loop.state is Lifecycle.INACTIVE and loop.status.faults == 0, loop.status
        assert reason.startswith("enable request expired"), reason


# -- a real service process, stopped and continued ---------------------------------------

SERVICE = """
import json, sys, threading
from meshimp.bridge.service import ServiceLoop, WatchdogLimits
from meshimp.bridge.udp import UdpTransport
from meshimp.control.controller import JointState, TorqueCommand
from tests.test_service import FixedTorque
from tests.test_service_stall import StallOnce
local, peer, key, rate, limits, stall = json.loads(sys.argv[1])
link = UdpTransport(tuple(local), tuple(peer), key)
assert link.connect(60.0), "no UDP session with the arm"
ctl = FixedTorque() if stall is None else StallOnce(*stall)
loop = ServiceLoop(link, ctl, rate, WatchdogLimits(**limits))
loop.configure()
loop.enable()
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
print("ready", flush=True)
while not done.is_set():
    loop.run_cycle()
print(json.dumps(loop.snapshot()), flush=True)
"""
T = TypeVar("T")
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


def _session(
    udp_key: Path,
    during: Callable[[LockstepArm, int], T],
    stall: tuple[int, float] | None = None,
) -> tuple[dict[str, Any], LockstepArm, T, list[P.TorqueFrame | None]]:
    """A service process (``PROC_RATE``, ``PROC_LIMITS``; its controller's update number
    ``stall[0]`` taking ``stall[1]`` s more) and a lockstep arm over UDP: ten cycles
    (controller torque from the fourth on), ``during(arm, pid)``, ten more. The
    process's last status, the arm, what ``during`` returned and the ten answers."""
    pa, pb = free_port(), free_port()
    args = [("127.0.0.1", pb), ("127.0.0.1", pa), str(udp_key), PROC_RATE, PROC_LIMITS, stall]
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
        got = during(arm, proc.pid)
        after = [arm.step() for _ in range(10)]
        proc.stdin.close()
        status = json.loads(proc.stdout.readline())
    finally:
        link.close()
        proc.wait(timeout=30)
    return status, arm, got, after


@pytest.mark.parametrize(
    ("stall", "queued"),
    [(10 * PROC_FAULT_AFTER, 1), (10 * PROC_FAULT_AFTER, 256), (PROC_FAULT_AFTER / 4, 1)],
    ids=["long-one-queued", "long-seq-wrapped", "short"],
)
def test_a_service_process_stopped_while_active(stall: float, queued: int, udp_key: Path) -> None:
    """SIGSTOP of the service process ACTIVE in its wait, ``queued`` states sent meanwhile,
    SIGCONT after ``stall``: 10 times the FAULT window FAULTs it, naming the silence, and
    no state sent from the stop on gets controller torque; a quarter of it does not."""

    def stop(arm: LockstepArm, pid: int) -> tuple[float, int, P.TorqueFrame | None]:
        _in_its_wait(pid)
        os.kill(pid, signal.SIGSTOP)
        t0, first = time.monotonic(), arm.seq % 256
        try:
            for k in range(queued):
                arm.send()
                time.sleep(max(t0 + (k + 1) * stall / queued - time.monotonic(), 0.0))
        finally:
            stopped = time.monotonic() - t0  # (the service may run before kill returns)
            os.kill(pid, signal.SIGCONT)
        arm.torques.clear()
        # the answer to the newest queued state, before any other state comes (with 256
        # queued it may be taken as a duplicate of the last one answered: no answer)
        return stopped, first, arm.answer((arm.seq - 1) % 256, 5.0 if queued == 1 else 1.0)

    status, arm, (stopped, first, queued_answer), after = _session(udp_key, stop)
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


def test_a_service_process_stalled_in_its_controller_s_update(udp_key: Path) -> None:
    """A lockstep arm over real UDP; the service's update of state 10 takes longer than
    SEQ_AMBIGUOUS periods and the FAULT window (1.6 s at 100 Hz: 128 periods are 1.28 s).
    The answer to state 10 carries no controller torque (its torque was computed for a
    state that old), nor does any after it; the FAULT names the update's duration."""
    stall = 1.6

    def stalled_step(arm: LockstepArm, pid: int) -> P.TorqueFrame | None:
        arm.torques.clear()
        return arm.step()

    # (the 11th update: state 10's)
    status, arm, stalled, after = _session(udp_key, stalled_step, (11, stall))
    assert stalled is not None and stalled.seq == 10, arm.torques
    assert status["state"] == "fault", status
    assert not [t for t in arm.torques if t.flags & P.FLAG_ENABLE], arm.torques
    assert all(a is not None for a in after), after  # (zero torque, in lockstep)
    assert _update_ms(status["last_fault"]) >= 1e3 * stall - 1, status["last_fault"]


def test_a_service_process_s_hiccup_in_its_update_below_the_seq_horizon_does_not_fault(
    udp_key: Path,
) -> None:
    """A lockstep arm over real UDP; the service's update of state 10 takes 20 windows
    (0.4 s at 100 Hz, twice the FAULT window, a third of SEQ_AMBIGUOUS periods): a
    non-real-time host's hiccup. The arm sends its next state only on the late answer,
    so the loop's wait, begun past the deadline, must give it a window rather than
    count the windows it spent in the update (the seq gap, 1, says none was lost):
    no FAULT, every state answered with controller torque."""

    def stalled_step(arm: LockstepArm, pid: int) -> P.TorqueFrame | None:
        return arm.step()

    status, _, stalled, after = _session(udp_key, stalled_step, (11, 0.4))
    assert status["state"] == "active" and status["faults"] == 0, status
    assert all(a is not None and a.flags & P.FLAG_ENABLE for a in [stalled, *after]), after
    # (this process, the arm, may itself be descheduled for a window under load)
    assert status["missed"] <= 1 and status["overruns"] >= 1, status
