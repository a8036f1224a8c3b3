"""Red team s17: states that pass the CRC but cannot be the arm's (an encoder glitch, a
bit flip the CRC misses, joints in the wrong order, another arm's state): q outside the
robot model's ranges, q jumping between consecutive states faster than the joints can
move, absurd velocities or measured torques. The service must compute no torque from
them: each is refused like an undecodable frame (no answer, ``bad_frames`` and
``implausible``, a missed cycle) and FAULTs at the state watchdog's run limit, naming
the joint; a glitch among good states costs one cycle, not the scan.

Two tiers: the loop over the in-process transport with the MIRO model's limits, exact to
the cycle; and ``meshimp run`` (the real controller, which hands the loop its robot
model) as its own process over UDP, with this process as a lockstep arm crafting its
states."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import (
    DQ_FACTOR,
    Q_MARGIN,
    TAU_FACTOR,
    Lifecycle,
    ServiceLoop,
    StateLimits,
    WatchdogLimits,
)
from meshimp.bridge.transport import open_link
from meshimp.control.robot import RobotModel
from meshimp.schema import load
from tests.test_hil import config  # noqa: F401 - the fixture
from tests.test_service import RATE, FixedTorque
from tests.test_service import _enabled as _enabled_answers

ROOT = Path(__file__).resolve().parents[1]
ROBOT = RobotModel(ROOT / "config/robots/miro.xml")
LIMITS = StateLimits.of(ROBOT)
Q0 = np.array((0.0, 0.5, 0.0, 1.7, 0.0, 0.9, 0.0))  # the emulator's start pose
ZERO = np.zeros(7)
# a window of a second (the longest allowed) for the tests that run hundreds of cycles:
# a test process descheduled for SEQ_AMBIGUOUS periods (43 ms at 3 kHz) on a loaded
# machine would otherwise FAULT them on the clock, which is not under test here
SLOW = RATE


def _with(base: np.ndarray, joint: int, value: float) -> np.ndarray:
    """``base`` with joint ``joint`` (1-based) at ``value``."""
    out = base.copy()
    out[joint - 1] = value
    return out


class Arm:
    """The arm side of an in-process link: states with the q, dq, tau given."""

    def __init__(self, end: InprocTransport) -> None:
        self.end, self.seq, self.status = end, 0, P.STATUS_ENABLED

    def send(self, q: np.ndarray = Q0, dq: np.ndarray = ZERO, tau: np.ndarray = ZERO) -> int:
        seq = self.seq % 256
        st = P.ArmState(seq, self.status, q, dq, tau, np.zeros(6))
        self.end.send(P.STATE_ID, P.encode_state(st))
        self.seq += 1
        return seq

    def answers(self) -> list[tuple[int, object]]:
        out = []
        while (f := self.end.recv(0.0)) is not None:
            out.append((f[0], P.decode(*f)))
        return out


def _active(
    ctl: FixedTorque | None = None, limits: StateLimits | None = LIMITS, **watchdog: object
) -> tuple[ServiceLoop, Arm, FixedTorque]:
    """A loop with the MIRO model's state limits, ACTIVE after three good states. Its
    updates may take a second: nothing here is about overruns, and on a loaded machine
    three preempted updates in a row FAULTed a test of glitches (251 us > 111 us)."""
    ours, theirs = InprocTransport.pair()
    ctl = ctl or FixedTorque()
    watchdog = {"overrun_budget": 1.0, **watchdog}
    loop = ServiceLoop(
        ours,
        ctl,  # type: ignore[arg-type]
        RATE,
        WatchdogLimits(**watchdog),  # type: ignore[arg-type]
        state_limits=limits,
    )
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    for _ in range(3):
        arm.send()
        loop.run_cycle()
    assert loop.state is Lifecycle.ACTIVE, loop.status
    arm.answers()
    return loop, arm, ctl


def _step(loop: ServiceLoop, arm: Arm, q: np.ndarray = Q0, **kw: np.ndarray) -> list[int]:
    """One state, one cycle; the seqs of the torque frames answering it."""
    seq = arm.send(q, **kw)
    loop.run_cycle()
    return [a.seq for fid, a in arm.answers() if fid == P.TORQUE_ID and a.seq == seq]  # type: ignore[attr-defined]


# -- the loop, exact to the cycle ------------------------------------------------------


@pytest.mark.parametrize(
    ("joint", "value", "shown"),
    [(2, 2.2, "[-2.09, 2.09]"), (7, -3.1, "[-2.96, 2.96]"), (4, 3.9, "[-2.09, 2.09]")],
    ids=["pitch-just-past", "roll-below", "near-the-wire-s-end"],
)
def test_q_out_of_range_on_one_joint_is_refused_and_faults_at_the_run_limit(
    joint: int, value: float, shown: str
) -> None:
    """ACTIVE, the arm reports one joint outside the model's range by more than the
    margin, three states in a row (``missed_cycles`` 3): none answered, none given to the
    controller, each a bad frame and an implausible one; the FAULT at the third names
    the joint, the value and the range, and a brake request goes out."""
    loop, arm, ctl = _active()
    bad = _with(Q0, joint, value)
    answered = [_step(loop, arm, bad) for _ in range(3)]
    assert answered == [[], [], []], answered
    assert ctl.calls == 3, "the controller ran on an out-of-range state"
    s = loop.status
    assert (s.bad_frames, s.implausible) == (3, 3), s
    assert loop.state is Lifecycle.FAULT, s
    reason = str(s.last_fault)
    assert f"joint {joint} " in reason and f"{value:.3f} rad" in reason, reason
    assert shown in reason and "3 consecutive cycles without a valid state" in reason, reason


def test_a_value_within_the_margin_past_the_range_is_accepted() -> None:
    """A joint pressed into its stop (the emulator's soft limit gives 0.03 rad at full
    torque; an encoder's offset after homing): inside the margin, controlled."""
    loop, arm, _ = _active(wait_factor=SLOW)
    edge = _with(Q0, 2, 2.09 + 0.9 * Q_MARGIN)
    # (moved there at 0.9 x the rate the check lets pass)
    q, step = Q0.copy(), 0.9 * DQ_FACTOR * LIMITS.dq_max[1] / RATE
    while q[1] < edge[1]:
        q[1] = min(q[1] + step, edge[1])
        assert _step(loop, arm, q), loop.status
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible == 0, loop.status


def test_a_jump_of_a_radian_between_consecutive_states_is_refused() -> None:
    """Joint 4 from 1.7 to 0.7 rad in one period (inside its range): 3000 rad/s, not a
    motion; refused, and three of them FAULT naming the joint and the step."""
    loop, arm, ctl = _active()
    jumped = _with(Q0, 4, 0.7)
    assert [_step(loop, arm, jumped) for _ in range(3)] == [[], [], []]
    assert ctl.calls == 3 and loop.status.implausible == 3, loop.status
    reason = str(loop.status.last_fault)
    assert loop.state is Lifecycle.FAULT and "joint 4 " in reason and "1.000 rad" in reason, reason


@pytest.mark.parametrize("glitches", [1, 2])
def test_a_glitch_among_good_states_costs_its_cycles_and_control_goes_on(glitches: int) -> None:
    """One or two glitched states (a joint 1 rad off, or out of range) between good ones:
    the glitches unanswered, every good state after them controlled (the glitch did not
    become the reference the next good state is compared with), no FAULT."""
    loop, arm, ctl = _active()
    for bad in (_with(Q0, 4, 0.7), _with(Q0, 1, 3.5)):
        for _ in range(glitches):
            assert _step(loop, arm, bad) == []
        assert all(_step(loop, arm) for _ in range(10)), loop.status
    assert loop.state is Lifecycle.ACTIVE and loop.status.faults == 0, loop.status
    assert loop.status.implausible == 2 * glitches and ctl.calls == 3 + 20, loop.status


def test_a_stuck_jumped_value_faults_and_is_never_controlled() -> None:
    """A drive whose q jumps and stays there (a re-homed encoder, a swapped joint): each
    state is compared with the last accepted one, not the refused one before it, so the
    stuck value is never taken as a motion; FAULT at the run limit, naming the joint."""
    loop, arm, ctl = _active(missed_cycles=5)
    stuck = _with(Q0, 6, 0.2)
    assert [_step(loop, arm, stuck) for _ in range(5)] == [[]] * 5
    assert ctl.calls == 3 and loop.state is Lifecycle.FAULT, loop.status
    reason = str(loop.status.last_fault)
    assert "joint 6 " in reason and "5 consecutive cycles" in reason, reason
    _step(loop, arm, stuck)
    assert not _enabled_answers(arm.answers())


def test_a_moved_arm_faults_and_after_reset_is_controlled_from_where_it_is() -> None:
    """The arm really moved (its drive re-homed, or it was moved by hand while the
    stream was refused): the service FAULTs at the run limit instead of refusing for
    ever; a state after that run is taken as a first one (nothing to compare it with),
    so after reset and enable the service controls the arm where it now is."""
    loop, arm, ctl = _active()
    moved = _with(Q0, 3, 1.0)
    for _ in range(4):
        _step(loop, arm, moved)
    assert loop.state is Lifecycle.FAULT and loop.status.implausible == 3, loop.status
    loop.reset()
    loop.enable()
    for _ in range(3):
        _step(loop, arm, moved)
    assert loop.state is Lifecycle.ACTIVE, loop.status
    assert _step(loop, arm, moved) and loop.status.implausible == 3, loop.status


def test_the_first_state_out_of_range_is_refused_and_not_the_reference() -> None:
    """The very first state after start (no reference yet) is still range-checked:
    refused, not answered, not shadowed by the controller, the enable not sent; the
    good state after it is taken and enables."""
    ours, theirs = InprocTransport.pair()
    ctl = FixedTorque()
    loop = ServiceLoop(ours, ctl, RATE, state_limits=LIMITS)  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    assert _step(loop, arm, _with(Q0, 5, -3.05)) == []
    assert ctl.calls == 0 and loop.state is Lifecycle.INACTIVE, loop.status
    assert (loop.status.bad_frames, loop.status.implausible) == (1, 1), loop.status
    assert _step(loop, arm) and loop.state is Lifecycle.ACTIVE, loop.status


def test_a_first_state_is_taken_as_the_reference_wherever_it_lies_in_range() -> None:
    """No previous q to compare with (start, reset, a long gap): the first state is taken
    as it is (here it enables), the next ones compared with it."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, state_limits=LIMITS)  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    far = -Q0
    assert _step(loop, arm, far) and _step(loop, arm, far), loop.status
    assert loop.state is Lifecycle.ACTIVE, loop.status
    assert _step(loop, arm, Q0) == [] and loop.status.implausible == 1, loop.status


def test_inactive_without_an_enable_the_step_is_not_checked() -> None:
    """INACTIVE with no enable pending nothing is sent from a state, and the arm may be
    placed by hand or by a test (``ctl touch``): a step is no refusal there (the range
    still is), and the state after it is the reference when an enable comes."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, state_limits=LIMITS)  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    placed = _with(Q0, 1, 1.0)
    assert _step(loop, arm) and _step(loop, arm, placed), loop.status
    assert _step(loop, arm, _with(Q0, 1, 3.1)) == [], loop.status
    loop.enable()
    assert _step(loop, arm, placed) and loop.state is Lifecycle.ACTIVE, loop.status
    assert _step(loop, arm, Q0) == [] and loop.status.implausible == 2, loop.status


@pytest.mark.parametrize(
    ("field", "joint", "value", "limit"),
    [("dq", 1, 10.0, 2.0), ("dq", 7, -6.5, 3.0), ("tau", 7, 45.0, 20.0), ("tau", 1, -170.0, 80.0)],
    ids=["dq-j1", "dq-j7", "tau-j7", "tau-j1"],
)
def test_an_absurd_velocity_or_measured_torque_is_refused(
    field: str, joint: int, value: float, limit: float
) -> None:
    """|dq| beyond the joint's velocity limit times DQ_FACTOR, |tau| beyond its effort
    limit times TAU_FACTOR: refused, FAULT at the run limit naming joint and field."""
    loop, arm, ctl = _active()
    factor = DQ_FACTOR if field == "dq" else TAU_FACTOR
    assert abs(value) > factor * limit
    kw = {field: _with(ZERO, joint, value)}
    assert [_step(loop, arm, **kw) for _ in range(3)] == [[], [], []]
    assert ctl.calls == 3 and loop.state is Lifecycle.FAULT, loop.status
    reason = str(loop.status.last_fault)
    assert f"joint {joint} " in reason and f"{field} {value:.3f}" in reason, reason


def test_motion_at_the_velocity_limit_and_across_lost_states_is_accepted() -> None:
    """No false refusal: every joint moving at its velocity limit (dq reported, q
    stepping accordingly), at its measured torque limit, across a gap of 20 lost states,
    for 300 cycles: all controlled."""
    loop, arm, ctl = _active(missed_cycles=30, wait_factor=SLOW)
    q = Q0.copy()
    sign = np.where(Q0 > 0, -1.0, 1.0)  # (away from the nearer stop)
    for i in range(300):
        lost = 20 if i == 150 else 0
        arm.seq += lost
        q = q + sign * ROBOT.dq_max * (1 + lost) / RATE
        assert _step(loop, arm, q, dq=sign * ROBOT.dq_max, tau=ROBOT.tau_max), (i, loop.status)
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible == 0, loop.status


def test_after_a_run_of_undecodable_states_the_next_one_is_a_first() -> None:
    """Past the seq's horizon (SEQ_AMBIGUOUS missed cycles, INACTIVE, during the enable
    handshake: the drives not ready yet) nothing says how long the arm moved: the next
    state is taken as a first, wherever it lies in range, and enables."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, state_limits=LIMITS)  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    arm.status = P.STATUS_BRAKED
    assert _step(loop, arm) and loop.state is Lifecycle.INACTIVE, loop.status
    good = P.encode_state(P.ArmState(0, P.STATUS_ENABLED, Q0, ZERO, ZERO, np.zeros(6)))
    for _ in range(200):
        arm.end.send(P.STATE_ID, good[:-1] + bytes([good[-1] ^ 1]))
        loop.run_cycle()
    arm.status = P.STATUS_ENABLED
    assert _step(loop, arm, _with(Q0, 1, 2.0)) and loop.state is Lifecycle.ACTIVE, loop.status


def test_a_loop_without_a_robot_model_checks_nothing() -> None:
    """No model (a fake controller in a test, a bench without one): documented as no
    plausibility checks; a state anywhere on the wire's range is controlled."""
    loop, arm, _ = _active(limits=None)
    assert _step(loop, arm, np.full(7, 3.9)) and loop.state is Lifecycle.ACTIVE


def test_the_limits_are_the_robot_model_s() -> None:
    """``StateLimits.of``: the ranges, velocity and effort limits the controller's model
    has; names for messages."""
    assert np.array_equal(LIMITS.q_min, ROBOT.q_min) and np.array_equal(LIMITS.q_max, ROBOT.q_max)
    assert np.array_equal(LIMITS.dq_max, ROBOT.dq_max)
    assert np.array_equal(LIMITS.tau_max, ROBOT.tau_max)
    assert LIMITS.names == ROBOT.joint_names


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("q_min", np.zeros(6), "state_limits.q_min must be 7 values, none NaN"),
        ("q_max", np.full(7, np.nan), "state_limits.q_max must be 7 values, none NaN"),
        ("q_max", LIMITS.q_min, "an empty range"),
        ("dq_max", np.zeros(7), "must be > 0"),
        ("names", ("j",), "state_limits.names must be 7 names"),
    ],
)
def test_unusable_state_limits_are_refused_at_construction(
    field: str, value: object, why: str
) -> None:
    ours, _ = InprocTransport.pair()
    with pytest.raises(ValueError, match=why):
        ServiceLoop(ours, FixedTorque(), RATE, state_limits=LIMITS._replace(**{field: value}))  # type: ignore[arg-type]


# -- meshimp run as its own process, this process the arm ---------------------------------


class LockstepArm:
    """The arm over the service's own UDP link (``open_link(cfg.bus, "arm")``): a state,
    then its answer, or none within ``wait`` s."""

    def __init__(self, cfg_path: Path) -> None:
        self.link = open_link(load(cfg_path).bus, "arm")
        self.seq = 0
        self.lifecycle: list[int] = []

    def step(self, q: np.ndarray = Q0, wait: float = 5.0) -> P.TorqueFrame | None:
        seq = self.seq % 256
        status = P.STATUS_ENABLED | P.STATUS_FT_VALID
        st = P.ArmState(seq, status, q, ZERO, ZERO, np.zeros(6))
        self.link.send(P.STATE_ID, P.encode_state(st))
        self.seq += 1
        end = time.monotonic() + wait
        while (frame := self.link.recv(max(end - time.monotonic(), 0.0))) is not None:
            if frame[0] == P.LIFECYCLE_ID:
                self.lifecycle.append(P.decode(*frame)[0])  # type: ignore[index]
            elif frame[0] == P.TORQUE_ID:
                torque = P.decode_torque(frame[1])
                if torque.seq == seq:
                    return torque
        return None


@pytest.fixture()
def service(config: Path) -> Iterator[tuple[subprocess.Popen[str], LockstepArm]]:  # noqa: F811
    """``meshimp run --enable`` on the HIL config (3 kHz, a wait of 100 ms, FAULT at the
    third miss) for 0.02 s of arm time (60 valid states), and the arm, connected."""
    run = subprocess.Popen(
        [sys.executable, "-m", "meshimp", "-v", "run", "--config", str(config), "--enable"]
        + ["--duration", "0.02"],
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    arm = LockstepArm(config)
    try:
        assert arm.link.connect(120.0), "no UDP session with the service"  # type: ignore[attr-defined]
        yield run, arm
    finally:
        arm.link.close()
        if run.poll() is None:
            run.kill()
        run.wait(30)


def _finish(
    run: subprocess.Popen[str], arm: LockstepArm, faulted: bool
) -> tuple[dict[str, object], str]:
    """Good states until the service stops answering (its duration of arm time over);
    its status and its log (its exit status 1 if it ``faulted``, else 0)."""
    while arm.step(wait=1.0) is not None:
        pass
    out, err = run.communicate(timeout=60)
    assert run.returncode == int(faulted), err
    return json.loads(out), err


def _is_enabled(t: P.TorqueFrame | None) -> bool:
    return t is not None and bool(t.flags & P.FLAG_ENABLE)


def test_meshimp_run_refuses_a_stuck_out_of_range_joint_and_faults_naming_it(
    service: tuple[subprocess.Popen[str], LockstepArm],
) -> None:
    """The real service (its controller's robot model) ACTIVE; then joint 3 reads 3.3 rad
    (range +-2.96) three states in a row, 10 ms apart (within the 100 ms wait): none
    answered, the FAULT line names joint 3, its value and range; the brake request goes
    out and no controller torque follows."""
    run, arm = service
    good = [arm.step() for _ in range(10)]
    assert all(_is_enabled(t) for t in good[1:]), good
    bad = [arm.step(_with(Q0, 3, 3.3), wait=0.01) for _ in range(3)]
    after = [arm.step() for _ in range(5)]
    status, err = _finish(run, arm, True)
    assert bad == [None] * 3, bad
    assert not any(_is_enabled(t) for t in after), after
    assert status["faults"] == 1 and status["implausible"] == 3, status
    assert P.CMD_BRAKE in arm.lifecycle, arm.lifecycle
    (line,) = [ln for ln in err.splitlines() if "FAULT:" in ln]
    assert "joint 3 " in line and "3.300 rad" in line and "[-2.96, 2.96]" in line, line


def test_meshimp_run_rides_through_a_glitch_and_refuses_a_first_state_out_of_range(
    service: tuple[subprocess.Popen[str], LockstepArm],
) -> None:
    """The real service: the arm's first state out of range (refused: no answer, no
    enable), then good states (enabled), one glitched state with joint 2 a radian off,
    and good states again: all controlled, no FAULT."""
    run, arm = service
    first = arm.step(_with(Q0, 1, -3.2), wait=0.05)
    good = [arm.step() for _ in range(10)]
    glitch = arm.step(_with(Q0, 2, Q0[1] + 1.0), wait=0.01)
    later = [arm.step() for _ in range(10)]
    status, err = _finish(run, arm, False)
    assert first is None and glitch is None, (first, glitch)
    assert all(_is_enabled(t) for t in good[1:] + later), (good, later)
    assert status["faults"] == 0 and status["last_fault"] is None, err
    assert status["implausible"] == 2 and status["bad_frames"] == 2, status
