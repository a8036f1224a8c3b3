"""The state plausibility check over an older state's time (bridge/service.py
``ANCHOR_S``; docs/protocol.md, "State plausibility"). Each state's step was checked
against the last one alone, by the velocity bound plus STEP_SLACK, the slack for
position noise: an encoder running away by up to the slack a period (up to 30 rad/s
at 3 kHz) passed every step, and the controller followed the false q. Red team
helper-85: a false -15 rad/s on joint 1, controlled for 216 ms until the range refused
it, swung the real arm 0.40 rad and pressed the patient with 18.9 N. In-process loop
with a scripted arm, as tests/test_redteam_s17_state.py."""

from __future__ import annotations

import numpy as np
import pytest

from meshimp.bridge.service import ANCHOR_S, DQ_FACTOR, STEP_SLACK, Lifecycle
from tests.test_redteam_s17_state import LIMITS, Q0, SLOW, _active, _step
from tests.test_service import RATE


@pytest.mark.parametrize("speed", [-15.0, 6.0], ids=["fast", "just-past-the-bound"])
def test_an_encoder_running_away_within_the_slack_a_period_faults(speed: float) -> None:
    """Joint 1's q runs at ``speed`` rad/s (5 mrad a period at 15 rad/s, half the
    slack), its dq reported 0: refused within ANCHOR_S, then FAULT naming the joint;
    the false q moved by less than the bound over ANCHOR_S while controlled."""
    assert abs(speed) > DQ_FACTOR * LIMITS.dq_max[0] + STEP_SLACK / ANCHOR_S
    loop, arm, _ = _active(wait_factor=SLOW)
    q, taken = Q0.copy(), 0
    for _ in range(int(RATE)):
        q[0] += speed / RATE
        taken += bool(_step(loop, arm, q))
        if loop.state is Lifecycle.FAULT:
            break
    assert loop.state is Lifecycle.FAULT, loop.status
    reason = str(loop.status.last_fault)
    # (the first refusal is the anchor's; the run's last, the step from the last state
    # taken, which the false q runs on away from)
    assert "implausible state" in reason and "joint 1 " in reason, reason
    assert taken * abs(speed) / RATE <= DQ_FACTOR * LIMITS.dq_max[0] * ANCHOR_S + STEP_SLACK


def test_a_fast_motion_with_encoder_noise_is_never_refused() -> None:
    """The counterpart: every joint at 0.95 x the step rate (DQ_FACTOR x its velocity
    limit), reversing every 50 ms, with 1 mrad of white noise on q, for 2 s: every state
    controlled (the anchor's bound has the rate over its time and the slack once)."""
    rng = np.random.default_rng(0)
    loop, arm, _ = _active(wait_factor=SLOW)
    rate = 0.95 * DQ_FACTOR * LIMITS.dq_max
    true = Q0.copy()
    for k in range(int(2 * RATE)):
        sign = 1.0 if (k // int(0.05 * RATE)) % 2 == 0 else -1.0
        true += sign * rate / RATE
        assert _step(loop, arm, true + rng.normal(scale=1e-3, size=7)), (k, loop.status)
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible == 0, loop.status
