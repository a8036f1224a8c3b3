"""The service loop over the in-process transport: lifecycle and every watchdog."""

from __future__ import annotations

import gc
import math
import time

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.bridge.telemetry import TelemetryRing, record
from meshimp.bridge.transport import Transport
from meshimp.control.controller import JointState, TorqueCommand

RATE = 3000.0


class FixedTorque:
    """A controller callback returning a constant torque (the loop is under test)."""

    # (within one cycle's step of the bridge's default rate check from a zero torque)
    def __init__(self, tau: float = 0.1, fault_at: int | None = None, delay: float = 0.0):
        self.tau, self.fault_at, self.delay, self.calls = tau, fault_at, delay, 0
        self.restarts = 0

    def restart(self) -> None:
        self.restarts += 1

    def update(self, state: JointState, t: float) -> TorqueCommand:
        self.calls += 1
        if self.delay:
            time.sleep(self.delay)
        fault = (
            "non-finite torque"
            if self.fault_at is not None and self.calls >= self.fault_at
            else None
        )
        return TorqueCommand(np.full(7, self.tau), fault, np.zeros(5), np.zeros(5))


class Arm:
    """The arm side of the link: sends numbered states, collects the answers."""

    def __init__(self, end: InprocTransport):
        self.end, self.seq, self.status = end, 0, P.STATUS_ENABLED

    def send_state(self, seq: int | None = None, data: bytes | None = None) -> None:
        s = self.seq if seq is None else seq
        st = P.ArmState(s % 256, self.status, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6))
        self.end.send(P.STATE_ID, P.encode_state(st) if data is None else data)
        self.seq += 1

    def answers(self) -> list[tuple[int, object]]:
        out = []
        while (f := self.end.recv(0.0)) is not None:
            out.append((f[0], P.decode(*f)))
        return out


def _loop(controller: FixedTorque, **limits: object) -> tuple[ServiceLoop, Arm]:
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, controller, RATE, WatchdogLimits(**limits))  # type: ignore[arg-type]
    loop.configure()
    return loop, Arm(theirs)


def _cycles(loop: ServiceLoop, arm: Arm, n: int) -> None:
    """``n`` cycles, each on a state the arm has just sent."""
    for _ in range(n):
        arm.send_state()
        loop.run_cycle()


def _enabled(answers: list[tuple[int, object]]) -> list[P.TorqueFrame]:
    return [a for fid, a in answers if fid == P.TORQUE_ID and a.flags & P.FLAG_ENABLE]  # type: ignore[union-attr]


def test_lifecycle_inactive_active_fault_reset() -> None:
    ctl = FixedTorque()
    loop, arm = _loop(ctl)
    arm.send_state()
    loop.run_cycle()
    first = arm.answers()
    # INACTIVE: the controller runs in shadow (warm caches), its torque is not sent
    assert loop.state is Lifecycle.INACTIVE and ctl.calls == 1 and ctl.restarts == 0
    assert [fid for fid, _ in first] == [P.TORQUE_ID] and not _enabled(first)  # zero torque
    loop.enable()  # (the arm reports enabled already: no command needed)
    arm.send_state()
    loop.run_cycle()
    assert loop.state is Lifecycle.ACTIVE and ctl.calls == 2 and ctl.restarts == 1
    (cmd,) = _enabled(arm.answers())
    assert cmd.seq == 1 and np.allclose(cmd.tau, 0.1)
    with pytest.raises(RuntimeError, match="needs fault"):
        loop.reset()
    loop.disable()
    assert loop.state is Lifecycle.INACTIVE
    loop.shutdown()
    assert loop.state is Lifecycle.FINALIZED


@pytest.mark.parametrize("dropped", [1, 2, 3, 5])
def test_missing_states_fault_at_exactly_the_limit(dropped: int) -> None:
    loop, arm = _active(missed_cycles=3)
    faulted_at = None
    for i in range(dropped):  # the arm sends nothing for `dropped` cycles
        arm.seq += 1
        loop.run_cycle()
        if faulted_at is None and loop.state is Lifecycle.FAULT:
            faulted_at = i + 1
    _cycles(loop, arm, 3)
    answers = arm.answers()
    if dropped < 3:
        assert loop.state is Lifecycle.ACTIVE and faulted_at is None
        assert len(_enabled(answers)) == 3
    else:
        assert faulted_at == 3  # exactly at the configured cycle
        assert loop.state is Lifecycle.FAULT and not _enabled(answers)
        brake = [a for fid, a in answers if fid == P.LIFECYCLE_ID]
        assert brake and brake[0][0] == P.CMD_BRAKE  # type: ignore[index]
        assert "3 consecutive cycles" in (loop.status.last_fault or "")


def test_duplicates_out_of_order_and_bad_frames_are_dropped_and_counted() -> None:
    ctl = FixedTorque()
    loop, arm = _loop(ctl)
    loop.enable()
    _cycles(loop, arm, 3)
    arm.send_state(seq=2)  # duplicate of the last
    loop.run_cycle()
    arm.send_state(seq=0)  # older
    loop.run_cycle()
    good = P.encode_state(P.ArmState(3, 0, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6)))
    arm.send_state(data=good[:-1] + bytes([good[-1] ^ 1]))  # bad CRC
    loop.run_cycle()
    assert (loop.status.duplicates, loop.status.out_of_order, loop.status.bad_frames) == (1, 1, 1)
    assert ctl.calls == 3 and loop.state is Lifecycle.ACTIVE


def test_a_backlog_of_states_is_skipped_to_the_newest() -> None:
    ctl = FixedTorque()
    loop, arm = _loop(ctl, missed_cycles=3)
    loop.enable()
    arm.send_state()
    loop.run_cycle()
    for _ in range(2):  # two states queued while the service was busy
        arm.send_state()
    loop.run_cycle()
    answers = _enabled(arm.answers())
    assert [a.seq for a in answers] == [0, 2] and loop.status.stale == 1
    assert ctl.calls == 2 and loop.state is Lifecycle.ACTIVE  # a gap of 1 < 3 missed


def test_controller_fault_latches_until_reset() -> None:
    ctl = FixedTorque(fault_at=3)
    loop, arm = _loop(ctl)
    loop.enable()
    _cycles(loop, arm, 6)
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and ctl.calls == 3
    assert len(_enabled(answers)) == 2  # torques only before the fault
    assert "controller" in (loop.status.last_fault or "")
    loop.reset()
    assert loop.state is Lifecycle.INACTIVE


def test_compute_overruns_fault_after_k_consecutive() -> None:
    ctl = FixedTorque(delay=0.002)  # 2 ms against a 111 us budget
    loop, arm = _loop(ctl, overrun_consecutive=2)
    loop.enable()
    _cycles(loop, arm, 4)
    assert loop.state is Lifecycle.FAULT and loop.status.overruns == 2 and ctl.calls == 2


def test_torque_rate_watchdog() -> None:
    ctl = FixedTorque(tau=0.0)
    loop, arm = _loop(ctl, tau_rate_max=(300.0,) * 7)  # 0.1 Nm per cycle
    loop.enable()
    arm.send_state()
    loop.run_cycle()
    ctl.tau = 1.0  # a 1 Nm step
    arm.send_state()
    loop.run_cycle()
    assert loop.state is Lifecycle.FAULT and "torque-rate" in (loop.status.last_fault or "")
    assert len(_enabled(arm.answers())) == 1


@pytest.mark.parametrize(
    ("tau", "exceeds"),
    [([0.1] * 7, False), ([0.0] * 6 + [-0.1], False), ([0.0] * 6 + [0.10001], True)]
    + [([0.0] * 3 + [bad] + [0.0] * 3, True) for bad in (math.nan, math.inf)],
)
def test_torque_step_check_at_the_limit_and_on_non_numbers(tau: list[float], exceeds: bool) -> None:
    """A step equal to the limit passes, beyond it or not a number trips the watchdog."""
    from meshimp.bridge.service import _second_line

    step, tau_max = np.full(7, 0.1), np.full(7, 1e3)  # (inf is clamped, then a step)
    result = _second_line(np.array(tau), np.zeros(7), step, tau_max, np.zeros(7))
    assert (result < 0) is exceeds


def test_telemetry_is_bounded_and_counts_drops() -> None:
    ours, theirs = InprocTransport.pair()
    ring = TelemetryRing(2)
    loop = ServiceLoop(ours, FixedTorque(), RATE, telemetry=ring)  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    try:
        _cycles(loop, arm, 5)
        kept = ring.take()
    finally:
        ring.close()
    assert [record(r)["seq"] for r in kept] == [0, 1] and loop.status.telemetry_drops == 3
    snap = loop.snapshot()
    assert snap["state"] == "active" and snap["cycles"] == 5 and snap["counters"]["sent"] >= 5


def test_realtime_settings_report_what_is_not_permitted() -> None:
    from meshimp.realtime import apply
    from meshimp.schema import RealtimeConfig

    problems = apply(RealtimeConfig(cpus=(9999,)))
    assert (
        len(problems) == 1 and "realtime.cpus [9999]" in problems[0] and "CPUs here" in problems[0]
    )
    assert apply(RealtimeConfig()) == []


def _commands(answers: list[tuple[int, object]]) -> list[int]:
    return [a[0] for fid, a in answers if fid == P.LIFECYCLE_ID]  # type: ignore[index]


def test_active_only_once_the_arm_reports_enabled_and_enable_is_repeated() -> None:
    ctl = FixedTorque()
    loop, arm = _loop(ctl)
    arm.status = P.STATUS_BRAKED  # the first enable frame was lost, say
    loop.enable()
    answers = []
    for _ in range(61):
        arm.send_state()
        loop.run_cycle()
        answers += arm.answers()
    assert loop.state is Lifecycle.INACTIVE and ctl.restarts == 0 and not _enabled(answers)
    assert _commands(answers) == [P.CMD_ENABLE] * 3  # 1 + one per 10 ms (30 cycles)
    arm.status = P.STATUS_ENABLED
    arm.send_state()
    loop.run_cycle()
    assert loop.state is Lifecycle.ACTIVE and len(_enabled(arm.answers())) == 1


def test_an_arm_that_does_not_enable_faults_after_the_timeout() -> None:
    loop, arm = _loop(FixedTorque(), enable_timeout=0.01)
    arm.status = P.STATUS_BRAKED | P.STATUS_WATCHDOG
    loop.enable()
    _cycles(loop, arm, 31)  # the command with the first, then 30 cycles of 0.01 s
    assert loop.state is Lifecycle.INACTIVE
    arm.send_state()
    loop.run_cycle()
    assert loop.state is Lifecycle.FAULT
    assert loop.status.last_fault == (
        "the arm did not enable within 0.01 s: status 0x12 (braked, drive watchdog)"
    )
    assert _commands(arm.answers())[-1] == P.CMD_BRAKE


def test_the_arm_leaving_the_enabled_state_faults_and_no_torque_follows() -> None:
    loop, arm = _active()
    arm.status = P.STATUS_ESTOP
    _cycles(loop, arm, 3)
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and not _enabled(answers)
    assert loop.status.last_fault == "the arm left the enabled state: status 0x04 (e-stop)"
    assert sum(fid == P.TORQUE_ID for fid, _ in answers) == 3  # zero torque, flag clear


def test_a_duplicate_queued_behind_its_original_is_a_duplicate_not_a_newer_state() -> None:
    loop, arm = _loop(FixedTorque())
    arm.send_state(seq=7)
    arm.send_state(seq=7)
    arm.send_state(seq=8)  # newer: the one acted on; 7 was stale by then
    loop.run_cycle()
    answers = [a for fid, a in arm.answers() if fid == P.TORQUE_ID]
    assert [a.seq for a in answers] == [8]  # type: ignore[attr-defined]
    assert (loop.status.duplicates, loop.status.stale) == (1, 1)


def test_a_late_duplicate_of_an_answered_state_is_a_duplicate_not_stale() -> None:
    loop, arm = _loop(FixedTorque())
    arm.send_state(seq=3)
    loop.run_cycle()
    arm.send_state(seq=3)  # its copy arrives after the answer...
    arm.send_state(seq=4)  # ...with the next state right behind it
    loop.run_cycle()
    answers = [a for fid, a in arm.answers() if fid == P.TORQUE_ID]
    assert [a.seq for a in answers] == [3, 4]  # type: ignore[attr-defined]
    assert (loop.status.duplicates, loop.status.stale) == (1, 0)


class Tripwire:
    """A monitor that trips at a given call and records what it saw."""

    name = "tripwire"

    def __init__(self, trip_at: int) -> None:
        self.trip_at, self.seen = trip_at, []

    def check(self, state: JointState, t: float) -> str | None:
        self.seen.append(t)
        return "tripped" if len(self.seen) >= self.trip_at else None


def test_a_monitor_is_consulted_each_active_cycle_before_the_controller_and_faults() -> None:
    ctl = FixedTorque()
    ours, theirs = InprocTransport.pair()
    wire = Tripwire(trip_at=3)
    loop = ServiceLoop(ours, ctl, RATE, monitors=[wire])  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    arm.send_state()
    loop.run_cycle()  # INACTIVE: consulted in the shadow (warm), its reason not counted
    assert len(wire.seen) == 1 and loop.state is Lifecycle.INACTIVE
    wire.seen.clear()
    loop.enable()
    _cycles(loop, arm, 5)
    answers = arm.answers()
    assert len(wire.seen) == 3 and loop.state is Lifecycle.FAULT
    assert loop.status.last_fault == "tripwire: tripped"
    # the tripping cycle's state never reached the controller: 1 shadow + 2 ACTIVE
    assert ctl.calls == 3 and len(_enabled(answers)) == 2


def test_a_monitor_s_reason_while_inactive_does_not_fault() -> None:
    ours, theirs = InprocTransport.pair()
    wire = Tripwire(trip_at=1)
    loop = ServiceLoop(ours, FixedTorque(), RATE, monitors=[wire])  # type: ignore[arg-type]
    loop.configure()
    _cycles(loop, Arm(theirs), 3)
    assert len(wire.seen) == 3 and loop.state is Lifecycle.INACTIVE


class Raising:
    """A monitor with a bug: it raises at every call."""

    name = "buggy"

    def check(self, state: JointState, t: float) -> str | None:
        raise ValueError("no surface point")


def test_a_monitor_that_raises_is_ignored_in_the_shadow_and_faults_while_active() -> None:
    """Not the end of the loop (its exception out of run_cycle ended meshimp run): in
    the shadow it is a reason like any, not counted; while ACTIVE a FAULT that brakes."""
    loop, _ = _shadow_then_active(FixedTorque(), [Raising()])
    assert loop.status.last_fault == "buggy: raised ValueError: no surface point"


def _shadow_then_active(
    ctl: FixedTorque, monitors: list[object] | None = None
) -> tuple[ServiceLoop, list[tuple[int, object]]]:
    """Three states in the shadow (INACTIVE, the controller run on each), then enable
    and two more: a FAULT that brakes, no enabled torque. The loop and its answers."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, ctl, RATE, monitors=monitors or [])  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.INACTIVE and ctl.calls == 3, loop.status
    loop.enable()
    _cycles(loop, arm, 2)
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and not _enabled(answers), loop.status
    assert _commands(answers)[-1] == P.CMD_BRAKE
    return loop, answers


class RaisingController(FixedTorque):
    """A controller whose update raises (a law's bug, or what its libraries raise on a
    sensor's garbage: red team helper-85's biased F/T drove the stiffness estimate below
    zero, and ``distance_for_force`` raised out of ``meshimp run``, a traceback)."""

    def update(self, state: JointState, t: float) -> TorqueCommand:
        self.calls += 1
        raise ValueError("k_d and k_object must be > 0 N/m")


def test_a_controller_that_raises_is_ignored_in_the_shadow_and_faults_while_active() -> None:
    loop, _ = _shadow_then_active(RaisingController())
    assert loop.status.last_fault == (
        "controller: raised ValueError: k_d and k_object must be > 0 N/m"
    ), loop.status


class WrongCommand(FixedTorque):
    """A controller whose command is not 7 torques (red team helper-87: 9 wrote past
    the second line's arrays and corrupted the heap, 3 left joints 4-7 on the last
    command) or no command at all (an AttributeError out of run_cycle)."""

    def __init__(self, returns: object) -> None:
        super().__init__()
        self.returns = returns

    def update(self, state: JointState, t: float) -> TorqueCommand:
        self.calls += 1
        return self.returns  # type: ignore[return-value]


@pytest.mark.parametrize(
    ("returns", "says"),
    [
        (TorqueCommand(np.full(9, 0.1), None, np.zeros(5), np.zeros(5)), "returned (9,)"),
        (TorqueCommand(np.full(3, 0.1), None, np.zeros(5), np.zeros(5)), "returned (3,)"),
        (None, "returned NoneType"),
    ],
    ids=["nine", "three", "none"],
)
def test_a_controller_whose_command_is_not_seven_torques_faults(returns: object, says: str) -> None:
    loop, _ = _shadow_then_active(WrongCommand(returns))
    assert loop.status.last_fault == f"controller: {says}, not a command of 7 torques"


def test_enable_is_sent_from_the_loop_once_it_reads_states() -> None:
    """``enable()`` before the loop runs (``meshimp run --enable``) sends nothing: the
    drives' watchdog starts when they enable, so the command goes out with the answer
    to the first state, when the loop reads states in step and its caches are warm."""
    loop, arm = _loop(FixedTorque())
    arm.status = P.STATUS_BRAKED
    loop.enable()
    assert _commands(arm.answers()) == []
    arm.send_state()
    loop.run_cycle()
    assert _commands(arm.answers()) == [P.CMD_ENABLE]


def _silence(loop: ServiceLoop, seconds: float) -> None:
    """The loop runs while the arm sends nothing for ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        loop.run_cycle()


@pytest.mark.parametrize("status", [P.STATUS_BRAKED, P.STATUS_ENABLED], ids=["braked", "enabled"])
@pytest.mark.parametrize("seen", [False, True], ids=["never-seen", "gone-silent"])
def test_an_enable_request_to_a_silent_arm_expires_and_nothing_moves_when_it_appears(
    status: int, seen: bool
) -> None:
    """The operator's ``enable`` while no state comes (the arm off, or gone silent)
    expires after ``enable_timeout`` of wall-clock: when the arm powers up later, with
    its drives ready to enable or already enabled, it gets no enable command and no
    controller torque. Not a FAULT: nothing was commanded; the reason is the status's."""
    loop, arm = _loop(FixedTorque(), enable_timeout=0.01)
    if seen:
        _cycles(loop, arm, 3)
    loop.enable()
    _silence(loop, 0.06)  # more than one STOP_SLICE: the wait for states gave back
    snap = loop.snapshot()
    assert snap["state"] == "inactive" and snap["faults"] == 0
    assert snap["last_fault"] == (
        "enable request expired: no state from the arm within 0.01 s of it "
        "(watchdog.enable_timeout); nothing was sent, the service stays inactive"
    )
    assert gc.get_freeze_count() == 0  # (enable's freeze undone, as by disable)
    arm.status = status
    arm.answers()
    _cycles(loop, arm, 40)  # past the first state and a resend of the enable command
    answers = arm.answers()
    assert loop.state is Lifecycle.INACTIVE and P.CMD_ENABLE not in _commands(answers)
    assert not _enabled(answers) and loop.status.faults == 0
    loop.enable()  # asked again, with the arm there: the handshake as always
    arm.status = P.STATUS_ENABLED
    _cycles(loop, arm, 1)
    assert loop.state is Lifecycle.ACTIVE and len(_enabled(arm.answers())) == 1


@pytest.mark.parametrize("status", [P.STATUS_BRAKED, P.STATUS_ENABLED], ids=["braked", "enabled"])
def test_an_enable_request_expires_at_a_state_that_comes_after_its_timeout(status: int) -> None:
    """However the loop was held up (no cycle ran while the arm was silent), a first
    state after ``enable_timeout`` finds the request expired."""
    loop, arm = _loop(FixedTorque(), enable_timeout=0.01)
    loop.enable()
    time.sleep(0.02)
    arm.status = status
    _cycles(loop, arm, 3)
    answers = arm.answers()
    assert loop.state is Lifecycle.INACTIVE and _commands(answers) == []
    assert not _enabled(answers)
    assert "enable request expired" in str(loop.status.last_fault)


@pytest.mark.parametrize(
    ("timeout", "wait_for_arm"), [(1.0, False), (0.01, True)], ids=["shorter", "wait-for-arm"]
)
def test_an_enable_request_survives_a_silence_shorter_than_its_timeout_or_waits(
    timeout: float, wait_for_arm: bool
) -> None:
    """A silence shorter than ``enable_timeout`` leaves the request as it was; with
    ``wait_for_arm`` (``meshimp run --enable``, a unit started with the arm) it waits
    for the arm's first state however late it comes. The handshake runs from there."""
    loop, arm = _loop(FixedTorque(), enable_timeout=timeout)
    arm.status = P.STATUS_BRAKED
    loop.enable(wait_for_arm)
    _silence(loop, 0.06)
    _cycles(loop, arm, 1)
    assert _commands(arm.answers()) == [P.CMD_ENABLE]
    arm.status = P.STATUS_ENABLED
    _cycles(loop, arm, 1)
    assert loop.state is Lifecycle.ACTIVE and loop.status.last_fault is None


# -- issue 15: the state watchdog and the frame stream --------------------------------


def _corrupt(arm: Arm) -> None:
    """The arm's next state, with one bit of its payload flipped (the CRC fails)."""
    st = P.ArmState(arm.seq % 256, arm.status, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6))
    good = bytearray(P.encode_state(st))
    good[10] ^= 0x01
    arm.send_state(data=bytes(good))


def _active(controller: FixedTorque | None = None, **limits: object) -> tuple[ServiceLoop, Arm]:
    loop, arm = _loop(controller or FixedTorque(), **limits)
    loop.enable()
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE
    arm.answers()
    return loop, arm


def test_corrupted_states_are_missed_cycles_and_fault_at_the_limit() -> None:
    # a long wait: the misses counted here are the corrupt frames, not timeouts
    loop, arm = _active(missed_cycles=3, wait_factor=300.0)
    faulted_at = None
    for i in range(10):
        _corrupt(arm)
        loop.run_cycle()
        if faulted_at is None and loop.state is Lifecycle.FAULT:
            faulted_at = i + 1
    arm.send_state()
    loop.run_cycle()
    assert faulted_at == 3 and loop.status.bad_frames == 10 and loop.status.missed >= 3
    assert "undecodable state frame" in (loop.status.last_fault or "")
    assert not _enabled(arm.answers())


def test_255_corrupted_states_do_not_alias_into_a_duplicate_and_resume_control() -> None:
    loop, arm = _active(missed_cycles=100, wait_factor=300.0)  # the largest limit allowed
    for _ in range(255):
        _corrupt(arm)
        loop.run_cycle()
    arm.send_state()  # its seq equals the last good one's, mod 256
    loop.run_cycle()
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and "100 consecutive" in (loop.status.last_fault or "")
    assert not _enabled(answers)


def test_after_255_corrupted_states_the_next_good_one_is_not_a_duplicate() -> None:
    loop, arm = _loop(FixedTorque(), wait_factor=300.0)  # INACTIVE: reading states
    arm.send_state()
    loop.run_cycle()
    for _ in range(255):
        _corrupt(arm)
        loop.run_cycle()
    arm.answers()
    arm.send_state()  # seq aliases the first state's
    loop.run_cycle()
    torques = [a for fid, a in arm.answers() if fid == P.TORQUE_ID]
    assert [a.seq for a in torques] == [0] and loop.status.duplicates == 0  # type: ignore[attr-defined]
    # no wait ran out: none of the misses is late, though past SEQ_AMBIGUOUS the gap
    # says nothing of them (the soak's accounting needs lost + stale + late <= missed)
    s = loop.status
    assert (s.missed, s.bad_frames, s.timeouts, s.late) == (255, 255, 0, 0)


def test_duplicates_past_their_limit_fault() -> None:
    loop, arm = _active(duplicate_cycles=3, wait_factor=300.0)
    last = arm.seq - 1
    for i in range(3):
        arm.send_state(seq=last)
        loop.run_cycle()
        assert (loop.state is Lifecycle.FAULT) == (i == 2)
    assert loop.status.duplicates == 3 and "3 consecutive duplicate" in str(loop.status.last_fault)
    assert not _enabled(arm.answers())


def test_out_of_order_states_past_their_limit_fault() -> None:
    loop, arm = _active(out_of_order_cycles=2, wait_factor=300.0)
    for i in range(2):
        arm.send_state(seq=arm.seq - 3)
        loop.run_cycle()
        assert (loop.state is Lifecycle.FAULT) == (i == 1)
    assert loop.status.out_of_order == 2 and "out-of-order" in str(loop.status.last_fault)


def test_a_new_state_between_duplicates_restarts_their_count() -> None:
    loop, arm = _active(duplicate_cycles=2, wait_factor=300.0)
    for _ in range(5):
        arm.send_state(seq=arm.seq - 1)  # a copy of the state just answered
        arm.seq -= 1  # (a copy on the way, not a state in its place: none lost)
        loop.run_cycle()
        arm.send_state()
        loop.run_cycle()
    assert loop.state is Lifecycle.ACTIVE and loop.status.duplicates == 5


def _heartbeat(arm: Arm, status: int = P.STATUS_ENABLED, code: int = 0) -> None:
    arm.beats = getattr(arm, "beats", 0) + 1
    arm.end.send(P.HEARTBEAT_ID, P.encode_small(P.HEARTBEAT_ID, status, code, arm.beats % 256))


def test_missing_heartbeats_past_their_limit_fault_while_states_flow() -> None:
    loop, arm = _active(heartbeat_timeout=0.02)  # 60 cycles at 3 kHz
    for k in range(400):
        if k < 90 and k % 30 == 0:  # 100 Hz, then the heartbeat stops
            _heartbeat(arm)
        arm.send_state()
        loop.run_cycle()
        if loop.state is Lifecycle.FAULT:
            break
    # the last heartbeat came before state 60; 60 cycles later is 120
    assert loop.state is Lifecycle.FAULT and 118 <= k <= 122, k
    assert "no heartbeat from the arm for" in str(loop.status.last_fault)


@pytest.mark.parametrize(
    ("status", "code", "named"),
    [
        (P.STATUS_ENABLED | P.STATUS_ESTOP, 0, "e-stop"),
        (P.STATUS_ENABLED | P.STATUS_DRIVE_FAULT, 0, "drive fault"),
        (P.STATUS_ENABLED, 0x2310, "fault code 0x2310"),
        (P.STATUS_ENABLED | P.STATUS_WATCHDOG, 0, "drive watchdog"),
    ],
)
def test_a_heartbeat_reporting_a_fault_while_active_faults_at_once(
    status: int, code: int, named: str
) -> None:
    loop, arm = _active()
    _heartbeat(arm, status, code)  # the state frames still say all is well
    arm.send_state()
    loop.run_cycle()
    arm.send_state()
    loop.run_cycle()
    assert loop.state is Lifecycle.FAULT and named in str(loop.status.last_fault)
    assert str(loop.status.last_fault).startswith("heartbeat: ")
    assert not _enabled(arm.answers())


def test_a_heartbeat_reporting_a_fault_while_inactive_does_not_fault() -> None:
    loop, arm = _loop(FixedTorque())
    _heartbeat(arm, P.STATUS_BRAKED | P.STATUS_ESTOP, 7)
    arm.send_state()
    loop.run_cycle()
    assert loop.state is Lifecycle.INACTIVE and loop.status.heartbeats == 1


class HeartbeatsOnly(InprocTransport):
    """A link on which only heartbeats arrive (one every 0.5 ms), never a state."""

    def __init__(self, *args: object) -> None:
        super().__init__(*args)  # type: ignore[arg-type]
        self.beats = 0
        self.flood = False

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        frame = super()._recv_raw(0.0)
        if frame is not None or not self.flood:
            return frame if frame is not None else super()._recv_raw(timeout)
        time.sleep(min(timeout, 0.0005))
        if timeout < 0.0005:
            return None
        self.beats += 1
        return P.HEARTBEAT_ID, P.encode_small(P.HEARTBEAT_ID, P.STATUS_ENABLED, 0, self.beats % 256)


def test_heartbeats_do_not_feed_the_state_watchdog() -> None:
    a, b = InprocTransport.pair()
    ours = HeartbeatsOnly(a._inbox, a._outbox)
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits(wait_factor=30.0))  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(b)
    loop.enable()
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE
    ours.flood = True
    end = time.monotonic() + 0.2  # 20 waits of 10 ms; 3 missed cycles FAULT
    while time.monotonic() < end and loop.state is Lifecycle.ACTIVE:
        loop.run_cycle()
    assert ours.beats >= 10, ours.beats  # several heartbeats within each 10 ms wait
    assert loop.state is Lifecycle.FAULT and "no state frame" in str(loop.status.last_fault)


class RecordingWaits(InprocTransport):
    def __init__(self, *args: object) -> None:
        super().__init__(*args)  # type: ignore[arg-type]
        self.waits: list[float] = []

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        self.waits.append(timeout)
        return super()._recv_raw(timeout)


def test_no_wait_outlasts_the_stop_slice_whatever_the_wait_settings() -> None:
    """meshimp run checks its stop flag (SIGTERM) after every run_cycle: no cycle may
    block longer than max(one period, the 50 ms slice), however long the state wait."""
    a, _b = InprocTransport.pair()
    ours = RecordingWaits(a._inbox, a._outbox)
    loop = ServiceLoop(ours, FixedTorque(), 100.0, WatchdogLimits(wait_factor=100.0))  # type: ignore[arg-type]
    loop.configure()
    loop.run_cycle()  # no state: the 1 s wait is cut into what the slice allows
    assert ours.waits and max(ours.waits) <= 0.05 + 1e-9, ours.waits


# -- issue 15: torque limits that hold from the first cycle ----------------------------


def test_the_first_active_command_is_rate_checked_against_the_measured_torque() -> None:
    loop, arm = _loop(FixedTorque(tau=300.0))
    loop.enable()
    arm.send_state()
    loop.run_cycle()
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and "torque-rate" in str(loop.status.last_fault)
    assert not _enabled(answers)


def test_the_first_active_command_is_checked_against_the_hold_torque_when_given() -> None:
    ours, theirs = InprocTransport.pair()
    held = np.full(7, 20.0)  # the model's gravity torque, say
    for tau, ok in ((20.2, True), (0.0, False)):
        ours, theirs = InprocTransport.pair()
        loop = ServiceLoop(ours, FixedTorque(tau=tau), RATE, hold_torque=lambda q: held)  # type: ignore[arg-type]
        loop.configure()
        arm = Arm(theirs)
        loop.enable()
        arm.send_state()
        loop.run_cycle()
        assert (loop.state is Lifecycle.ACTIVE) is ok, (tau, loop.status.last_fault)


class Ramp(FixedTorque):
    def update(self, state: JointState, t: float) -> TorqueCommand:
        cmd = super().update(state, t)
        return cmd._replace(tau=np.full(7, 0.1 * self.calls))


def test_the_bridge_clamps_every_command_to_its_own_absolute_limit() -> None:
    ctl = Ramp()
    loop, arm = _loop(ctl, tau_max=(1.0,) * 7)
    loop.enable()
    sent = []
    for _ in range(30):  # the controller's torque passes 1 Nm after 10 cycles
        arm.send_state()
        loop.run_cycle()
        sent += [a.tau for a in _enabled(arm.answers())]
    assert loop.state is Lifecycle.ACTIVE and len(sent) == 30 and ctl.calls == 30
    assert np.abs(np.array(sent)).max() == pytest.approx(1.0)
    assert loop.status.clamped == 20  # 1.1 Nm and up


# -- issue 15 section 6: a late state is not a missed one ------------------------------


class VirtualLink(Transport):
    """The service's end of a link on a virtual clock (the service's ``_now`` and the
    transport's ``time``): each state arrives at the time the test gives it, a wait
    moves it on."""

    def __init__(self) -> None:
        super().__init__()
        self.now = 0.0
        self.due: list[tuple[float, int]] = []  # (arrival time, seq), in order

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        if self.due and self.due[0][0] <= self.now + timeout:
            t, seq = self.due.pop(0)
            self.now = max(self.now, t)
            st = P.ArmState(seq, P.STATUS_ENABLED, *[np.zeros(7)] * 3, np.zeros(6))
            return P.STATE_ID, P.encode_state(st)
        self.now += timeout
        return None

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        pass


def _virtual(arrivals: list[float], monkeypatch: pytest.MonkeyPatch) -> ServiceLoop:
    """An ACTIVE loop at 3 kHz (deployed limits: wait_factor 1, 3 missed cycles) fed
    states 0, 1, ... at ``arrivals`` (in periods), run until they are used up."""
    from meshimp.bridge import service, transport

    link = VirtualLink()
    monkeypatch.setattr(service, "_now", link.monotonic)
    monkeypatch.setattr(transport, "time", link)  # (Transport.recv's own deadline)
    link.due = [(t / RATE, k % 256) for k, t in enumerate(arrivals)]
    loop = ServiceLoop(link, FixedTorque(), RATE)
    loop.configure()
    loop.enable()
    while link.due:
        loop.run_cycle()
    return loop


def test_a_state_late_within_its_window_is_not_a_missed_cycle(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A state is due a period after the last valid one and missed once a wait_factor
    period has passed since it was due without it: one half a period late is answered
    and not counted (it was counted a miss when the window ran from the last state)."""
    on_time = [float(k) for k in range(10)]
    loop = _virtual([*on_time[:5], 5.5, 6.4, *on_time[7:]], monkeypatch)
    assert loop.state is Lifecycle.ACTIVE and loop.status.cycles == 10
    assert loop.status.missed == 0 and loop.status.timeouts == 0


def test_missed_cycles_are_periods_since_the_last_valid_state(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Past its window a late state is a miss (its answer is too late for the arm); the
    FAULT comes when missed_cycles states in a row have not come within their windows:
    3 at 3 kHz, 4 periods after the last valid state."""
    loop = _virtual([0.0, 1.0, 2.0, 4.5, 5.0], monkeypatch)  # state 3 a period and a half late
    assert loop.state is Lifecycle.ACTIVE and (loop.status.missed, loop.status.timeouts) == (1, 1)
    assert loop.status.late == 1  # the miss was a wait that ran out: state 3 then came
    loop = _virtual([0.0, 1.0, 2.0, 5.9], monkeypatch)  # within 4 periods of state 2
    assert loop.state is Lifecycle.ACTIVE and loop.status.missed == 2 and loop.status.late == 2
    loop = _virtual([0.0, 1.0, 2.0, 6.1], monkeypatch)
    assert loop.state is Lifecycle.FAULT and "3 consecutive cycles" in str(loop.status.last_fault)


# -- the limits hold on the wire: what the arm decodes, not the float before rounding --


class RampAtTheLimit(FixedTorque):
    """From the hold torque, each joint's torque ramps at exactly the bridge's rate
    (``sign`` its direction) through values off the wire's 0.01 Nm grid, into the
    clamp on the joints that reach it."""

    def __init__(self, hold: np.ndarray, step: np.ndarray, sign: np.ndarray) -> None:
        super().__init__()
        self.hold, self.step, self.sign, self.n = hold, step, sign, 0

    def restart(self) -> None:
        super().restart()
        self.n = 0

    def update(self, state: JointState, t: float) -> TorqueCommand:
        cmd = super().update(state, t)
        self.n += 1
        return cmd._replace(tau=self.hold + self.sign * self.n * self.step)


def test_the_torques_the_arm_decodes_keep_the_rate_limit_and_the_clamp() -> None:
    """A controller ramping at exactly watchdog.tau_rate_max from a hold torque off the
    0.01 Nm grid, against clamps off it: every step between the torques the arm decodes
    (the first from the hold torque) is within tau_rate_max a period and every torque
    within tau_max (rounding each command to the nearest quantum gave steps of 0.34 Nm
    against 0.3333 and 5.01 Nm against a 5.007 clamp), and the loop stays ACTIVE; the
    torques follow the ramp as closely as the grid lets them."""
    rate = np.array([1000.0, 1000.0, 999.9, 500.0, 123.4, 1000.0, 30.03])  # Nm/s
    tau_max = np.array([5.007, 5.007, 40.0, 40.0, 2.3456, 40.0, 40.0])
    hold = np.array([0.123, -0.0456, 1.0037, 0.5, -2.0049, 0.0, 3.33333])
    sign = np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0])
    step = rate / RATE
    ctl = RampAtTheLimit(hold, step, sign)
    ours, theirs = InprocTransport.pair()
    limits = WatchdogLimits(tau_max=tuple(tau_max), tau_rate_max=tuple(rate))
    loop = ServiceLoop(ours, ctl, RATE, limits, hold_torque=lambda q: hold)  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    loop.enable()
    cycles = 60  # joints 1 and 2 reach their clamp after 15
    _cycles(loop, arm, cycles)
    got = np.array([f.tau for f in _enabled(arm.answers())])
    assert loop.state is Lifecycle.ACTIVE, loop.status.last_fault
    assert got.shape == (cycles, 7)
    tol = 1e-9  # Nm: far below a quantum, the float rounding of the limits themselves
    steps = np.abs(np.diff(np.vstack([hold, got]), axis=0))
    assert (steps <= step + tol).all(), (steps.max(axis=0), step)
    assert (np.abs(got) <= tau_max + tol).all(), np.abs(got).max(axis=0)
    # what the ramp asked for, clamped; the first torque lags it by less than a quantum
    # (the grid's last value within a step of the hold torque), and each cycle adds at
    # most the shortfall of the grid's largest step within the limit
    n = np.arange(1, cycles + 1)[:, None]
    asked = np.clip(hold + sign * n * step, -tau_max, tau_max)
    q = P.TAU_QUANTUM
    shortfall = step - np.floor(step / q + 1e-9) * q
    assert (np.abs(got - asked) <= q + n * shortfall).all()
    reached = np.abs(got[-1, :2])  # the clamped joints end at the grid's largest value
    assert reached == pytest.approx(np.floor(tau_max[:2] / q) * q)


def test_a_rate_limit_below_one_quantum_a_cycle_is_refused() -> None:
    """Below 0.01 Nm a cycle no torque on the wire could step within the limit: the
    second line would hold the first command for ever; 30 Nm/s at 3 kHz is one quantum."""
    ours, _ = InprocTransport.pair()
    rate = (1000.0,) * 6 + (29.0,)
    with pytest.raises(ValueError, match=r"joint index\(es\) \[6\].*allowed: >= 30 Nm/s"):
        ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits(tau_rate_max=rate))  # type: ignore[arg-type]
    ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits(tau_rate_max=(30.0,) * 7))  # type: ignore[arg-type]


# -- red team: the enable request's bounds against floods, silences and stalls --------


def test_an_enable_flood_does_not_restart_the_arms_enable_timeout() -> None:
    """``ctl enable`` repeated faster than ``enable_timeout`` to an arm that never
    enables: the request already told the arm (its enable command went out), so a repeat
    is the same request and its timeout runs on; the loop FAULTs as for one request."""
    loop, arm = _loop(FixedTorque(), enable_timeout=0.01)  # 30 cycles of arm time
    arm.status = P.STATUS_BRAKED | P.STATUS_WATCHDOG
    for _ in range(10):
        if loop.state is Lifecycle.INACTIVE:
            loop.enable()
        _cycles(loop, arm, 10)
    assert loop.state is Lifecycle.FAULT
    assert str(loop.status.last_fault).startswith("the arm did not enable within 0.01 s")


def test_an_operators_enable_does_not_cut_short_the_wait_of_run_enable() -> None:
    """``meshimp run --enable`` waits for the arm however late; an operator's ``ctl
    enable`` meanwhile (the arm still off) is the same request: it does not replace the
    standing wait with its own expiry."""
    loop, arm = _loop(FixedTorque(), enable_timeout=0.01)
    loop.enable(wait_for_arm=True)
    loop.enable()
    _silence(loop, 0.06)
    arm.status = P.STATUS_BRAKED
    _cycles(loop, arm, 1)
    assert _commands(arm.answers()) == [P.CMD_ENABLE], loop.status.last_fault
    arm.status = P.STATUS_ENABLED
    _cycles(loop, arm, 1)
    assert loop.state is Lifecycle.ACTIVE


@pytest.mark.parametrize("loop_runs", [True, False], ids=["arm-silent", "loop-stopped"])
def test_the_enable_handshake_ends_within_its_timeout_of_wall_clock(loop_runs: bool) -> None:
    """After the enable command went out (with the answer to the arm's first state), the
    arm went silent (its clock, arm time, stops with it) or the service was stopped
    (SIGSTOP, states queued meanwhile): after a silence longer than ``enable_timeout``
    of wall-clock the loop FAULTs and brakes, and a state reporting the drives enabled
    then, late or stale, gets no controller torque, nor after a reset without a new
    enable."""
    loop, arm = _loop(FixedTorque(), enable_timeout=0.02)
    arm.status = P.STATUS_BRAKED
    loop.enable()
    _cycles(loop, arm, 1)
    assert _commands(arm.answers()) == [P.CMD_ENABLE]
    if loop_runs:
        _silence(loop, 0.08)
    else:
        time.sleep(0.08)
    arm.status = P.STATUS_ENABLED
    _cycles(loop, arm, 5)
    answers = arm.answers()
    assert loop.state is Lifecycle.FAULT and not _enabled(answers)
    assert loop.status.last_fault == (
        "the arm did not enable: no state for more than 0.02 s of wall-clock after the "
        "enable command"
    )
    assert P.CMD_BRAKE in _commands(answers)
    loop.reset()
    _cycles(loop, arm, 5)
    assert loop.state is Lifecycle.INACTIVE and not _enabled(arm.answers())
