"""Red team, session 13: the tracking feed-forward where the set-point moves but its
clamp holds it (``control.law.clamp_distance``): a d_d beyond d_max moving only in d is a
set-point at rest, so the torque is eq. (20)'s to the bit and the feed-forward nothing,
whatever acceleration the mode gives for d."""

from __future__ import annotations

import numpy as np

from meshimp.control.controller import JointState, MeshImpedanceLaw, Setpoint
from meshimp.control.law import D_INDEX
from meshimp.control.scene import default_scene
from tests.test_controller import DT
from tests.test_tracking import _gains, _rho


def test_a_clamped_distance_moving_only_in_d_is_at_rest() -> None:
    near = default_scene(height=0.005, tilt_rad=0.05)
    q = near.q_start
    state = JointState(q, np.random.default_rng(0).normal(0.0, 0.3, 7), np.zeros(7))
    plain = MeshImpedanceLaw(near.robot, near.task, _gains(0.0), DT)
    tracked = MeshImpedanceLaw(near.robot, near.task, _gains(0.005), DT)
    rho_d = _rho(near, q)
    rho_d[D_INDEX] = 10 * near.task.surface.d_max  # far past the clamp
    along_d = np.zeros(5)
    along_d[D_INDEX] = 1.0
    sp = Setpoint(rho_d, 0.1 * along_d, None, None, along_d)
    a, b = plain.torque(state, sp), tracked.torque(state, sp)
    assert a.fault is None and b.fault is None
    assert np.array_equal(a.tau, b.tau)
    assert not np.any(tracked.tracking)
    # the same motion inside the clamp is tracked: the clamp is what stills it
    rho_d[D_INDEX] = 0.0
    assert tracked.torque(state, sp._replace(rho=rho_d)).fault is None
    assert np.any(tracked.tracking)
