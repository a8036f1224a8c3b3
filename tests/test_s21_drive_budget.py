"""The emulated drives' loss budget, the service's on the arm's side: answers lost on
their way back to the arm (the service receives every state and cannot see it) two of
every three never made a run the drive watchdog's ``t_wd`` counts, and the drives
applied a torque refreshed one cycle in three for ever. Now each enabled state whose
answer brings no valid enabled torque adds 2, each one whose does takes 1 off, and at
its cap the drives brake on the watchdog's path (status bit 4, only reset + enable
release them): more than one cycle in three without a torque brakes, one in three or
fewer rides, as the service's budget does for states.

Deterministic: the emulator's own step with a peer in the test's thread that answers the
states a pattern picks (lockstep), or the realtime emulator on a simulated clock
(tests/test_emulator_timing.py's)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.service import LOSS_BUDGET
from meshimp.bridge.transport import Transport
from meshimp.config import path
from meshimp.hw_sim import emulator as E
from tests.test_emulator_timing import Clock, ScriptedController, clock  # noqa: F401 - the fixture

ROBOT = path("robots/miro.xml")
RATE = 3000.0
# t_wd (3 ms) spans 9 cycles at 3 kHz: the run its watchdog trips at, as missed_cycles
# is the service's
CAP = 2 * 9 + LOSS_BUDGET


class Peer(Transport):
    """The controller's side in the test's thread: enables the drives at the first state
    and answers the n-th state (from 0) with the gravity the drives hold when
    ``answers(n)``; keeps the status of every state."""

    def __init__(self, answers: Callable[[int], bool]) -> None:
        super().__init__()
        self.answers = answers
        self.inbox: list[tuple[int, bytes]] = []
        self.status: list[int] = []
        self.hold = np.zeros(P.N_JOINTS)

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        if frame_id != P.STATE_ID:
            return
        st = P.decode_state(payload)
        n = len(self.status)
        self.status.append(st.status)
        if n == 0:
            self.inbox.append((P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, P.CMD_ENABLE, 1, 0)))
        if self.answers(n):
            frame = P.TorqueFrame(st.seq, P.FLAG_ENABLE, self.hold)
            self.inbox.append((P.TORQUE_ID, P.encode_torque(frame)))

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        return self.inbox.pop(0) if self.inbox else None

    def lifecycle(self, command: int) -> None:
        self.inbox.append((P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, command, 1, 0)))


class Enabler(Peer):
    """Sends the enable command with every state (after its answer, if any)."""

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        super()._send_raw(frame_id, payload)
        if frame_id == P.STATE_ID:
            self.lifecycle(P.CMD_ENABLE)


class Cycler(Peer):
    """Sends disable, then enable, before every eighth state (between two states)."""

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        if frame_id == P.STATE_ID and len(self.status) % 8 == 7:
            self.lifecycle(P.CMD_DISABLE)
            self.lifecycle(P.CMD_ENABLE)
        super()._send_raw(frame_id, payload)


def _lockstep(
    answers: Callable[[int], bool], peer_type: type[Peer] = Peer, **kw: Any
) -> tuple[E.Emulator, Peer]:
    cfg = E.EmulatorConfig(
        robot=ROBOT, rate_hz=RATE, phantom_position=(0.55, 0.0, 0.0), wait_s=1e-4, **kw
    )
    peer = peer_type(answers)
    emu = E.Emulator(cfg, peer)
    peer.hold = emu.d.qfrc_bias.copy()  # at q_start, at rest: the gravity
    return emu, peer


def _run(emu: E.Emulator, cycles: int) -> int | None:
    """Step ``cycles`` cycles; the first at whose end the drives were braked by their
    watchdog (None: never)."""
    for k in range(cycles):
        emu.step()
        if emu.watchdog:
            return k
    return None


def _braked_by_the_budget(emu: E.Emulator, at: int | None) -> None:
    assert at is not None, f"never braked: {emu.summary()}"
    assert emu.braked and not emu.enabled
    assert emu.status() & P.STATUS_WATCHDOG and not emu.status() & P.STATUS_ENABLED
    reason = emu.summary()["watchdog_reason"]
    assert reason.startswith("loss budget:"), reason
    assert "more than one cycle in three" in reason, reason


def test_two_answers_of_three_lost_brake_the_drives_within_about_a_hundred_cycles() -> None:
    """States 1, 2 lost, 3 answered, ...: + 3 every three cycles from the first enabled
    state (1), so the cap is reached at about the cap's cycles (the service's budget
    fills in about 106 for two of three states lost)."""
    emu, peer = _lockstep(lambda n: n % 3 == 0)
    at = _run(emu, 3000)
    _braked_by_the_budget(emu, at)
    assert at is not None and CAP - 6 <= at <= CAP + 3, at
    emu.step()  # the next state tells the controller, as a t_wd trip does
    assert peer.status[-1] & P.STATUS_WATCHDOG and peer.status[-1] & P.STATUS_BRAKED


def test_only_a_reset_then_enable_releases_the_budget_brake_and_the_budget_starts_afresh() -> None:
    """Braked by the budget: enable alone is refused; reset then enable releases, and,
    the brakes having held for t_wd (12 cycles here, t_wd's 9), a third of the answers
    lost then rides (a budget kept at its cap would brake at the first loss)."""
    lost = [True]  # two of three until released
    emu, peer = _lockstep(lambda n: n % 3 == 0 if lost[0] else n % 3 != 2)
    _braked_by_the_budget(emu, _run(emu, 3000))
    peer.lifecycle(P.CMD_ENABLE)
    for _ in range(12):
        emu.step()
    assert emu.braked and emu.watchdog
    lost[0] = False
    peer.lifecycle(P.CMD_RESET)
    peer.lifecycle(P.CMD_ENABLE)
    emu.step()
    assert emu.enabled and not emu.braked and not emu.watchdog
    assert _run(emu, 3000) is None, emu.summary()
    # the reason of the last trip is kept after the reset, as the drive fault's is
    assert emu.summary()["watchdog_reason"].startswith("loss budget:")


def test_two_answers_of_three_lost_brake_a_realtime_arm_too(clock: Clock) -> None:  # noqa: F811
    """Realtime, on a simulated clock: answers to two states of three never come, or
    come a period and a half late (past the next state: not taken)."""
    for lost in (None, 1.5 / RATE):
        latency: dict[int, float | None] = {k: lost for k in range(6000) if k % 3}
        cfg = E.EmulatorConfig(
            robot=ROBOT, rate_hz=RATE, phantom_position=(0.55, 0.0, 0.0), timing="realtime"
        )
        controller = ScriptedController(clock, latency)
        emu = E.Emulator(cfg, controller)
        controller.hold = emu.d.qfrc_bias.copy()
        _braked_by_the_budget(emu, _run(emu, 3000))


def test_three_answers_of_eight_lost_brake_the_drives() -> None:
    """Just over a third (3 of 8: + 6 - 5 every eight cycles) fills it, slowly."""
    emu, _ = _lockstep(lambda n: n % 8 >= 3)
    _braked_by_the_budget(emu, _run(emu, 20000))


def test_one_answer_of_three_lost_rides_exactly_at_the_edge() -> None:
    """One of three (+ 2 - 2 every three cycles) keeps the budget where it is, as the
    service's for a third of its states lost: the drives ride."""
    emu, _ = _lockstep(lambda n: n % 3 != 2)
    assert _run(emu, 20000) is None, emu.summary()
    assert emu.enabled and not emu.braked
    assert emu.missed == pytest.approx(20000 / 3, abs=2)  # a third were lost indeed


def test_random_five_percent_answer_loss_rides_a_long_run() -> None:
    """A 5% link back to the arm (seeded): its runs of two or three are drained in a
    few cycles, never near the cap."""
    rng = np.random.default_rng(21)
    lost = rng.random(20001) < 0.05
    emu, _ = _lockstep(lambda n: not lost[n])
    assert _run(emu, 20000) is None, emu.summary()
    assert emu.enabled and not emu.braked
    assert 800 < emu.missed < 1200  # about 5% lost indeed


def test_states_the_injection_dropped_are_not_lost_answers() -> None:
    """Two states of three dropped by the emulator's own injection: the link lost the
    states, not their answers (the service's budget counts them, from the seq), so the
    drives' budget leaves those cycles out; t_wd still counts them in arm time (two in a
    row: 1 ms, short of it). Every state that went out is answered: the drives ride."""
    emu, _ = _lockstep(lambda n: True, faults={"gap_every": 3, "gap_cycles": 2})
    assert _run(emu, 3000) is None, emu.summary()
    assert emu.injector.counts.dropped == 2000 and emu.enabled and not emu.braked


def test_a_run_without_torque_trips_t_wd_and_the_summary_says_so() -> None:
    """The consecutive watchdog's trip, named apart from the budget's."""
    emu, _ = _lockstep(lambda n: not 100 <= n < 120)
    at = _run(emu, 200)
    assert at is not None and emu.braked, emu.summary()
    assert 105 <= at <= 111, at  # within t_wd (9 cycles) of the first lost answer
    reason = emu.summary()["watchdog_reason"]
    assert reason.startswith("t_wd:") and "3 ms" in reason, reason


def test_enable_commands_while_enabled_do_not_feed_the_drive_watchdog() -> None:
    """A peer that sends the enable command every cycle but no torque (a handshake loop
    gone wrong, or a hostile sender on the bus): the enable is no torque, so t_wd runs
    on and trips (before: each enable restarted it, the drives holding their last
    torque for ever)."""
    emu, _ = _lockstep(lambda n: n < 100, Enabler)
    at = _run(emu, 300)
    assert at is not None and 105 <= at <= 111, (at, emu.summary())
    assert emu.summary()["watchdog_reason"].startswith("t_wd:")


def test_disable_then_enable_between_states_does_not_clear_the_budget() -> None:
    """A peer that answers one state in eight and sends disable + enable before every
    eighth state (between two states: no braked step between them): each release
    cleared the budget and restarted t_wd, so the drives rode 5250 lost answers of
    6000 (red team helper-80's F2). A release clears them only once the brakes have
    held for t_wd."""
    emu, _ = _lockstep(lambda n: n % 8 == 0, Cycler)
    _braked_by_the_budget(emu, _run(emu, 6000))


def test_a_quick_release_does_not_restart_t_wd() -> None:
    """No torque at all, disable + enable before every eighth state: each release
    restarted t_wd, so only the budget braked (59 cycles against t_wd's 9; red team
    helper-81's F4). t_wd runs on through a release the brakes did not hold for."""
    emu, _ = _lockstep(lambda n: False, Cycler)
    at = _run(emu, 300)
    assert at is not None and at <= 12, (at, emu.summary())
    assert emu.summary()["watchdog_reason"].startswith("t_wd:")


@pytest.mark.parametrize("braked", [2, 7, 8])
def test_a_service_s_disable_then_enable_a_few_states_later_rides(braked: int) -> None:
    """The service's own flow: disable (no torque answers from then), enable ``braked``
    states later, torque again once the drives report enabled. Time braked is no time
    without torque: t_wd counted it, and a release before t_wd's cycles of brakes
    carried it into the handshake, tripping at 7 and 8 (red team helper-82's C1)."""

    class Operator(Peer):
        def _send_raw(self, frame_id: int, payload: bytes) -> None:
            n = len(self.status)
            if frame_id == P.STATE_ID and n == 50:
                self.lifecycle(P.CMD_DISABLE)
            if frame_id == P.STATE_ID and n == 50 + braked:
                self.lifecycle(P.CMD_ENABLE)
            super()._send_raw(frame_id, payload)

    def answers(n: int) -> bool:  # (as the service: torque only to an enabled state)
        return n < 50 or bool(peer.status[n] & P.STATUS_ENABLED)

    emu, peer = _lockstep(answers, Operator)
    assert _run(emu, 400) is None, emu.summary()
    assert emu.enabled and not emu.braked, emu.summary()


def test_a_reset_and_enable_right_after_a_trip_wait_for_the_brakes_to_hold() -> None:
    """t_wd tripped; a reset and an enable at once: the release would carry t_wd's
    count and trip again in the same step, reporting a torque missing that nobody was
    asked for (red team helper-83's F1). It is refused until the brakes held t_wd; the
    enable repeated (as the service's handshake does) then releases, and answered, the
    drives ride."""
    emu, peer = _lockstep(lambda n: n < 100 or n > 115)
    at = _run(emu, 200)
    assert at is not None and emu.watchdog, emu.summary()
    peer.lifecycle(P.CMD_RESET)
    peer.lifecycle(P.CMD_ENABLE)
    emu.step()
    emu.step()
    assert emu.braked and not emu.watchdog, emu.summary()  # (refused, not tripped again)
    for _ in range(12):
        peer.lifecycle(P.CMD_ENABLE)
        emu.step()
    assert emu.enabled and not emu.braked, emu.summary()
    assert _run(emu, 300) is None, emu.summary()


@pytest.mark.parametrize(("rate", "cycles"), [(1000.0, 3), (3000.0, 9)])
def test_t_wd_trips_at_its_cycles_of_lost_answers_at_every_rate(rate: float, cycles: int) -> None:
    """t_wd 3 ms: a run of its cycles of lost answers trips (the last torque then held
    for more than t_wd), one fewer rides, at 1 kHz (3) as at 3 kHz (9); a float sum of
    periods made it 8 at 3 kHz (helper-83's F2)."""
    cfg = E.EmulatorConfig(
        robot=ROBOT, rate_hz=rate, phantom_position=(0.55, 0.0, 0.0), wait_s=1e-4
    )
    for lost, trips in ((cycles - 1, False), (cycles, True)):
        peer = Peer(lambda n, lost=lost: not 100 <= n < 100 + lost)
        emu = E.Emulator(cfg, peer)
        peer.hold = emu.d.qfrc_bias.copy()
        at = _run(emu, 200)
        assert at == (100 + lost - 1 if trips else None), (rate, lost, emu.summary())
