"""The tracking feed-forward (``control.law.tracking_force``, Ott's tracking impedance on
top of eq. 20): what it adds, checked against the arm's forward dynamics (pinocchio's
ABA) and finite differences of the task coordinates, and what it does in closed loop."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from meshimp.control.controller import Gains, JointState, MeshImpedanceLaw, Setpoint
from meshimp.control.modes import Autonomous, CartesianFeedForward, Controller
from meshimp.control.scene import Scene, default_scene
from meshimp.control.trajectory import Lissajous
from tests.test_controller import DT, _plant

K = np.array([2500.0, 2500.0, 1000.0, 12.5, 12.5])


def _gains(window: float, force_max: float = 1e6, torque_max: float = 1e6) -> Gains:
    return Gains(
        stiffness=K,
        null_stiffness=np.zeros(7),
        null_damping=np.zeros(7),
        tau_rate_max=np.full(7, 1e9),
        tracking_window=window,
        tracking_force_max=force_max,
        tracking_torque_max=torque_max,
    )


@pytest.fixture(scope="module")
def near() -> Scene:
    return default_scene(height=0.005, tilt_rad=0.05)  # inside d_max: the springs whole


def _rho(scene: Scene, q: np.ndarray) -> np.ndarray:
    p, R = scene.robot.tool_pose(q)
    return scene.task.evaluate(p, R).rho


def _moving_state(scene: Scene, rho_dot_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q (the scene's) and dq = Jbar rho_dot_d: the arm moving with the set-point."""
    q = scene.q_start
    dyn = scene.robot.dynamics(q, np.zeros(7))
    J = scene.task.evaluate(dyn.p, dyn.R).J @ dyn.J
    Minv = np.linalg.inv(dyn.M)
    Lam = np.linalg.inv(J @ Minv @ J.T)
    return q, Minv @ J.T @ Lam @ rho_dot_d


def _task_acceleration(scene: Scene, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """rho_ddot of the arm under tau at (q, dq): ABA's ddq, then the second difference of
    rho along q(t) = q + dq t + ddq t^2 / 2 (independent of the law's Jdot)."""
    m = scene.robot.model
    ddq = pin.aba(m, m.createData(), q, dq, tau)
    h = 2e-4
    ahead, here, behind = (_rho(scene, q + dq * t + 0.5 * ddq * t * t) for t in (h, 0.0, -h))
    return (ahead - 2.0 * here + behind) / (h * h)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_with_the_feedforward_the_arm_accelerates_as_the_set_point(near: Scene, seed: int) -> None:
    """On the set-point (e = 0) and moving with it (dq = Jbar rho_dot_d, so e_dot = 0),
    the springs and dampers are silent: with the feed-forward the task acceleration is
    the set-point's, without it it is not (eq. 20 leaves the inertia to the springs)."""
    rng = np.random.default_rng(seed)
    rho_dot_d = np.r_[rng.normal(0.0, 0.02, 3), rng.normal(0.0, 0.3, 2)]
    rho_ddot_d = np.r_[rng.normal(0.0, 0.05, 3), rng.normal(0.0, 0.5, 2)]
    q, dq = _moving_state(near, rho_dot_d)
    rho = _rho(near, q)
    state = JointState(q, dq, np.zeros(7))
    sp = Setpoint(rho, rho_dot_d, None, None, rho_ddot_d)
    errors = {}
    for window in (0.0, 1e-4):
        law = MeshImpedanceLaw(near.robot, near.task, _gains(window), DT)
        cmd = law.torque(state, sp)
        assert cmd.fault is None
        errors[window] = _task_acceleration(near, q, dq, cmd.tau) - rho_ddot_d
    scale = np.abs(rho_ddot_d) + 0.05
    assert np.all(np.abs(errors[1e-4]) < 2e-3 * scale + 1e-4), errors[1e-4]
    assert np.max(np.abs(errors[0.0]) / scale) > 0.05, errors[0.0]  # the test can fail


def test_at_rest_it_adds_nothing_to_the_bit(near: Scene) -> None:
    """A set-point at rest (hands-on, a held pose) gets eq. (20)'s torque exactly, the arm
    moving or not: the feed-forward is a function of the set-point's motion only."""
    rng = np.random.default_rng(3)
    q = near.q_start
    dq = rng.normal(0.0, 0.3, 7)
    rho = _rho(near, q) + np.array([0.002, -0.001, 0.001, 0.01, 0.0])
    state = JointState(q, dq, np.zeros(7))
    plain = MeshImpedanceLaw(near.robot, near.task, _gains(0.0), DT)
    tracked = MeshImpedanceLaw(near.robot, near.task, _gains(0.005), DT)
    rest = Setpoint(rho, np.zeros(5), None, None, np.zeros(5))
    assert np.array_equal(plain.torque(state, rest).tau, tracked.torque(state, rest).tau)
    assert not np.any(tracked.tracking)
    moving = rest._replace(rho_dot=np.array([0.02, 0.0, 0.0, 0.0, 0.0]))
    assert not np.array_equal(plain.torque(state, moving).tau, tracked.torque(state, moving).tau)
    assert np.any(tracked.tracking)


@pytest.mark.parametrize("force_max, torque_max", [(0.5, 1e6), (1e6, 0.005), (0.5, 0.005)])
def test_the_wrench_on_the_tool_is_bounded_and_keeps_its_direction(
    near: Scene, force_max: float, torque_max: float
) -> None:
    """The bound scales the whole task force: the wrench it puts on the tool,
    J_task^T F, meets both limits and points where the unbounded one does."""
    rate = np.array([0.05, 0.05, 0.01, 0.2, 0.0])
    q, dq = _moving_state(near, rate)
    state = JointState(q, dq, np.zeros(7))
    sp = Setpoint(_rho(near, q), rate, None, None, np.full(5, 1.0))
    free = MeshImpedanceLaw(near.robot, near.task, _gains(0.005), DT)
    bound = MeshImpedanceLaw(near.robot, near.task, _gains(0.005, force_max, torque_max), DT)
    assert free.torque(state, sp).fault is None and bound.torque(state, sp).fault is None
    J = near.task.evaluate(*near.robot.tool_pose(q)).J
    wrench, full = J.T @ bound.tracking, J.T @ free.tracking
    assert np.linalg.norm(full[:3]) > 2 * force_max or np.linalg.norm(full[3:]) > 2 * torque_max
    assert np.linalg.norm(wrench[:3]) <= force_max * (1 + 1e-12)
    assert np.linalg.norm(wrench[3:]) <= torque_max * (1 + 1e-12)
    scale = bound.tracking @ free.tracking / (free.tracking @ free.tracking)
    assert 0 < scale < 1 and np.allclose(bound.tracking, scale * free.tracking, rtol=1e-12)
    # the wrench the law reports (telemetry) is the one it puts on the tool
    assert np.allclose(bound.rates.wrench, wrench, rtol=1e-12, atol=1e-15)
    assert np.allclose(free.rates.wrench, full, rtol=1e-12, atol=1e-15)


def test_beyond_the_fade_band_it_fades_with_the_springs() -> None:
    far = default_scene(height=0.03)  # past d_max + fade_width: alpha 0
    law = MeshImpedanceLaw(far.robot, far.task, _gains(0.005), DT)
    q, dq = _moving_state(far, np.array([0.02, 0.02, 0.0, 0.0, 0.0]))
    sp = Setpoint(_rho(far, q), np.array([0.02, 0.02, 0.0, 0.0, 0.0]), None, None, np.full(5, 0.1))
    assert law.torque(JointState(q, dq, np.zeros(7)), sp).fault is None
    assert not np.any(law.tracking) and not np.any(law.rates.wrench)


def test_the_cartesian_baseline_reports_no_feedforward(near: Scene) -> None:
    """Eq. (24) has no tracking term: a cartesian_ff cycle clears what a mesh cycle before
    it left in the law's buffers (telemetry reads them whichever mode ran)."""
    law = MeshImpedanceLaw(near.robot, near.task, _gains(0.005), DT)
    rate = np.array([0.02, 0.02, 0.0, 0.0, 0.0])
    q, dq = _moving_state(near, rate)
    state = JointState(q, dq, np.zeros(7))
    assert law.torque(state, Setpoint(_rho(near, q), rate)).fault is None
    assert np.any(law.tracking) and np.any(law.rates.wrench)
    rho0 = _rho(near, q)
    traj = Lissajous(0.03, 0.5, (3.0, 4.0, 4.0), tuple(rho0[:2]), d0=0.0, d_amplitude=0.0)
    mode = CartesianFeedForward(law, np.array([2500, 2500, 0, 50, 50, 50.0]), traj, 2.0)
    mode.start(0.0, state)
    assert mode.command(0.1, state).fault is None
    assert not np.any(law.tracking) and not np.any(law.rates.wrench)


def test_bad_tracking_gains_are_refused() -> None:
    with pytest.raises(ValueError, match="tracking_force_max must be >= 0"):
        _gains(0.005, -1.0)
    with pytest.raises(ValueError, match="tracking_torque_max must be >= 0"):
        _gains(0.005, 1.0, math.inf)
    with pytest.raises(ValueError, match="tracking_window"):
        _gains(-1.0)
    with pytest.raises(ValueError, match="tracking_window"):
        _gains(math.nan)


def _scan_error(scene: Scene, window: float, seconds: float) -> float:
    """RMS of s - s_d over a fast Lissajous in free space (d_d = +8 mm), MuJoCo's arm
    without joint losses, after a second's approach."""
    law = MeshImpedanceLaw(scene.robot, scene.task, _gains(window), DT)
    rho0 = _rho(scene, scene.q_start)
    scan = Lissajous(0.02, 0.5, (3.0, 4.0, 4.0), (rho0[0], rho0[1]), 0.008, 0.0)
    ctl = Controller(law, {"autonomous": Autonomous(law, K, scan)}, "autonomous")
    m, d = _plant(scene, lossless=True)
    err = []
    for i in range(int(round(seconds / DT))):
        cmd = ctl.update(JointState(d.qpos.copy(), d.qvel.copy(), np.zeros(7)), i * DT)
        assert cmd.fault is None, cmd.fault
        if i * DT > 1.0:
            err.append(cmd.rho[:2] - cmd.rho_d[:2])
        d.ctrl[:] = cmd.tau
        mujoco.mj_step(m, d)
    return float(np.sqrt(np.mean(np.square(err))))


def test_in_closed_loop_it_takes_the_lag_out_of_a_scan(near: Scene) -> None:
    """MuJoCo's arm following a Lissajous at up to 30 mm/s, 8 mm above the phantom: eq.
    (20) lags behind the set-point (the task inertia's pull), the feed-forward does not."""
    plain, tracked = _scan_error(near, 0.0, 4.0), _scan_error(near, 0.005, 4.0)
    assert plain > 1e-4  # eq. (20)'s lag is there to take out
    assert tracked < 0.2 * plain, (plain, tracked)


def test_a_non_finite_acceleration_is_a_fault_and_a_huge_one_is_bounded(near: Scene) -> None:
    """A mode's garbage reaches no torque: NaN is the law's fault, an absurd but finite
    acceleration is scaled down to the bound like any other."""
    law = MeshImpedanceLaw(near.robot, near.task, _gains(0.005, 2.0, 0.2), DT)
    rate = np.array([0.02, 0.0, 0.0, 0.0, 0.0])
    q, dq = _moving_state(near, rate)
    state = JointState(q, dq, np.zeros(7))
    rho = _rho(near, q)
    bad = law.torque(state, Setpoint(rho, rate, None, None, np.array([np.nan, 0, 0, 0, 0])))
    assert bad.fault == "non-finite torque" and np.all(bad.tau == 0.0)
    huge = law.torque(state, Setpoint(rho, rate, None, None, np.full(5, 1e12)))
    assert huge.fault is None
    wrench = near.task.evaluate(*near.robot.tool_pose(q)).J.T @ law.tracking
    assert np.linalg.norm(wrench[:3]) <= 2.0 * (1 + 1e-12)
    assert np.linalg.norm(wrench[3:]) <= 0.2 * (1 + 1e-12)
