"""The enable waits for the rate check's verdict (bridge/service.py ``check_rate``;
docs/protocol.md, "The rate check"). Before, an arm enabled before its first window
closed (``meshimp run --enable`` at start-up, an enable after a reset) was controlled
for that window (0.5 s as deployed, 3 s on loose configs) at whatever rate it ran:
a 3 x arm got 0.5 s of a trajectory three times too fast before its FAULT. Now the
enable command goes out, and an arm that reports its drives already enabled is taken
ACTIVE, only once a window has closed on the stream at rate_hz."""

from __future__ import annotations

import time

import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.service import RATE_WINDOW_S, Lifecycle
from tests.test_redteam_s17_state import Q0
from tests.test_s20_lossrate import SLOW_RATE, _paced, _stream


def _enabling(frames: list[tuple[int, object]]) -> list[object]:
    """The frames that enable the drives or command them enabled."""
    return [
        f
        for fid, f in frames
        if (fid == P.TORQUE_ID and f.flags & P.FLAG_ENABLE)  # type: ignore[attr-defined]
        or (fid == P.LIFECYCLE_ID and f[0] == P.CMD_ENABLE)  # type: ignore[index]
    ]


def test_a_fast_arm_enabled_at_its_first_state_is_never_controlled() -> None:
    """``run --enable``: the request is pending before the arm's first state. A 3 x arm
    that reports its drives enabled: no enabled torque frame and no enable command
    before its FAULT (before: ACTIVE at the first state, a window of control)."""
    loop, arm = _paced(check_rate=True)  # (enable() before any state)
    sent = _stream(loop, arm, 3 * SLOW_RATE, 3 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert "faster than rate_hz" in str(loop.status.last_fault), loop.status
    assert _enabling(sent) == [], _enabling(sent)[:3]


def test_after_a_reset_the_arm_is_measured_again_before_it_is_enabled() -> None:
    """A reset begins the stream afresh (its verdict gone with it): enabled right after,
    a fast arm is held again until a window closes, then FAULTs, never controlled."""
    loop, arm = _paced(check_rate=True)
    _stream(loop, arm, 3 * SLOW_RATE, 3 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.FAULT, loop.status
    loop.reset()
    loop.enable()
    sent = _stream(loop, arm, 3 * SLOW_RATE, 3 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert _enabling(sent) == [], _enabling(sent)[:3]


def test_an_arm_at_rate_is_enabled_once_a_window_has_closed() -> None:
    """The counterpart: at rate_hz the hold lasts one window, then ACTIVE; the status
    says why the request waits meanwhile."""
    loop, arm = _paced(check_rate=True)
    _stream(loop, arm, SLOW_RATE, 0.6 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.INACTIVE and loop.status.faults == 0, loop.status
    _stream(loop, arm, SLOW_RATE, 1.0 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_an_enable_held_beyond_its_bound_expires_with_nothing_sent() -> None:
    """An arm whose every interval is longer than the watchdog's silence (a state every
    60 ms, the silence 50 ms at 200 Hz, wait_factor 3) fills no window: the request
    expires after a window and enable_timeout from the first state held, no FAULT,
    no enable sent, the reason naming the rate check."""
    loop, arm = _paced(check_rate=True, enable_timeout=0.2)
    began = time.monotonic()
    sent = _stream(loop, arm, 1 / 0.06, 3 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.INACTIVE and loop.status.faults == 0, loop.status
    assert _enabling(sent) == [], _enabling(sent)[:3]
    reason = str(loop.status.last_fault)
    assert "enable request expired" in reason and "rate" in reason, reason
    assert time.monotonic() - began >= RATE_WINDOW_S + 0.2


def test_without_the_rate_check_the_enable_is_not_held() -> None:
    """check_rate False (the lockstep emulator): ACTIVE at the first state that reports
    the drives enabled, as before."""
    loop, arm = _paced(check_rate=False)
    _stream(loop, arm, SLOW_RATE, 0.05)
    assert loop.state is Lifecycle.ACTIVE, loop.status


@pytest.mark.parametrize("silence", [1.3, 0.6], ids=["over-a-window", "under-a-window"])
def test_a_verdict_lost_in_the_handshake_faults_before_any_control(silence: float) -> None:
    """The enable command went out after the verdict; then the arm is silent for longer
    than a tenth of a window (whatever is there now is measured afresh) but within the
    handshake's wall-clock bound, and comes back 3 x fast reporting enabled drives.
    FAULT at its first state, no enabled torque frame (before: ACTIVE, a window of
    control; red team helper-80's F1 over a window, helper-81's under one, where the
    window's sums from before the silence diluted the 3 x to 1.16 x). The drives may be
    enabled: a FAULT, with the brakes, not an expiry."""
    loop, arm = _paced(check_rate=True, enable_timeout=2.0)
    arm.status = P.STATUS_BRAKED
    sent = _stream(loop, arm, SLOW_RATE, 1.2 * RATE_WINDOW_S)
    commands = [f for fid, f in sent if fid == P.LIFECYCLE_ID and f[0] == P.CMD_ENABLE]  # type: ignore[index]
    assert commands, "no enable command went out"
    assert loop.state is Lifecycle.INACTIVE, loop.status
    time.sleep(silence * RATE_WINDOW_S)
    arm.status = P.STATUS_ENABLED
    sent = _stream(loop, arm, 3 * SLOW_RATE, 2 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert "during the enable handshake" in str(loop.status.last_fault), loop.status
    assert [f for fid, f in sent if fid == P.TORQUE_ID and f.flags & P.FLAG_ENABLE] == []  # type: ignore[attr-defined]


def test_a_held_request_whose_arm_went_silent_says_so() -> None:
    """Held, then the arm stops: the request expires at its bound, nothing sent, and the
    reason says no state was taken (not that its intervals were too long)."""
    loop, arm = _paced(check_rate=True, enable_timeout=0.2)
    _stream(loop, arm, SLOW_RATE, 0.1)
    deadline = time.monotonic() + RATE_WINDOW_S + 0.2 + 1.0
    while loop.state is Lifecycle.INACTIVE and time.monotonic() < deadline:
        loop.run_cycle()
        if "expired" in str(loop.status.last_fault):
            break
    reason = str(loop.status.last_fault)
    assert loop.status.faults == 0 and "no state taken for" in reason, (loop.status, reason)


def test_a_held_request_whose_states_are_all_refused_says_so() -> None:
    """Held, then every state refused (a q no arm can have): the expiry names the
    refusal, not a silence of the arm's (red team helper-81's F3)."""
    loop, arm = _paced(check_rate=True, enable_timeout=0.2)
    _stream(loop, arm, SLOW_RATE, 0.1)
    q = Q0.copy()
    q[1] = 2.2  # (beyond the MIRO model's range)
    start = time.monotonic()
    while time.monotonic() - start < RATE_WINDOW_S + 0.2 + 0.5:
        arm.send(q)
        loop.run_cycle()
        time.sleep(1 / SLOW_RATE)
        if "expired" in str(loop.status.last_fault):
            break
    reason = str(loop.status.last_fault)
    assert "expired" in reason and "refused" in reason, (loop.status, reason)
