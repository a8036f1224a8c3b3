"""A stall of the service's own longer than the 8-bit seq can span (SEQ_AMBIGUOUS
periods) while the arm streams on (bridge/service.py ``_overdue``). The seq cannot say
how many states went by: the next one is taken as a first state, its step checked over
the stall's time. Before, with windows of several periods (wait_factor 3), the stall's
misses stayed under SEQ_AMBIGUOUS, the last seq was kept, and the arm's states, 200
periods on, read as out of order: refused until the seq came round again, an enable
meanwhile expired or FAULTed "no state" while states arrived (red team helper-81)."""

from __future__ import annotations

import gc
import time

import pytest

from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import (
    RATE_WINDOW_S,
    SEQ_AMBIGUOUS,
    Lifecycle,
    ServiceLoop,
    WatchdogLimits,
)
from tests.test_redteam_s17_state import Arm
from tests.test_s20_lossrate import SLOW_RATE, _paced, _stream
from tests.test_service import FixedTorque

STALL_PERIODS = 200  # past SEQ_AMBIGUOUS, short of 256 (a wrap the seq would hide)


def test_after_a_stall_past_what_the_seq_spans_the_arm_s_states_are_taken() -> None:
    assert SEQ_AMBIGUOUS < STALL_PERIODS < 256
    loop, arm = _paced(check_rate=True, enable=False)
    _stream(loop, arm, SLOW_RATE, 1.2 * RATE_WINDOW_S)
    assert loop.status.out_of_order == 0 and loop.state is Lifecycle.INACTIVE, loop.status
    for _ in range(STALL_PERIODS):  # the arm streams on, the service takes none
        arm.send()
    time.sleep(STALL_PERIODS / SLOW_RATE)
    cycles = loop.status.cycles
    _stream(loop, arm, SLOW_RATE, 0.2)
    assert loop.status.out_of_order == 0, loop.status
    assert loop.status.cycles >= cycles + 0.2 * SLOW_RATE - 2, loop.status
    loop.enable()
    _stream(loop, arm, SLOW_RATE, 1.2 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_a_stall_while_active_faults_as_the_loop_s_stall_not_as_out_of_order() -> None:
    loop, arm = _paced(check_rate=True)
    _stream(loop, arm, SLOW_RATE, 1.2 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.ACTIVE, loop.status
    for _ in range(STALL_PERIODS):
        arm.send()
    time.sleep(STALL_PERIODS / SLOW_RATE)
    _stream(loop, arm, SLOW_RATE, 0.1)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert "the loop stalled while states queued" in str(loop.status.last_fault), loop.status
    assert loop.status.out_of_order == 0, loop.status


def test_after_a_silence_past_what_the_seq_spans_the_arm_s_states_are_taken() -> None:
    """The arm's states lost on the way for 150 periods (a cable's glitch) while it
    counts on: its next states are new ones, taken (before: 106 of them refused as out
    of order while inactive)."""
    loop, arm = _paced(check_rate=True, enable=False)
    _stream(loop, arm, SLOW_RATE, 0.3)
    arm.seq += 150
    time.sleep(150 / SLOW_RATE)
    _stream(loop, arm, SLOW_RATE, 0.3)
    assert loop.status.out_of_order == 0, loop.status


def test_enable_s_own_pause_does_not_hold_an_arm_measured_at_rate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """enable()'s collection takes 80 ms (a large heap), with no reference to keep (no
    state limits): the next state's gap is not known, not the pause's periods, so the
    arm measured at rate is not measured afresh, and it is ACTIVE within a few states
    (before: the gap read 16 periods, longer than a tenth of a window, and the enable
    waited a whole window more; red team helper-82)."""
    ours, theirs = InprocTransport.pair()
    limits = WatchdogLimits(overrun_budget=1.0, wait_factor=3)  # type: ignore[call-arg]
    loop = ServiceLoop(ours, FixedTorque(), SLOW_RATE, limits, check_rate=True)  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    _stream(loop, arm, SLOW_RATE, 1.2 * RATE_WINDOW_S)
    collect = gc.collect
    monkeypatch.setattr(gc, "collect", lambda: (time.sleep(0.08), collect())[1])
    loop.enable()
    monkeypatch.setattr(gc, "collect", collect)
    for _ in range(16):  # what the arm sent meanwhile, queued
        arm.send()
    _stream(loop, arm, SLOW_RATE, 0.1)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_the_lockstep_emulator_s_seq_gap_counts_however_long_it_took() -> None:
    """Without the rate check (the lockstep emulator, whose seq moves on its answers,
    not the wall-clock) a state 150 periods of wall-clock late is still counted by its
    seq: one lost before it, two periods of arm time (in 23cbd93 taken as a first one:
    the soak's telemetry read 9 records out of step)."""
    loop, arm = _paced(check_rate=False, enable=False)
    _stream(loop, arm, SLOW_RATE, 0.1)
    before = loop.arm_time
    arm.seq += 1  # (one lost)
    time.sleep(150 / SLOW_RATE)
    arm.send()
    loop.run_cycle()
    assert loop.arm_time == pytest.approx(before + 2 / SLOW_RATE), loop.status
