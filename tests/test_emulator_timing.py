"""The emulator's realtime timing on a simulated clock: pacing, late answers, resyncs.

Deterministic: the emulator's clock is replaced, and a scripted controller answers
each state after a chosen latency of that clock, so nothing here depends on how this
machine schedules processes (tests/test_hil.py runs the real thing over UDP).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from meshimp.bridge import protocol as P
from meshimp.bridge.transport import Transport
from meshimp.hw_sim import emulator as E

RATE = 1000.0
DT = 1.0 / RATE


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += max(s, 0.0)


class ScriptedController(Transport):
    """Answers each ArmState with an enabled torque after ``latency(seq)`` seconds of
    the clock (never if None): ``hold``, the gravity the drives hold when released
    (their check faults a step beyond their rate limit from it), with joint 1's (the
    vertical axis's, 0) the state's count in 0.01 Nm, so that the torque the arm applies
    tells which answer it took; enables the drives at the first state. Records when each
    state went out on the clock."""

    def __init__(self, clock: Clock, latency: dict[int, float | None]):
        super().__init__()
        self.clock, self.latency = clock, latency
        self.inbox: list[tuple[float, int, bytes]] = []  # (due, id, payload)
        self.n_state = 0
        self.sent_at: list[float] = []
        self.hold = np.zeros(P.N_JOINTS)

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        if frame_id != P.STATE_ID:
            return
        self.sent_at.append(self.clock.now)
        seq = P.decode_state(payload).seq
        latency = self.latency.get(self.n_state, 1e-4)
        if self.n_state == 0:
            enable = P.encode_small(P.LIFECYCLE_ID, P.CMD_ENABLE, 1, 0)
            self.inbox.append((self.clock.now, P.LIFECYCLE_ID, enable))
        if latency is not None:
            tau = self.hold.copy()
            tau[0] = self.n_state * 0.01
            frame = P.encode_torque(P.TorqueFrame(seq, P.FLAG_ENABLE, tau))
            self.inbox.append((self.clock.now + latency, P.TORQUE_ID, frame))
        self.inbox.sort(key=lambda f: f[0])
        self.n_state += 1

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        if self.inbox and self.inbox[0][0] <= self.clock.now + timeout:
            due, fid, data = self.inbox.pop(0)
            self.clock.now = max(self.clock.now, due)
            return fid, data
        self.clock.now += max(timeout, 0.0)
        return None


@pytest.fixture()
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    c = Clock()
    monkeypatch.setattr(E, "time", c)  # the emulator module's view of time
    return c


def _emulator(clock: Clock, latency: dict[int, float | None]) -> E.Emulator:
    robot = Path(__file__).resolve().parent.parent / "config/robots/miro.xml"
    cfg = E.EmulatorConfig(
        robot=robot, rate_hz=RATE, phantom_position=(0.55, 0.0, 0.0), timing="realtime", t_wd=0.003
    )
    controller = ScriptedController(clock, latency)
    emu = E.Emulator(cfg, controller)
    controller.hold = emu.d.qfrc_bias.copy()  # at q_start, at rest: the gravity
    return emu


def test_states_go_out_on_the_tick_and_timely_answers_are_taken(clock: Clock) -> None:
    emu = _emulator(clock, {})
    for _ in range(50):
        emu.step()
    wall = np.array(emu.truth.wall)
    assert np.allclose(np.diff(wall), DT, atol=1e-12)  # one state per period, on the tick
    assert all(emu.truth.answered) and emu.missed == 0 and emu.summary()["resyncs"] == 0


def test_a_late_answer_is_a_miss_and_a_run_of_them_trips_the_drive_watchdog(
    clock: Clock,
) -> None:
    late = {k: 1.5 * DT for k in range(10, 12)}  # two answers a period and a half late
    emu = _emulator(clock, late)
    for _ in range(20):
        emu.step()
    answered = np.array(emu.truth.answered)
    assert list(np.flatnonzero(~answered)) == [10, 11] and emu.missed == 2
    assert not emu.watchdog  # 2 ms without torque < T_wd = 3 ms
    emu2 = _emulator(clock, {k: 1.5 * DT for k in range(10, 15)})
    for _ in range(20):
        emu2.step()
    assert emu2.watchdog and emu2.braked  # 5 ms: the drives brake


def test_a_stall_of_the_emulator_restarts_the_schedule_without_a_burst(
    clock: Clock,
) -> None:
    emu = _emulator(clock, {})
    for _ in range(10):
        emu.step()
    clock.now += 5 * DT  # this process was not scheduled for 5 periods
    for _ in range(10):
        emu.step()
    gaps = np.diff(np.array(emu.truth.wall))
    assert emu.summary()["resyncs"] == 1
    assert gaps.min() == pytest.approx(DT)  # never two states closer than a period
    assert all(emu.truth.answered)


PHYSICS = 0.2 * DT  # what the emulator's physics step costs of the clock, in the tests below


@pytest.fixture()
def slow_physics(clock: Clock, monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """The physics step takes PHYSICS of the clock; returns the torque on joint 1 at
    each step (which answer the arm applied)."""
    applied: list[float] = []
    step = E.mujoco.mj_step

    def slow(m: object, d: object) -> None:
        applied.append(float(d.ctrl[0]))  # type: ignore[attr-defined]
        clock.now += PHYSICS
        step(m, d)

    monkeypatch.setattr(E.mujoco, "mj_step", slow)
    return applied


def test_the_physics_step_does_not_delay_the_next_state(
    clock: Clock, slow_physics: list[float]
) -> None:
    """A slow-ish controller (answers after 0.5 of the period) and a physics step of
    0.2: the state of tick k still leaves at tick k, every answer is taken in its own
    cycle (it leaves twice the step's cost before the tick)."""
    emu = _emulator(clock, dict.fromkeys(range(50), 0.5 * DT))
    for _ in range(50):
        emu.step()
    sent = np.array(emu.link.sent_at)  # type: ignore[attr-defined]
    assert np.allclose(sent - sent[0], DT * np.arange(50), rtol=0, atol=1e-9)
    assert np.allclose(emu.truth.wall, sent, rtol=0, atol=1e-12)
    assert all(emu.truth.answered) and emu.missed == 0 and emu.summary()["resyncs"] == 0
    # the answer to state k drives the step after state k (from the first enabled one)
    assert slow_physics[2:] == pytest.approx([k * 0.01 for k in range(2, 50)])


def test_misses_and_answers_at_the_end_of_the_period_keep_the_schedule(
    clock: Clock, slow_physics: list[float]
) -> None:
    """No answer at all, or one in the last tenth of the period (after the physics step
    must have started for the next state to leave on its tick): the states stay on
    the schedule; the late-in-period answer counts as answered and drives the next
    step instead, a miss holds the last torque."""
    latency: dict[int, float | None] = dict.fromkeys(range(60), 0.3 * DT)
    latency.update({30: None, 31: None, 40: 0.95 * DT, 41: None})
    emu = _emulator(clock, latency)
    for _ in range(60):
        emu.step()
    sent = np.array(emu.link.sent_at)  # type: ignore[attr-defined]
    assert np.allclose(sent - sent[0], DT * np.arange(60), rtol=0, atol=1e-9)
    assert list(np.flatnonzero(~np.array(emu.truth.answered))) == [30, 31, 41]
    assert emu.missed == 3 and not emu.watchdog and emu.summary()["resyncs"] == 0
    assert slow_physics[30:33] == pytest.approx([0.29, 0.29, 0.32])  # held, then new
    assert slow_physics[40:43] == pytest.approx([0.39, 0.40, 0.42])  # one step later


def test_the_physics_step_runs_while_the_controller_computes(
    clock: Clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A physics step of 0.4 of the period and answers at 0.7 of it: once the step's cost
    is known it runs while the controller computes, on the torque held, and the answer
    drives the next step (as a drive's own work does not wait for the bus), so every
    state leaves on its tick and every answer is on time; in series, the step would end
    1.1 periods after the state and the schedule would slip every cycle."""
    step = E.mujoco.mj_step

    def slow(m: object, d: object) -> None:
        clock.now += 0.4 * DT
        step(m, d)

    monkeypatch.setattr(E.mujoco, "mj_step", slow)
    emu = _emulator(clock, dict.fromkeys(range(50), 0.7 * DT))
    for _ in range(50):
        emu.step()
    # (the first step, before its cost was known, ran after the answer: the second
    # state left 0.1 periods late, within the period, so no resync)
    sent = np.array(emu.link.sent_at)  # type: ignore[attr-defined]
    assert sent[1] - sent[0] == pytest.approx(1.1 * DT)
    assert np.allclose(sent[2:] - sent[2], DT * np.arange(48), rtol=0, atol=1e-9)
    assert all(emu.truth.answered) and emu.missed == 0 and emu.summary()["resyncs"] == 0


def test_a_preempted_physics_step_is_no_cost_of_the_step(
    clock: Clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One physics step during which this process was descheduled for 5 periods: that
    is no cost of the step (it was taken as PREEMPTED_S, 1 ms, a period here, so the step
    then started twice that before its tick, before any answer, and for about 70 steps
    the arm applied each answer a period late)."""
    step, calls = E.mujoco.mj_step, [0]
    applied: list[float] = []

    def preempted_once(m: object, d: object) -> None:
        calls[0] += 1
        applied.append(float(d.ctrl[0]))  # type: ignore[attr-defined]
        if calls[0] == 10:
            clock.now += 5 * DT
        step(m, d)

    monkeypatch.setattr(E.mujoco, "mj_step", preempted_once)
    emu = _emulator(clock, {})
    for _ in range(40):
        emu.step()
    # each step applies the answer to the state just sent (its count in 0.01 Nm)
    assert applied[12:] == pytest.approx([0.01 * k for k in range(12, 40)])


def test_a_duplicate_answer_does_not_feed_the_drive_watchdog(clock: Clock) -> None:
    """The answer to a state taken once: a second copy in the same period is not a new
    torque (the watchdog counts from the first)."""
    emu = _emulator(clock, {})
    emu.step()
    emu.step()
    tau = P.encode_torque(P.TorqueFrame(1, P.FLAG_ENABLE, np.zeros(P.N_JOINTS)))
    assert not emu._handle(P.TORQUE_ID, tau)  # the answer to state 1 came already


def test_a_drive_watchdog_shorter_than_a_period_is_refused_naming_both(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """t_wd 3 ms at 250 Hz (a 4 ms period) would trip after the first enabled cycle,
    however the timing: ``meshimp sim`` refuses it in one line naming both values."""
    from meshimp.bridge.udp import write_key
    from meshimp.cli import main

    config = Path(__file__).resolve().parent.parent / "config"
    write_key(tmp_path / "k.key")
    cfg = {
        "robot": {"model": str(config / "robots/miro.xml")},
        "surface": {"mesh": str(config / "phantoms/torso.obj")},
        "bus": {"key_file": str(tmp_path / "k.key")},
        "control": {"rate_hz": 250},
        "emulator": {"timing": "realtime", "t_wd": 0.003},
    }
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    assert main(["sim", "--config", str(tmp_path / "c.yaml"), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "emulator.t_wd" in err and "0.003" in err and "250" in err and "0.004" in err
