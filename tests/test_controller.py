"""The controller in closed loop with MuJoCo as the plant (same MJCF, no bus)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import scipy.linalg

from meshimp.control.controller import (
    Gains,
    JointState,
    MeshImpedanceLaw,
    Setpoint,
    TorqueCommand,
)
from meshimp.control.modes import Controller
from meshimp.control.scene import ROBOT_PATH, Scene, default_scene

DT = 1.0 / 3000.0


class Hold:
    """A mode that commands one fixed set-point: the law's own tests, run through the
    controller as the service runs every mode (so its limits apply)."""

    name = "hold"

    def __init__(self, law: MeshImpedanceLaw, setpoint: Setpoint) -> None:
        self.law, self.setpoint = law, setpoint

    def start(self, t: float, state: JointState) -> None:
        pass

    def command(self, t: float, state: JointState) -> TorqueCommand:
        return self.law.torque(state, self.setpoint)


def _hold(law: MeshImpedanceLaw, setpoint: Setpoint) -> Controller:
    return Controller(law, {"hold": Hold(law, setpoint)}, "hold")


def _plant(
    scene: Scene, lossless: bool = False, friction: tuple[float, float] | None = None
) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """MuJoCo's arm; ``friction``: (Coulomb, viscous) on every joint, as the emulator's
    realism sets them, in place of the MJCF's."""
    m = mujoco.MjModel.from_xml_path(str(ROBOT_PATH))
    m.opt.timestep = DT
    if lossless:  # joint damping and friction are not in M(q): they couple any motion
        m.dof_damping[:] = 0.0
        m.dof_frictionloss[:] = 0.0
    if friction is not None:
        m.dof_frictionloss[:], m.dof_damping[:] = friction
    d = mujoco.MjData(m)
    d.qpos[:] = scene.q_start
    mujoco.mj_forward(m, d)
    return m, d


def _run(scene, law, setpoint, seconds, on_step=None, lossless=False, friction=None):  # type: ignore[no-untyped-def]
    m, d = _plant(scene, lossless, friction)
    ctl = _hold(law, setpoint)
    cmd = None
    for i in range(int(round(seconds / DT))):
        state = JointState(d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator.copy())
        cmd = ctl.update(state, i * DT)
        assert cmd.fault is None, cmd.fault
        d.ctrl[:] = cmd.tau
        mujoco.mj_step(m, d)
        if on_step is not None:
            on_step(i, m, d, cmd)
    return cmd, d


@pytest.fixture(scope="module")
def scene() -> Scene:
    return default_scene(height=0.03)


def test_settles_from_30_mm_above(scene: Scene) -> None:
    """d within 1 mm of d_d and the probe within 1 degree of the normal in <= 2 s."""
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    d_d = 0.005
    cmd, d = _run(scene, law, Setpoint(np.array([0, 0, d_d, 0, 0.0]), np.zeros(5)), 2.0)
    assert abs(cmd.rho[2] - d_d) < 1e-3
    # |eps| = 2 sin(theta / 2): angle between the probe and the normal
    theta = 2 * np.arcsin(np.linalg.norm(cmd.rho[3:5]) / 2)
    assert np.degrees(theta) < 1.0


def test_nullspace_torque_does_not_move_the_task(scene: Scene) -> None:
    """A posture target far from the current one changes joints, not rho."""
    near = default_scene(height=0.005, tilt_rad=0.0)
    base = Gains(stiffness=np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0]), q_null=near.q_start)
    pulled = Gains(
        stiffness=base.stiffness,
        q_null=near.q_start + np.array([0, 0, 0.6, 0, 0, 0, 0.6]),
        null_stiffness=np.full(7, 20.0),
    )
    rho0 = near.task.evaluate(*near.robot.dynamics(near.q_start, np.zeros(7))[:2]).rho
    sp = Setpoint(rho0.copy(), np.zeros(5))
    drift = []
    for gains in (base, pulled):
        law = MeshImpedanceLaw(near.robot, near.task, gains, DT)
        cmd, d = _run(near, law, sp, 1.5, lossless=True)
        drift.append((np.abs(cmd.rho - rho0), d.qpos.copy()))
    assert np.linalg.norm(drift[1][1] - drift[0][1]) > 0.05  # the posture did move
    assert np.all(drift[1][0][:3] < 1e-3) and np.all(drift[1][0][3:] < 5e-3)


def test_non_finite_state_is_a_fault(scene: Scene) -> None:
    """The law's own check (the controller checks before any mode runs: test_modes)."""
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    q = scene.q_start.copy()
    q[3] = np.nan
    cmd = law.torque(JointState(q, np.zeros(7), np.zeros(7)), Setpoint(np.zeros(5), np.zeros(5)))
    assert cmd.fault == "non-finite joint state" and np.all(cmd.tau == 0.0)


@pytest.mark.parametrize("field", ["rho", "rho_dot", "k", "f_ff", "rho_ddot"])
def test_a_set_point_of_the_wrong_length_is_a_fault(scene: Scene, field: str) -> None:
    """The kernel copies the set-point itself: a short one must not be read past its end."""
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    dyn = scene.robot.dynamics(scene.q_start, np.zeros(7))
    values = {"rho": scene.task.evaluate(dyn.p, dyn.R).rho, "rho_dot": np.zeros(5)}
    values |= {"k": gains.stiffness, "f_ff": np.zeros(5), "rho_ddot": np.zeros(5)}
    state = JointState(scene.q_start, np.zeros(7), np.zeros(7))
    assert law.torque(state, Setpoint(**values)).fault is None
    values[field] = values[field][:4].copy()
    cmd = law.torque(state, Setpoint(**values))
    assert cmd.fault == "set-point of the wrong length" and np.all(cmd.tau == 0.0)


def test_a_singular_task_inertia_gives_nan_not_a_torque(scene: Scene) -> None:
    """J rank-deficient (a singularity): J M^-1 J^T has no Cholesky factor, the law's
    torque is NaN, which control_step reports as the fault "non-finite torque"."""
    from meshimp.control.law import impedance_torque

    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    dyn = scene.robot.dynamics(scene.q_start, np.zeros(7))
    ev = scene.task.evaluate(dyn.p, dyn.R)
    J_task = ev.J.copy()
    J_task[4] = J_task[3]  # two equal rows
    setpoint = np.vstack([ev.rho, np.zeros(5), gains.stiffness, np.zeros(5), np.zeros(5)])
    tau = np.zeros(7)
    q, dq = scene.q_start, np.zeros(7)
    fade = np.full(4, np.nan)
    untracked = (False, np.zeros((7, 7)), np.zeros((0, 7)), np.zeros(5), np.zeros(6))
    impedance_torque(
        J_task, dyn.J, dyn.M, dyn.g, q, dq, ev.rho, setpoint, law._params, fade, untracked, tau
    )
    assert np.isnan(tau).any()


def test_torque_and_rate_limits(scene: Scene) -> None:
    gains = Gains(
        stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]),
        q_null=scene.q_start,
        tau_rate_max=np.full(7, 300.0),
    )
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    far = Setpoint(np.array([0, 0, -1.0, 0, 0]), np.zeros(5))  # clamped inside -d_max
    ctl = _hold(law, far)
    state = JointState(scene.q_start, np.zeros(7), np.zeros(7))
    first = ctl.update(state, 0.0)
    assert first.rho_d[2] == pytest.approx(-(scene.surface.d_max - gains.d_margin))
    assert np.all(np.abs(first.tau) <= scene.robot.tau_max)
    fast = JointState(scene.q_start, np.full(7, 1.5), np.zeros(7))  # big damping torque
    unlimited = law.torque(fast, far).tau
    second = ctl.update(fast, DT)
    assert np.abs(unlimited - first.tau).max() > 10 * 300.0 * DT  # the limit has work to do
    assert np.all(np.abs(second.tau - first.tau) <= 300.0 * DT + 1e-12)


def test_the_limiter_clamps_then_limits_the_step_and_a_fault_resets_it() -> None:
    """Against the rule written out in numpy, with commands far outside both limits."""
    from meshimp.control.limits import TorqueLimiter

    tau_max = np.array([80.0, 80.0, 60.0, 60.0, 30.0, 30.0, 20.0])
    step = np.full(7, 0.5)
    limiter = TorqueLimiter(tau_max, step)
    rng = np.random.default_rng(5)
    prev = np.zeros(7)  # no reference: a first command steps from zero torque
    for i in range(300):
        tau = rng.normal(0.0, 60.0, 7)
        fault = "non-finite torque" if i % 50 == 7 else None
        sent = np.zeros(7) if fault else tau.copy()
        out = limiter.apply(TorqueCommand(sent, fault, np.zeros(5), np.zeros(5)))
        assert out.tau is sent  # in place: the caller's buffer
        if fault:
            assert np.all(out.tau == 0.0)
            prev = np.zeros(7)
            continue
        expected = np.clip(tau, -tau_max, tau_max)
        expected = np.clip(expected, prev - step, prev + step)
        assert np.array_equal(out.tau, expected), i
        prev = expected
    limiter.reset()
    first = limiter.apply(TorqueCommand(np.full(7, 100.0), None, np.zeros(5), np.zeros(5)))
    assert np.array_equal(first.tau, step)  # after a reset: a step from zero, not 100 Nm
    held = np.linspace(-10.0, 10.0, 7)
    limiter = TorqueLimiter(tau_max, step, reference=held)
    first = limiter.apply(TorqueCommand(np.full(7, 300.0), None, np.zeros(5), np.zeros(5)))
    assert np.array_equal(first.tau, held + step)  # a step from the reference


def _golden_states(q0: np.ndarray, n: int, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """The states the golden torques were recorded with: slow joint motions around q0,
    every 37th cycle a velocity spike whose damping torque passes the limits."""
    i = np.arange(n)[:, None]
    j = np.arange(7)[None, :]
    q = q0 + 0.02 * np.sin(0.02 * i + 0.7 * j + phase)
    dq = 0.5 * np.cos(0.03 * i + 1.1 * j + phase)
    dq[i[:, 0] % 37 == 5] *= 10.0
    return q, dq


GOLDEN = np.load(Path(__file__).parent / "data" / "limited_torques.npz")
K_GOLDEN = np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0])


def _recorded_first_commands(recorded: np.ndarray) -> np.ndarray:
    """A first command (the first, and the first after a fault) was only clamped when
    these were recorded; now it steps from the limiter's reference (the gravity torque).
    With the reference pinned to the recorded command of each cycle (it is read only for
    a first command) the same rule reproduces them, and every other command is the
    arithmetic under test. The first-command rule itself: test_limits.py."""
    return np.zeros(recorded.shape[1])


def _same_torques(tau: np.ndarray, expected: np.ndarray) -> None:
    # open loop, so nothing amplifies round-off: what differs beyond it is a change
    assert np.allclose(tau, expected, rtol=1e-10, atol=1e-10), np.abs(tau - expected).max()


@pytest.mark.parametrize("with_roll", [False, True])
def test_limited_torques_are_those_recorded_with_the_laws_own_limiter(with_roll: bool) -> None:
    """The same inputs give the same limited torques as before the limits moved from the
    law to the controller (recorded with ``MeshImpedanceLaw.update`` at 4fd805f): one
    set-point, 200 cycles, a fault in the middle, clamp and rate limit both at work."""
    case = "law_roll" if with_roll else "law"
    scene = default_scene(height=0.005, tilt_rad=0.05, with_roll=with_roll)
    q0 = GOLDEN[f"{case}_q0"]
    k = np.r_[K_GOLDEN, [20.0] * with_roll]
    gains = Gains(stiffness=k, q_null=q0, tau_rate_max=np.full(7, 3000.0))
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(q0, np.zeros(7))[:2]).rho
    m = scene.task.dim
    rho_d = rho0 + np.r_[0.003, -0.002, -0.02, 0.0, 0.0, [0.5] * with_roll][:m]  # d clamped
    rho_d[3:5] = 0.0
    ctl = _hold(law, Setpoint(rho_d, np.r_[0.01, 0.0, 0.0, 0.0, 0.0, [0.0] * with_roll][:m]))
    q, dq = _golden_states(q0, 200, 0.3 if with_roll else 0.0)
    q[97, 3] = np.nan
    tau = np.empty((200, 7))
    fault = np.zeros(200, dtype=bool)
    ctl.limiter.reference = _recorded_first_commands(GOLDEN[f"{case}_tau"])
    for i in range(200):
        ctl.limiter.reference[:] = GOLDEN[f"{case}_tau"][i]
        cmd = ctl.update(JointState(q[i], dq[i], np.zeros(7)), i * DT)
        tau[i], fault[i] = cmd.tau, cmd.fault is not None
    assert np.array_equal(fault, GOLDEN[f"{case}_fault"])
    _same_torques(tau, GOLDEN[f"{case}_tau"])


def test_limited_torques_of_every_mode_are_those_recorded() -> None:
    """Five modes and five switches through ``Controller.update``, against the torques
    recorded at 4fd805f (before the kernels' arguments were grouped)."""
    from meshimp.control.modes import (
        Autonomous,
        CartesianFeedForward,
        HandsOn,
        MeshFeedForward,
        Teleop,
    )
    from meshimp.control.trajectory import Lissajous

    scene = default_scene(height=0.005, tilt_rad=0.0)
    q0 = GOLDEN["modes_q0"]
    gains = Gains(stiffness=K_GOLDEN, q_null=q0, tau_rate_max=np.full(7, 3000.0))
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(q0, np.zeros(7))[:2]).rho
    centre = (float(rho0[0]), float(rho0[1]))
    abc = (3.0, 4.0, 4.0)
    scan = Lissajous(0.01, 0.5, abc, centre, d0=0.0, d_amplitude=0.0)
    modes = {
        "hands_on": HandsOn(law, np.array([0, 0, 1000.0, 50, 50]), d=0.004),
        "autonomous": Autonomous(
            law, K_GOLDEN, Lissajous(0.01, 0.5, abc, centre, 0.002, 0.0), approach=0.02
        ),
        "teleop": Teleop(law, K_GOLDEN, d=0.004),
        "mesh_ff": MeshFeedForward(law, K_GOLDEN, scan, 2.0),
        "cartesian_ff": CartesianFeedForward(
            law, np.array([2500, 2500, 0, 50, 50, 50.0]), scan, 1.0, approach=0.02
        ),
    }
    ctl = Controller(law, modes, "hands_on", ramp_time=0.01)
    plan = {60: "autonomous", 120: "teleop", 180: "mesh_ff", 240: "cartesian_ff", 300: "hands_on"}
    q, dq = _golden_states(q0, 360, 1.0)
    tau = np.empty((360, 7))
    ctl.limiter.reference = _recorded_first_commands(GOLDEN["modes_tau"])
    for i in range(360):
        ctl.limiter.reference[:] = GOLDEN["modes_tau"][i]
        if i in plan:
            ctl.switch(plan[i])
        if 121 <= i < 170:
            ctl.teleop(i * DT, np.array([0.02, -0.01]))
        cmd = ctl.update(JointState(q[i], dq[i], np.zeros(7)), i * DT)
        assert cmd.fault is None
        tau[i] = cmd.tau
    # cartesian_ff's damping design has k_z = 0: that eigenvalue is round-off and its
    # square root a few 1e-8 Nm of damping torque, different for any other order of the
    # same arithmetic (the compiled law since; test_modes.py::test_cartesian_ff_is_eq24)
    ff = np.zeros(360, dtype=bool)
    ff[240:330] = True  # the mode, and its share of the ramp out
    # the others to a micro-Nm, not to round-off: on another CPU (an AMD EPYC against
    # the recording's) the same code and libraries gave hands-on, autonomous and mesh_ff
    # 1.2e-7, 7.7e-8, 3.4e-8 Nm apart from the recording (teleop 6e-14): their force and
    # distance terms pass round-off through ill-conditioned products that the
    # libraries' CPU-specific kernels order differently. A change of the math moves them
    # by orders of magnitude more
    assert np.allclose(tau[~ff], GOLDEN["modes_tau"][~ff], rtol=0, atol=1e-6)
    assert np.allclose(tau[ff], GOLDEN["modes_tau"][ff], rtol=0, atol=1e-7)


def test_bad_gains() -> None:
    with pytest.raises(ValueError, match="stiffness must be 5 or 6"):
        Gains(stiffness=np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="stiffness of d must be > 0"):
        Gains(stiffness=np.array([0.0, 0.0, 0.0, 50.0, 50.0]))
    with pytest.raises(ValueError, match="damping_ratio"):
        Gains(stiffness=np.array([0.0, 0.0, 1.0, 50.0, 50.0]), damping_ratio=0.0)


@pytest.mark.parametrize("with_roll", [False, True])
def test_law_matches_a_numpy_reference(with_roll: bool) -> None:
    """The compiled law (Cholesky factors, no explicit inverses) against the formula of
    ``control.controller`` written out in numpy: M^-1 and Lambda by inversion, D by
    scipy's generalized eigen-solve, the projector built as a matrix; the fade band, the
    clamped distance set-point (its rate 0 there) and the roll wrap included."""
    from meshimp.control.law import fade

    scene = default_scene(height=0.01, with_roll=with_roll)
    m = scene.task.dim
    k = np.array([2500.0, 0.0, 1000.0, 50.0, 50.0, 20.0][:m])  # s2 free: free_damping
    gains = Gains(stiffness=k, q_null=scene.q_start, free_damping=4.0, fade_width=0.02)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    d_max = scene.surface.d_max
    limit = d_max - gains.d_margin
    rng = np.random.default_rng(3)
    faded = clamped = 0
    for _ in range(30):
        q = scene.q_start + rng.normal(0.0, 0.08, 7)
        dq = rng.normal(0.0, 0.5, 7)
        dyn = scene.robot.dynamics(q, dq)
        ev = scene.task.evaluate(dyn.p, dyn.R)
        rho_d = ev.rho + rng.normal(0.0, 0.01, m)
        if with_roll:
            rho_d[5] = ev.rho[5] + rng.choice([-1.0, 1.0]) * 3.0  # wraps past +-pi
        sp = Setpoint(rho_d, rng.normal(0.0, 0.05, m), None, rng.normal(0.0, 1.0, m))
        law.reset()  # unrelated samples: no tank carried between them, alpha = alpha(d)
        cmd = law.torque(JointState(q, dq, np.zeros(7)), sp)
        assert cmd.fault is None

        J = ev.J @ dyn.J
        Minv = np.linalg.inv(dyn.M)
        Lam = np.linalg.inv(J @ Minv @ J.T)
        k0, V = scipy.linalg.eigh(np.diag(k), Lam)
        Q = np.linalg.inv(V).T
        D = Q @ np.diag(1.4 * np.sqrt(np.clip(k0, 0.0, None))) @ Q.T + np.diag(4.0 * (k == 0))
        d = ev.rho[2]
        err = rho_d - ev.rho
        if with_roll:
            err[5] = np.angle(np.exp(1j * err[5]))
        alpha = fade((abs(d) - d_max) / 0.02)
        faded += alpha < 1.0
        F = alpha * k * err
        F[2] = k[2] * (np.clip(rho_d[2], -limit, limit) - np.clip(d, -d_max, d_max))
        rho_dot_d = sp.rho_dot.copy()
        if abs(rho_d[2]) > limit:  # the clamped set-point stands still
            rho_dot_d[2] = 0.0
            clamped += 1
        F += D @ (rho_dot_d - J @ dq) + sp.f_ff
        tau0 = gains.null_stiffness * (gains.q_null - q) - gains.null_damping * dq
        Jbar = Minv @ J.T @ Lam
        tau = dyn.g + J.T @ F + (np.eye(7) - J.T @ Jbar.T) @ tau0
        # 1e-6: sqrt(k0) at the free coordinate's zero eigenvalue amplifies round-off
        assert np.allclose(cmd.tau, tau, rtol=1e-6, atol=1e-6 * np.abs(tau).max())
    assert faded > 0 and clamped > 0  # some samples in the fade band, some clamped


def test_symmetric_eigen_against_lapack() -> None:
    """Jacobi eigen-pairs of 1x1 to 6x6 symmetric matrices: dense, rank-deficient, with
    repeated eigenvalues, diagonal, scaled over 12 decades; against numpy's eigh."""
    from meshimp.control.law import symmetric_eigen

    rng = np.random.default_rng(3)
    for trial in range(600):
        m = int(rng.integers(1, 7))
        B = rng.normal(size=(m, m)) * 10.0 ** rng.uniform(-6, 6)
        S = B @ B.T if trial % 4 else B + B.T  # PSD (the damping design's) or indefinite
        if trial % 5 == 0:
            V = rng.normal(size=(m, max(m - 2, 1)))
            S = V @ V.T  # rank-deficient: zero stiffness on free coordinates
        if trial % 7 == 0:
            S = np.diag(rng.choice([0.0, 1.0, 3.0], size=m))  # repeated, already diagonal
        w, U = symmetric_eigen(S)
        scale = max(np.abs(S).max(), 1e-300)
        assert np.abs(U.T @ U - np.eye(m)).max() < 1e-13, trial
        assert np.abs(U @ np.diag(w) @ U.T - S).max() < 1e-13 * scale, trial
        assert np.abs(np.sort(w) - np.linalg.eigvalsh(S)).max() < 1e-13 * scale, trial


def test_double_diagonalization() -> None:
    """Diagonal case: D = 2 zeta sqrt(k lambda). General case against scipy's generalized
    eigen-solve (K v = k0 Lambda v, V^T Lambda V = I, so Q = V^-T): same D, and
    Lambda = A^-1."""
    from meshimp.control.law import damping_design

    lam, k = np.array([2.0, 0.5, 3.0]), np.array([100.0, 400.0, 0.0])
    D, Lam = damping_design(np.diag(1.0 / lam), k, 0.7)
    assert np.allclose(D, np.diag(2 * 0.7 * np.sqrt(k * lam)))
    assert np.allclose(Lam, np.diag(lam))
    rng = np.random.default_rng(0)
    for m in (5, 6):
        B = rng.normal(size=(m, m))
        Lam = B @ B.T + m * np.eye(m)
        kk = rng.uniform(10, 1000, m)
        kk[rng.integers(m)] = 0.0  # free coordinates get no designed damping
        A = np.linalg.inv(Lam)
        # only the upper triangle is read (pinocchio fills no more)
        D, Lam_out = damping_design(np.triu(A), kk, 0.7)
        k0, V = scipy.linalg.eigh(np.diag(kk), Lam)
        Q = np.linalg.inv(V).T
        D_ref = Q @ np.diag(2 * 0.7 * np.sqrt(np.clip(k0, 0, None))) @ Q.T
        # sqrt(k0) near the zero eigenvalue amplifies round-off: 1e-6 of the scale
        assert np.allclose(D, D_ref, rtol=1e-6, atol=1e-6 * np.abs(D_ref).max())
        assert np.allclose(Lam_out, Lam, rtol=1e-9, atol=1e-12)
        assert np.allclose(D, D.T) and np.all(np.linalg.eigvalsh(D) > -1e-9)


@pytest.mark.parametrize(
    ("posture", "lossless", "compensated"),
    [
        (False, True, 0.0),  # the task impedance alone, on a plant with no joint losses
        (True, False, 0.0),  # with the projected posture spring, on the nominal plant
        # the emulated realism's joint friction (hw_sim/realism.py, JointModel), compensated
        # in full: passive (docs/derivations.md, "Joint friction compensation") ...
        (False, False, 1.0),
        # ... and twice over, which feeds energy in
        (False, False, 2.0),
    ],
)
def test_passivity_energy_never_grows(posture: bool, lossless: bool, compensated: float) -> None:
    """Fixed set-point, no external wrench, |d| < d_max: kinetic + virtual spring energy
    never increases, checked every cycle for 10 s.

    Measured: the task impedance alone on a lossless plant falls from 0.052 J to 1e-8 J
    with no rise above 5e-24 J. With the closest point as proxy instead of the
    normal-field foot it rose by 1.3e-3 J within 3 ms (the proxy sticks over convex
    vertices, docs/derivations.md). With the posture spring, kinetic + task + posture
    energy is not a strict storage function under the dynamically consistent projection:
    on a lossless plant it rose by 2.9e-7 J in all (6e-6 of E0); on the nominal plant
    (joint damping and friction) it never rises.

    ``compensated``: the plant with the emulated joint friction, the law with a friction
    feed-forward of that many times it; at most once, the energy still never rises, at
    twice it does.
    """
    from meshimp.hw_sim.realism import JointModel

    near = default_scene(height=0.006, tilt_rad=0.02)
    k_null = np.full(7, 5.0 if posture else 0.0)
    joints = JointModel()
    gains = Gains(
        stiffness=np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0]),
        q_null=near.q_start,
        null_stiffness=k_null,
        null_damping=np.full(7, 0.5 if posture else 0.0),
        tau_rate_max=np.full(7, 1e9),
        friction_coulomb=np.full(7, compensated * joints.coulomb),
        friction_viscous=np.full(7, compensated * joints.viscous),
    )
    law = MeshImpedanceLaw(near.robot, near.task, gains, DT)
    rho0 = near.task.evaluate(*near.robot.dynamics(near.q_start, np.zeros(7))[:2]).rho
    target = rho0 + np.array([0.004, -0.003, -0.004, 0.0, 0.0])
    target[3:] = 0.0
    k = gains.stiffness
    energy, inside = [], []

    def record(i, m, d, cmd):  # type: ignore[no-untyped-def]
        q, dq = d.qpos.copy(), d.qvel.copy()
        dyn = near.robot.dynamics(q, dq)
        rho = near.task.evaluate(dyn.p, dyn.R).rho
        inside.append(abs(rho[2]) < near.surface.d_max)
        e = target - rho
        v_null = 0.5 * np.sum(k_null * (gains.q_null - q) ** 2)
        energy.append(0.5 * dq @ dyn.M @ dq + 0.5 * np.sum(k * e * e) + v_null)

    friction = (joints.coulomb, joints.viscous) if compensated else None
    _run(near, law, Setpoint(target, np.zeros(5)), 10.0, record, lossless, friction)
    E = np.array(energy)
    if compensated > 1.0:  # it rises while the probe is still inside d_max
        assert np.diff(E)[inside[:-1]].max() > 1e-6 * E[0]
        return
    assert all(inside)
    assert np.diff(E).max() < 1e-12 * E[0], f"energy rose by {np.diff(E).max():.3g} J"
    if lossless:
        assert E[-1] < 1e-4 * E[0]  # and it settles (friction holds a residual spring)


def test_a_second_robot_runs_the_same_controller() -> None:
    """The Panda (URDF, fingers locked) settles onto the phantom under the same law,
    with pinocchio's forward dynamics (ABA) as the plant."""
    import pinocchio as pin

    from meshimp.control.robot import RobotModel, inverse_kinematics
    from meshimp.control.scene import T_BASE_PHANTOM
    from meshimp.control.task import SurfaceTask
    from meshimp.geometry import SurfaceModel
    from meshimp.geometry.phantom import DEFAULT_PATH
    from tests.test_robot import _panda_urdf

    robot = RobotModel(
        _panda_urdf(), "panda_hand_tcp", {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    )
    surface = SurfaceModel.from_file(DEFAULT_PATH)
    T = T_BASE_PHANTOM.copy()
    T[0, 3] = 0.45  # nearer: the Panda's reach
    task = SurfaceTask(surface, None, T)
    sp = surface.project([0.0, 0.0, 0.1])
    p = T[:3, :3] @ (sp.point + 0.02 * sp.normal) + T[:3, 3]
    z = -(T[:3, :3] @ sp.normal)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    q0 = inverse_kinematics(
        robot,
        p,
        np.column_stack([x, np.cross(z, x), z]),
        np.array([0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.8]),
    )
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=q0)
    law = MeshImpedanceLaw(robot, task, gains, DT)
    model, data = robot.model, robot.model.createData()
    q, dq = q0.copy(), np.zeros(7)
    ctl = _hold(law, Setpoint(np.array([0.0, 0.0, 0.004, 0.0, 0.0]), np.zeros(5)))
    for i in range(int(1.5 / DT)):
        cmd = ctl.update(JointState(q, dq, np.zeros(7)), i * DT)
        assert cmd.fault is None
        ddq = pin.aba(model, data, q, dq, cmd.tau - 0.5 * dq)  # a little joint damping
        dq = dq + DT * ddq
        q = q + DT * dq
    assert abs(cmd.rho[2] - 0.004) < 1e-3
    assert np.linalg.norm(cmd.rho[3:5]) < np.radians(1.0)


def test_energy_balance_in_contact_with_a_moving_set_point_and_through_the_fade_band() -> None:
    """The stored-energy argument (docs/derivations.md, "Beyond d_max") on the
    emulator's plant (the arm without joint losses, its compliant phantom with
    friction) in closed loop: a set-point moving in s and d in contact, then a hand
    pulling the probe out past the fade band and letting it come back.

    S = kinetic + V_d + alpha V_r + tank; every cycle dS <= (P_setpoint + P_external) dt,
    P_setpoint = dV/drho_d rho_dot_d + rho_dot^T D rho_dot_d, P_external the contact's
    and the hand's power at the tip. The probe comes back with more energy in V_r than
    the tank holds: alpha lags alpha(d) for a while, then the springs are whole again.
    """
    from meshimp.bridge.inproc import InprocTransport
    from meshimp.control.law import damping_design, fade
    from meshimp.control.modes import Autonomous
    from meshimp.control.trajectory import Lissajous
    from meshimp.hw_sim.emulator import Emulator, EmulatorConfig
    from meshimp.hw_sim.faults import Hand

    near = default_scene(height=0.001, tilt_rad=0.02)
    k = np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0])
    gains = Gains(
        stiffness=k,
        q_null=near.q_start,
        null_stiffness=np.zeros(7),  # the projected posture spring: test above
        null_damping=np.zeros(7),
        tau_rate_max=np.full(7, 1e9),
    )
    law = MeshImpedanceLaw(near.robot, near.task, gains, DT)
    rho0 = near.task.evaluate(*near.robot.dynamics(near.q_start, np.zeros(7))[:2]).rho
    scan = Lissajous(0.004, 1.5, (3.0, 4.0, 4.0), (rho0[0], rho0[1]), -0.004, 0.002)
    ctl = Controller(law, {"autonomous": Autonomous(law, k, scan, approach=0.2)}, "autonomous")
    # 20 N up against the distance spring's 16 N pull back beyond d_max and 3 N sideways
    # (the s error it leaves is V_r to pay for on the way back), then 12 N to let the
    # probe come back slowly (the damping sets the speeds: some 50 mm/s)
    pull = Hand.model_validate(
        [
            {"start": 1.2, "end": 1.9, "force": [3.0, 0.0, 20.0]},
            {"start": 1.9, "end": 2.6, "force": [0.0, 0.0, 12.0]},
        ]
    )
    cfg = EmulatorConfig(
        robot=ROBOT_PATH,
        rate_hz=1.0 / DT,
        phantom_position=tuple(near.task.p_bs),
        q_start=tuple(near.q_start),
        hand=pull,
    )
    emu = Emulator(cfg, InprocTransport.pair()[0])  # its plant and contact only
    m, d = emu.m, emu.d
    m.dof_damping[:] = 0.0
    emu._friction[:] = 0.0  # (the emulator restores its joint friction every step)
    emu.braked = False
    d_max, w = law.d_max, gains.fade_width
    S, P, dist, alpha, lag, touch = [], [], [], [], [], []
    for i in range(int(round(3.4 / DT))):
        q, dq = d.qpos.copy(), d.qvel.copy()
        cmd = ctl.update(JointState(q, dq, np.zeros(7)), i * DT)
        assert cmd.fault is None, cmd.fault
        emu.tau = cmd.tau
        emu._brakes()
        emu._apply_contact()
        v = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_GEOM, emu._tip_geom, v, 0)
        p_ext = float(d.xfrc_applied[emu._probe, :3] @ v[3:])
        dyn = near.robot.dynamics(q, dq)
        ev = near.task.evaluate(dyn.p, dyn.R)
        rho, rho_d, rho_dot_d = ev.rho, cmd.rho_d, law.buffers.setpoint[1].copy()
        J = ev.J @ dyn.J
        rho_dot = J @ dq
        D, _ = damping_design(J @ np.linalg.solve(dyn.M, J.T), k, gains.damping_ratio)
        e = rho_d - rho
        a, tank = law.fade_state[0], law.fade_state[1]
        v_r = 0.5 * float(np.sum(np.delete(k * e * e, 2)))
        dsat = np.clip(rho[2], -d_max, d_max)
        v_d = 0.5 * k[2] * (dsat - rho_d[2]) ** 2 + k[2] * (dsat - rho_d[2]) * (rho[2] - dsat)
        dV_drho_d = a * k * e
        dV_drho_d[2] = k[2] * (rho_d[2] - rho[2])
        S.append(0.5 * dq @ dyn.M @ dq + v_d + a * v_r + tank)
        P.append(dV_drho_d @ rho_dot_d + rho_dot @ D @ rho_dot_d + p_ext)
        dist.append(rho[2])
        alpha.append(a)
        lag.append(fade((abs(rho[2]) - d_max) / w) - a)
        touch.append(emu._contact[0] > 0.0)
        mujoco.mj_step(m, d)
    S_, P_, dd = np.array(S), np.array(P), np.array(dist)
    gain = np.diff(S_) - P_[:-1] * DT
    scale = np.abs(P_).max() * DT
    assert np.all(gain < 0.02 * scale), f"S rose by {gain.max():.3g} J beyond the supply"
    assert np.mean(touch[int(0.3 / DT) : int(1.2 / DT)]) > 0.9  # in contact, moving
    assert dd.max() > d_max + w and np.min(alpha) == 0.0  # out past the band
    assert max(lag) > 0.2  # the tank ran dry: alpha rose as it refilled
    assert dd[-1] < d_max and alpha[-1] == 1.0  # back, the springs whole again
