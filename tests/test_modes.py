"""Every mode reaches its target in closed loop with MuJoCo; switches are bumpless.

The plant is the arm alone (no phantom contact): the probe works a few millimetres
above the surface, where every mode's target is reachable without contact physics
(contact comes with the emulator).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from meshimp.control.controller import Gains, JointState, MeshImpedanceLaw
from meshimp.control.law import D_INDEX, rotation_exp, rotation_log
from meshimp.control.modes import (
    Autonomous,
    CartesianFeedForward,
    Controller,
    HandsOn,
    MeshFeedForward,
    Mode,
    Teleop,
)
from meshimp.control.scene import ROBOT_PATH, Scene, default_scene
from meshimp.control.trajectory import Lissajous

DT = 1.0 / 3000.0
K = np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0])
K_FREE_S = np.array([0.0, 0.0, 1000.0, 50.0, 50.0])


@pytest.fixture(scope="module")
def scene() -> Scene:
    return default_scene(height=0.005, tilt_rad=0.0)


def _law(scene: Scene, rate: float = 2000.0) -> MeshImpedanceLaw:
    gains = Gains(stiffness=K, q_null=scene.q_start, tau_rate_max=np.full(7, rate))
    return MeshImpedanceLaw(scene.robot, scene.task, gains, DT)


SEED_ABC = (3.0, 4.0, 4.0)  # eq. (23)'s harmonics (a, b, c)


def _still(centre: tuple[float, float]) -> Lissajous:
    """A set-point held at ``centre`` (s) and d = 0."""
    return Lissajous(0.0, 0.12, SEED_ABC, centre, d0=0.0, d_amplitude=0.0)


def _simulate(scene, ctl, seconds, before_step=None):  # type: ignore[no-untyped-def]
    m = mujoco.MjModel.from_xml_path(str(ROBOT_PATH))
    m.opt.timestep = DT
    d = mujoco.MjData(m)
    d.qpos[:] = scene.q_start
    mujoco.mj_forward(m, d)
    log = []
    for i in range(int(round(seconds / DT))):
        t = i * DT
        if before_step is not None:
            before_step(t, m, d)
        cmd = ctl.update(JointState(d.qpos.copy(), d.qvel.copy(), np.zeros(7)), t)
        assert cmd.fault is None, cmd.fault
        d.ctrl[:] = cmd.tau
        mujoco.mj_step(m, d)
        log.append((t, cmd.rho.copy(), cmd.tau.copy()))
    return log


def test_hands_on_push_slides_along_the_surface_holding_d(scene: Scene) -> None:
    """A 10 N lateral push on the probe moves it along the surface; d stays within 2 mm."""
    law = _law(scene)
    ctl = Controller(law, {"hands_on": HandsOn(law, K_FREE_S, d=0.005)}, "hands_on")
    model = mujoco.MjModel.from_xml_path(str(ROBOT_PATH))
    probe = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "probe")
    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
    R_bs, p_bs = scene.task.R_bs, scene.task.p_bs

    def push(t, m, d):  # type: ignore[no-untyped-def]
        """10 N along world +y projected on the tangent plane under the tip, at the tip."""
        if not 0.5 <= t < 1.5:
            d.xfrc_applied[probe] = 0.0
            return
        n = R_bs @ scene.surface.query(R_bs.T @ (d.site_xpos[tip] - p_bs)).normal
        f = np.array([0.0, 1.0, 0.0]) - n[1] * n
        f *= 10.0 / np.linalg.norm(f)
        # xfrc_applied acts at the body's centre of mass: add the moment of f at the tip
        arm = d.site_xpos[tip] - d.xipos[probe]
        d.xfrc_applied[probe] = np.concatenate([f, np.cross(arm, f)])

    log = _simulate(scene, ctl, 2.0, push)
    rho = np.array([r for _, r, _ in log])
    t = np.array([t for t, _, _ in log])
    assert np.abs(rho[t > 0.3, 2] - 0.005).max() < 2e-3
    moved = np.linalg.norm(rho[-1, :2] - rho[int(0.5 / DT), :2])
    assert moved > 0.02  # slid at least 2 cm along the surface


def test_autonomous_lissajous_tracks(scene: Scene) -> None:
    law = _law(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    # the seed's eq. (23) amplitude and speed (s up to 22 mm/s), 4 s of it
    traj = Lissajous(
        amplitude=0.045,
        omega0=0.12,
        harmonics=SEED_ABC,
        centre=tuple(rho0[:2]),
        d0=0.004,
        d_amplitude=0.0,
    )
    auto = Autonomous(law, K, traj, approach=0.5)
    ctl = Controller(law, {"autonomous": auto}, "autonomous")
    log = _simulate(scene, ctl, 4.0)
    err = [r[:3] - auto.setpoint(t).rho[:3] for t, r, _ in log if t > 1.0]
    rmse = np.sqrt(np.mean(np.square(err), axis=0))
    # the seed measured 0.92 / 1.47 mm in s and 0.87 mm in d on the real arm; here
    # 1.9 / 2.2 / 0.2 mm: s lags where the surface curves (the orientation spring's
    # curvature coupling, docs/derivations.md). Bound: 2.5 mm.
    assert np.all(rmse < 2.5e-3), f"RMSE (s1, s2, d) = {rmse}"


@pytest.mark.parametrize("with_roll", [False, True])
def test_autonomous_set_point_starts_at_the_state_and_its_rate_is_its_derivative(
    with_roll: bool,
) -> None:
    """The approach blends from rho at the start (tilt zeroed, roll held) onto the
    trajectory; rho_dot is the derivative of rho throughout (central differences)."""
    scene = default_scene(height=0.005, tilt_rad=0.1, with_roll=with_roll)
    k = np.r_[K, [20.0] * with_roll]
    law = MeshImpedanceLaw(scene.robot, scene.task, Gains(k, q_null=scene.q_start), DT)
    traj = Lissajous(
        amplitude=0.02,
        omega0=0.5,
        harmonics=SEED_ABC,
        centre=(0.0, 0.0),
        d0=0.004,
        d_amplitude=0.001,
    )
    auto = Autonomous(law, k, traj, approach=0.5)
    auto.start(2.0, JointState(scene.q_start, np.zeros(7), np.zeros(7)))
    start = auto.rho0.copy()
    start[3:5] = 0.0
    assert np.allclose(auto.setpoint(2.0).rho, start, atol=1e-15)
    assert np.allclose(auto.setpoint(2.0).rho_dot, 0.0, atol=1e-15)
    h = 1e-6
    for t in np.linspace(2.0 + h, 3.5, 40):
        sp = auto.setpoint(t)
        ahead, behind = auto.setpoint(t + h), auto.setpoint(t - h)
        assert np.allclose(sp.rho_dot, (ahead.rho - behind.rho) / (2 * h), rtol=1e-5, atol=1e-7), t
        fd = (ahead.rho_dot - behind.rho_dot) / (2 * h)
        if abs(t - 2.5) > 2 * h:  # (the smoothstep is C1: its acceleration steps at its end)
            assert np.allclose(sp.rho_ddot, fd, rtol=1e-5, atol=1e-6), t
        if with_roll:
            assert sp.rho[5] == auto.rho0[5]
        if t >= 2.5:  # the approach is over: on the trajectory
            smp = traj.sample(t - 2.0)
            assert np.allclose(sp.rho[:3], [*smp.s, smp.d], atol=1e-15)
            assert np.all(sp.rho[3:5] == 0.0)


def test_teleop_integrates_commands_and_the_deadman_stops(scene: Scene) -> None:
    law = _law(scene)
    tele = Teleop(law, K, d=0.005, v_max=0.05, deadman=0.2)
    ctl = Controller(law, {"teleop": tele}, "teleop")

    def operator(t, m, d):  # type: ignore[no-untyped-def]
        if t < 1.0:
            tele.set_velocity(t, np.array([0.02, 0.0]))

    log = _simulate(scene, ctl, 2.5, operator)
    s_d_final = tele.rho_d[:2].copy()
    rho = np.array([r for _, r, _ in log])
    # 1 s at 20 mm/s, plus at most the deadman's 0.2 s of the last command
    travelled = s_d_final[0] - rho[0, 0]
    assert 0.0195 < travelled < 0.0245
    assert abs(rho[-1, 0] - s_d_final[0]) < 2e-3  # the probe followed
    with pytest.raises(ValueError, match="teleop command"):
        tele.set_velocity(3.0, np.array([np.nan, 0.0]))


@pytest.mark.parametrize("big", [1e200, 1.7e308])
def test_teleop_clamps_a_speed_whose_norm_overflows(scene: Scene, big: float) -> None:
    """A huge command is clamped to v_max along its direction, not lost: its norm is inf
    in floating point, and v * v_max / inf was zero velocity."""
    tele = Teleop(_law(scene), K, d=0.005, v_max=0.05)
    tele.set_velocity(0.0, np.array([big, -big]))
    assert np.allclose(tele.v, [0.05 / np.sqrt(2), -0.05 / np.sqrt(2)], rtol=1e-12)
    tele.set_velocity(0.0, np.array([0.0, -big]))
    assert np.array_equal(tele.v, [0.0, -0.05])


def test_mesh_ff_pushes_along_minus_d(scene: Scene) -> None:
    """k_d = 0 and 2 N feed-forward: in free space the probe moves towards the surface."""
    law = _law(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    mode = MeshFeedForward(law, K, _still(tuple(rho0[:2])), 2.0)
    ctl = Controller(law, {"mesh_ff": mode}, "mesh_ff")
    log = _simulate(scene, ctl, 0.3)
    assert log[-1][1][2] < rho0[2] - 2e-3


def test_cartesian_ff_reaches_the_pose(scene: Scene) -> None:
    law = _law(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    target = _still((rho0[0] + 0.01, rho0[1]))
    mode = CartesianFeedForward(
        law, np.array([2500, 2500, 0, 50, 50, 50.0]), target, 0.0, approach=0.5
    )
    ctl = Controller(law, {"cartesian_ff": mode}, "cartesian_ff")
    log = _simulate(scene, ctl, 2.0)
    assert abs(log[-1][1][0] - (rho0[0] + 0.01)) < 1.5e-3  # s1 moved 10 mm
    assert np.degrees(2 * np.arcsin(np.linalg.norm(log[-1][1][3:5]) / 2)) < 1.0


def _eq24(mode: CartesianFeedForward, t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Eq. (24) in the base frame with pinocchio and numpy, written independently of the
    kernel: tau = g + J^T [F_d + K (x_d - x) + D (x_dot_d - x_dot)] + (I - J^T Jbar^T)
    tau0, D by double diagonalization (Lambda = Q Q^T, K = Q diag(k0) Q^T) from an
    eigen-solve."""
    law, task = mode.law, mode.law.task
    R0, p0 = mode.anchor[0:3], mode.anchor[3]

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        tau = t - mode.t0
        p_s, n_s = task.surface.at_s(mode.traj.sample(tau).s)
        p, z = task.R_bs @ p_s + task.p_bs, -(task.R_bs @ n_s)
        x = R0[:, 0] - (R0[:, 0] @ z) * z  # the probe's roll kept
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        if tau < mode.approach:
            a = (tau / mode.approach) ** 2 * (3 - 2 * tau / mode.approach)
            p, R = p0 + a * (p - p0), R0 @ pin.exp3(a * pin.log3(R0.T @ R))
        return p, R

    dyn = law.robot.dynamics(q, dq)
    h = mode.FF_STEP
    (p_d, R_d), (p_n, R_n) = pose(t), pose(t + h)
    v_d = np.r_[(p_n - p_d) / h, pin.log3(R_n @ R_d.T) / h]
    err = np.r_[p_d - dyn.p, pin.log3(R_d @ dyn.R.T)]
    Rb = scipy.linalg.block_diag(R_d, R_d)
    K = Rb @ np.diag(mode.k) @ Rb.T
    Minv = np.linalg.inv(dyn.M)
    Lambda = np.linalg.inv(dyn.J @ Minv @ dyn.J.T)
    C = np.linalg.cholesky(Lambda)
    k0, U = np.linalg.eigh(np.linalg.solve(C, np.linalg.solve(C, K).T))
    Q = C @ U
    D = Q @ np.diag(2 * law.gains.damping_ratio * np.sqrt(np.maximum(k0, 0))) @ Q.T
    F = K @ err + D @ (v_d - dyn.J @ dq) + np.r_[mode.force * R_d[:, 2], 0, 0, 0]
    tau0 = law.k_null * (law.q_null - q) - law.d_null * dq
    Jbar = Minv @ dyn.J.T @ Lambda
    return dyn.g + dyn.J.T @ F + tau0 - dyn.J.T @ (Jbar.T @ tau0)


@pytest.mark.parametrize(
    "stiffness, rtol",
    [
        # every k > 0: the kernel agrees to round-off
        ([2500, 1500, 800, 50, 40, 30.0], 1e-12),
        # the seed's k_z = 0: that eigenvalue of the damping design is round-off (1e-13
        # of the others), and its square root, 1e-7 of theirs, gives both damping
        # matrices a different few 1e-7 there
        ([2500, 2500, 0, 50, 50, 50.0], 1e-6),
    ],
)
def test_cartesian_ff_is_eq24(scene: Scene, stiffness: list[float], rtol: float) -> None:
    """The compiled law against eq. (24) computed in numpy on random states, during the
    approach (blended from the start pose) and after; the cycle's tool pose and rho in
    the law's buffers."""
    law = _law(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    traj = Lissajous(0.03, 0.5, SEED_ABC, tuple(rho0[:2]), d0=0.0, d_amplitude=0.0)
    mode = CartesianFeedForward(law, np.array(stiffness), traj, 2.5, approach=0.5)
    rng = np.random.default_rng(11)
    for trial in range(40):
        q0 = scene.q_start + rng.uniform(-0.3, 0.3, 7)
        mode.start(0.2, JointState(q0, np.zeros(7), np.zeros(7)))
        q, dq = q0 + rng.uniform(-0.05, 0.05, 7), rng.uniform(-0.5, 0.5, 7)
        t = 0.2 + (rng.uniform(0.0, 0.5) if trial % 2 else rng.uniform(0.5, 3.0))
        cmd = mode.command(t, JointState(q, dq, np.zeros(7)))
        assert cmd.fault is None
        ref = _eq24(mode, t, q, dq)
        np.testing.assert_allclose(cmd.tau, ref, rtol=0, atol=rtol * np.abs(ref).max())
        p, R = scene.robot.tool_pose(q)
        np.testing.assert_allclose(law.buffers.pose[3], p, atol=1e-12)
        np.testing.assert_allclose(law.buffers.pose[0:3], R, atol=1e-12)
        np.testing.assert_allclose(cmd.rho, scene.task.evaluate(p, R).rho, atol=1e-12)


def test_rotation_log_and_exp_are_accurate() -> None:
    """control.law's compiled rotation log and exp against scipy's rotation vectors (by
    quaternions), at random angles and where their series and the log's near-pi branch
    take over; to round-off throughout (pinocchio's log3 loses digits past 2.5 rad,
    4.7e-11 at 3.14)."""
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.r_[
        rng.uniform(0, np.pi - 1e-6, 300),
        10.0 ** rng.uniform(-9, -2, 50),
        np.pi - 10.0 ** rng.uniform(-6, -1, 50),
    ]
    for w in axes * angles[:, None]:
        R = Rotation.from_rotvec(w).as_matrix()
        np.testing.assert_allclose(rotation_exp(w), R, rtol=0, atol=1e-15)
        np.testing.assert_allclose(rotation_log(R), w, rtol=0, atol=1e-14)


def test_every_mode_leaves_the_cycles_tool_pose_in_the_laws_pose_buffer(scene: Scene) -> None:
    """The service reports the tip (``meshimp ctl touch``) from the law's pose buffer: a
    mode that does not run the mesh law (cartesian_ff) writes its own forward kinematics
    there too, or a touch would record zeros or a pose from before a switch."""
    law = _law(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    modes = {
        "cartesian_ff": CartesianFeedForward(
            law, np.array([2500, 2500, 0, 50, 50, 50.0]), _still(tuple(rho0[:2])), 0.0
        ),
        "hands_on": HandsOn(law, K_FREE_S, d=0.005),
    }
    ctl = Controller(law, modes, "cartesian_ff", ramp_time=0.01)
    rng = np.random.default_rng(3)
    for k in range(6):
        if k == 3:
            ctl.switch("hands_on")
        q = scene.q_start + rng.uniform(-0.2, 0.2, 7)
        ctl.update(JointState(q, np.zeros(7), np.zeros(7)), 0.1 * k)
        p, R = scene.robot.tool_pose(q)
        np.testing.assert_allclose(law.buffers.pose[3], p, atol=1e-12)
        np.testing.assert_allclose(law.buffers.pose[0:3], R, atol=1e-12)


def _switching(scene: Scene, plan: dict[float, str], seconds: float):  # type: ignore[no-untyped-def]
    """hands_on, autonomous and teleop (a 0.3 s ramp, the rate limiter out of the way),
    switched at ``plan``'s times in closed loop: the controller, each cycle's torque and
    (t, mode, the mode pending) before each cycle."""
    law = _law(scene, rate=1e9)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    modes = {
        "hands_on": HandsOn(law, K_FREE_S, d=0.005),
        "autonomous": Autonomous(
            law, K, Lissajous(0.01, 0.5, SEED_ABC, tuple(rho0[:2]), 0.002, 0.0)
        ),
        "teleop": Teleop(law, K, d=0.004),
    }
    ctl = Controller(law, modes, "hands_on", ramp_time=0.3)
    seen = []

    def switcher(t, m, d):  # type: ignore[no-untyped-def]
        seen.append((t, ctl.mode.name, ctl.pending))
        for ts, name in plan.items():
            if abs(t - ts) < DT / 2:
                ctl.switch(name)

    log = _simulate(scene, ctl, seconds, switcher)
    return ctl, np.array([x for _, _, x in log]), seen


def test_switches_are_bumpless(scene: Scene) -> None:
    """hands_on -> autonomous -> teleop -> hands_on: the largest per-cycle torque change
    at a switch stays under 0.05 Nm."""
    plan = {0.6: "autonomous", 1.4: "teleop", 2.0: "hands_on"}
    ctl, tau, _ = _switching(scene, plan, 2.6)
    step = np.abs(np.diff(tau, axis=0)).max(axis=1)
    t = DT * np.arange(1, len(tau))
    for ts in plan:
        window = (t > ts - 0.01) & (t < ts + 0.05)
        assert step[window].max() < 0.05, f"torque step {step[window].max():.3f} Nm at {ts} s"
    with pytest.raises(ValueError, match=r"unknown mode 'scan'.*autonomous"):
        ctl.switch("scan")


def test_a_switch_during_a_ramp_waits_for_it_and_the_last_request_wins(scene: Scene) -> None:
    """Switches asked for 0.1 s and 0.15 s into a 0.3 s ramp: the torque is, to the bit,
    that of the second switch asked for when the ramp has ended (teleop, replaced while
    it waited, never runs), so no step at the requests (cutting the ramp short dropped
    its old mode's share at once: 0.42 Nm in a cycle, the rate limiter out of the way)."""
    _, tau, seen = _switching(scene, {0.6: "autonomous", 0.7: "teleop", 0.75: "hands_on"}, 1.3)
    # (asked for at the ramp's end)
    _, after, _ = _switching(scene, {0.6: "autonomous", 0.9 + DT / 4: "hands_on"}, 1.3)
    np.testing.assert_array_equal(tau, after)
    assert all(name != "teleop" for _, name, _ in seen) and seen[-1][1] == "hands_on"
    waiting = [(name, pending) for t, name, pending in seen if 0.76 <= t < 0.9]
    assert set(waiting) == {("autonomous", "hands_on")}  # (and the status says so)
    step = np.abs(np.diff(tau, axis=0)).max(axis=1)
    for ts in (0.7, 0.75, 0.9):
        i = int(round(ts / DT))
        assert step[i - 30 : i + 150].max() < 0.05, ts


@pytest.mark.parametrize(("field", "value"), [("q", np.nan), ("dq", np.inf), ("dq", -np.inf)])
def test_a_non_finite_state_is_a_fault_before_any_mode_runs(
    scene: Scene, field: str, value: float
) -> None:
    law = _law(scene)
    hands_on = HandsOn(law, np.array([0, 0, 1000.0, 50, 50]), -0.003)
    ctl = Controller(law, {"hands_on": hands_on}, "hands_on")
    q, dq = scene.q_start.copy(), np.zeros(7)
    (q if field == "q" else dq)[2] = value
    cmd = ctl.update(JointState(q, dq, np.zeros(7)), 0.0)
    assert cmd.fault == "non-finite joint state" and np.all(cmd.tau == 0.0)


def _band_modes(law: MeshImpedanceLaw, scene: Scene) -> dict[str, Mode]:
    """One mode of each kind on ``law``, with springs that hold energy where the probe
    is (the s set-point 2 cm off, the tilt zeroed), so the fade's tank is in play."""
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    off = Lissajous(0.01, 0.5, SEED_ABC, (rho0[0] + 0.02, rho0[1]), 0.002, 0.0)
    k_cartesian = np.array([2500, 2500, 0, 50, 50, 50.0])
    return {
        "hands_on": HandsOn(law, K_FREE_S, d=0.005),
        "autonomous": Autonomous(law, K, off, approach=0.05),
        "teleop": Teleop(law, K, d=0.004),
        "mesh_ff": MeshFeedForward(law, K, off, 2.0),
        "cartesian_ff": CartesianFeedForward(law, k_cartesian, off, 1.0),
    }


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("autonomous", "hands_on"),
        ("hands_on", "mesh_ff"),
        ("mesh_ff", "teleop"),
        ("hands_on", "cartesian_ff"),
        ("cartesian_ff", "autonomous"),
    ],
)
def test_a_switch_leaves_the_law_as_the_new_mode_alone_would(old: str, new: str) -> None:
    """The probe in the fade band (d_max < d < d_max + fade_width), moving, the tank dry
    (alpha 0.2, as when it came back with more energy than the tank held): through a
    switch's ramp, the law's fade state (alpha, tank), search hint, tool pose, rho,
    set-point rows and tracking force after each cycle are those of a second law on
    which only the new mode runs, on the same states from the same law state at the
    switch, bit for bit. The old mode's evaluation for the blend neither steps the fade
    a second time (nor adds the damping's refill twice) nor leaves its own buffers."""
    scene = default_scene(height=0.016, tilt_rad=0.1)
    gains = Gains(K, q_null=scene.q_start, tracking_window=1e-3, tracking_force_max=5.0)
    gains = dataclasses.replace(gains, tracking_torque_max=0.5)
    law, ref_law = (MeshImpedanceLaw(scene.robot, scene.task, gains, DT) for _ in range(2))
    ref = _band_modes(ref_law, scene)[new]
    ramp = 0.02  # 60 cycles
    ctl = Controller(law, _band_modes(law, scene), old, ramp_time=ramp)
    u = np.random.default_rng(1).normal(size=7)
    u *= 0.02 / np.linalg.norm(u)
    w = 2 * np.pi * 3.0

    def state(i: int) -> JointState:
        t = i * DT
        return JointState(scene.q_start + np.sin(w * t) * u, w * np.cos(w * t) * u, np.zeros(7))

    switch_at = 30
    for i in range(switch_at):
        if i == 10:
            law.fade_state[:2] = (0.2, 0.0)
        assert ctl.update(state(i), i * DT).fault is None
    ctl.switch(new)
    ref_law.fade_state[:] = law.fade_state
    ref_law._hint = law._hint
    ref.start(switch_at * DT, state(switch_at))
    alphas = []
    for i in range(switch_at, switch_at + int(ramp / DT) + 5):
        t = i * DT
        assert ctl.update(state(i), t).fault is None
        d = scene.task.rho[D_INDEX]
        assert law.d_max < d < law.d_max + gains.fade_width, d  # in the band
        got = (
            law.fade_state[:2].copy(),
            law._hint,
            law.buffers.pose.copy(),
            scene.task.rho.copy(),
            law.buffers.setpoint.copy(),
            law.tracking.copy(),
        )
        assert ref.command(t, state(i)).fault is None
        want = (ref_law.fade_state[:2], ref_law._hint, ref_law.buffers.pose, scene.task.rho)
        np.testing.assert_array_equal(got[0], want[0], err_msg=f"alpha, tank: cycle {i}")
        assert got[1] == want[1], f"hint: cycle {i}"
        np.testing.assert_array_equal(got[2], want[2], err_msg=f"tool pose: cycle {i}")
        np.testing.assert_array_equal(got[3], want[3], err_msg=f"rho: cycle {i}")
        if new != "cartesian_ff":  # (eq. 24 writes no set-point rows nor tracking force)
            np.testing.assert_array_equal(got[4], ref_law.buffers.setpoint, f"set-point: {i}")
            np.testing.assert_array_equal(got[5], ref_law.tracking, f"tracking: cycle {i}")
        alphas.append(got[0][0])
    if "cartesian_ff" not in (old, new):
        # the dry tank pays a little alpha back every cycle: the case that steps
        assert alphas[-1] > alphas[0]
