"""The emulator's realism models (``emulator.realism``, hw_sim/realism.py) each do what
they say, in the real MuJoCo emulator: the body the probe touches is the registration-
moved, deformed one, not the controller's mesh; the tissue relaxes as a standard linear
solid and its friction sticks, stretches and slides with mu N plus the viscous term; the
F/T reading carries the drawn bias and the noise; joint friction needs a torque to move.
Against independent truth: the closed form of the phantom, the models' equations."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshimp.bridge import protocol as P
from meshimp.bridge.transport import Transport
from meshimp.geometry import phantom
from meshimp.hw_sim import emulator as E
from meshimp.hw_sim.faults import EmulatorSection
from meshimp.hw_sim.realism import (
    BodyModel,
    JointModel,
    RandomSurface,
    Realism,
    SensorModel,
    TissueModel,
)

ROBOT = Path(__file__).resolve().parent.parent / "config/robots/miro.xml"
ORIGIN = (0.55, 0.0, 0.0)
NONE: dict[str, Any] = {"body": None, "tissue": None, "sensor": None, "joints": None}


class Queue(Transport):
    """The controller's side in the test's own thread: frames queued before a step are
    there for it; the states the arm sent are kept."""

    def __init__(self) -> None:
        super().__init__()
        self.inbox: list[tuple[int, bytes]] = []
        self.states: list[P.ArmState] = []

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        if frame_id == P.STATE_ID:
            self.states.append(P.decode_state(payload))

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        return self.inbox.pop(0) if self.inbox else None


def _emulator(realism: Realism | None, **kw: Any) -> E.Emulator:
    cfg = E.EmulatorConfig(
        robot=ROBOT, rate_hz=3000.0, phantom_position=ORIGIN, realism=realism, wait_s=1e-4, **kw
    )
    return E.Emulator(cfg, Queue())


def _only(**models: Any) -> Realism:
    return Realism(**{**NONE, **models})


def _place(emu: E.Emulator, centre: np.ndarray, vel: np.ndarray | None = None) -> None:
    """Joints such that the tip sphere's centre is at ``centre`` moving at ``vel`` (IK on
    MuJoCo's kinematics)."""
    m, d, g = emu.m, emu.d, emu._tip_geom
    jac = np.zeros((3, m.nv))
    for _ in range(100):
        mujoco.mj_forward(m, d)
        err = centre - d.geom_xpos[g]
        if np.linalg.norm(err) < 1e-10:
            break
        mujoco.mj_jacGeom(m, d, jac, None, g)
        d.qpos[:] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-9 * np.eye(3), err)
    assert np.linalg.norm(centre - d.geom_xpos[g]) < 1e-9
    mujoco.mj_jacGeom(m, d, jac, None, g)
    d.qvel[:] = np.linalg.pinv(jac) @ (np.zeros(3) if vel is None else vel)
    mujoco.mj_forward(m, d)


def _normal(x: float, y: float) -> np.ndarray:
    """The closed form's unit normal at (x, y), by central differences."""
    e = 1e-6
    gx = float(
        phantom.height(np.array(x + e), np.array(y)) - phantom.height(np.array(x - e), np.array(y))
    ) / (2 * e)
    gy = float(
        phantom.height(np.array(x), np.array(y + e)) - phantom.height(np.array(x), np.array(y - e))
    ) / (2 * e)
    return np.array([-gx, -gy, 1.0]) / math.hypot(1.0, gx, gy)


def _normal_force(emu: E.Emulator) -> float:
    emu._apply_contact()
    return emu._contact[0]


def test_the_probe_touches_the_registration_moved_body_not_the_mesh() -> None:
    """Offset 5 mm, rotation 3 degrees (the seed's directions): a sphere 0.5 mm outside
    the moved surface feels nothing and 1 mm inside it k_O * 1 mm, where the closed form
    moved by the drawn R, t puts the surface; the ideal emulator at the same points
    answers by the mesh's surface instead."""
    spec = BodyModel(offset=0.005, rotation=math.radians(3.0), shape=None, noise=None)
    emu, ideal = _emulator(_only(body=spec, seed=7)), _emulator(None)
    t, rv = emu.body.offset, emu.body.rotvec
    assert np.linalg.norm(t) == pytest.approx(0.005) and np.linalg.norm(rv) == pytest.approx(
        math.radians(3.0)
    )
    R = Rotation.from_rotvec(rv).as_matrix()
    r = emu._tip_radius
    differ = []
    for x, y in ((0.02, -0.03), (-0.06, 0.03), (0.08, 0.0), (0.0, -0.06)):
        z, n = float(phantom.height(np.array(x), np.array(y))), _normal(x, y)
        body = np.array(ORIGIN) + t  # the body frame's origin, rotated by R
        _place(emu, body + R @ _above(x, y, z, n, -0.0005, r))
        assert _normal_force(emu) == 0.0
        _place(emu, body + R @ _above(x, y, z, n, 0.001, r))
        assert _normal_force(emu) == pytest.approx(3000.0 * 0.001, rel=1e-3)
        _place(ideal, body + R @ _above(x, y, z, n, 0.001, r))
        ideal._apply_contact()
        differ.append(abs(ideal._contact[1] - 0.001))
    assert max(differ) > 0.002  # the mesh's surface is millimetres away from the body's


def test_shape_error_and_scan_noise_have_their_rms_and_the_probe_touches_them() -> None:
    spec = BodyModel(offset=0.0, rotation=0.0)
    emu = _emulator(_only(body=spec))
    X, Y = np.meshgrid(np.linspace(-1, 1, 801), np.linspace(-1, 1, 801))
    err = emu.body.height(X, Y) - phantom.height(X, Y)
    assert spec.shape is not None and spec.noise is not None
    expect = math.hypot(spec.shape.rms, spec.noise.rms)
    assert np.sqrt(np.mean(err**2)) == pytest.approx(expect, rel=0.05)
    assert abs(err.mean()) < 0.1 * expect
    # the probe touches the deformed surface (its normal by central differences here)
    e = 1e-6
    for x, y in ((0.03, 0.01), (-0.04, -0.05)):
        z, zx, zy = (
            float(emu.body.height(np.array(x + dx), np.array(y + dy)))
            for dx, dy in ((0, 0), (e, 0), (0, e))
        )
        n = np.array([-(zx - z) / e, -(zy - z) / e, 1.0])
        n /= np.linalg.norm(n)
        assert abs(z - float(phantom.height(np.array(x), np.array(y)))) > 1e-5
        _place(emu, np.array(ORIGIN) + _above(x, y, z, n, -0.0003, emu._tip_radius))
        assert _normal_force(emu) == 0.0
        _place(emu, np.array(ORIGIN) + _above(x, y, z, n, 0.001, emu._tip_radius))
        assert _normal_force(emu) == pytest.approx(3.0, rel=1e-3)


def _above(x: float, y: float, z: float, n: np.ndarray, depth: float, r: float) -> np.ndarray:
    """A sphere centre above the surface point (x, y, z) (unit normal n) such that the
    emulator's depth, r - (centre_z - z) n_z, is ``depth`` (in the surface's frame)."""
    return np.array([x, y, z + (r - depth) / n[2]])


def _surface_point(x: float, y: float, depth: float, r: float) -> np.ndarray:
    z = float(phantom.height(np.array(x), np.array(y)))
    return np.array(ORIGIN) + _above(x, y, z, _normal(x, y), depth, r)


def test_the_tissue_relaxes_as_a_standard_linear_solid() -> None:
    """A held indentation of 2 mm: the force starts at (k_O + k_relax) d and relaxes to
    k_O d with tau_relax: k_O d + k_relax d exp(-t / tau)."""
    spec = TissueModel(k_relax=1500.0, tau_relax=0.05)
    emu = _emulator(_only(tissue=spec), d_object=0.0)
    _place(emu, _surface_point(0.01, 0.0, 0.002, emu._tip_radius))
    depth = emu.body.contact(emu.d.geom_xpos[emu._tip_geom], emu._tip_radius, 0.0)[0]
    forces = np.array([_normal_force(emu) for _ in range(900)])
    t = emu.dt * np.arange(1, 901)
    model = 3000.0 * depth + 1500.0 * depth * np.exp(-t / 0.05)
    assert forces == pytest.approx(model, rel=2e-3)
    assert forces[-1] == pytest.approx(3000.0 * depth, rel=0.01)


def _slide(emu: E.Emulator, speed: float, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tip 1 mm deep sliding along +x over the phantom at ``speed``: per step the
    normal force, the tangential force on the probe along x-hat's tangent, the way slid."""
    r, fn, ft, way = emu._tip_radius, [], [], []
    x0 = -0.02
    for i in range(steps):
        x = x0 + speed * emu.dt * i
        p = _surface_point(x, 0.0, 0.001, r)
        ahead = _surface_point(x + 1e-6, 0.0, 0.001, r)
        tangent = (ahead - p) / np.linalg.norm(ahead - p)
        _place(emu, p, speed * tangent)
        emu._apply_contact()
        n = _normal(x, 0.0)
        force = emu.d.xfrc_applied[emu._probe, :3]
        fn.append(emu._contact[0])
        ft.append(float(force @ tangent))
        way.append(speed * emu.dt * i)
        assert abs(force @ np.cross(n, tangent)) < 1e-6  # nothing sideways
    return np.array(fn), np.array(ft), np.array(way)


def test_the_skin_sticks_stretches_laterally_then_slides_with_mu_n_plus_viscous() -> None:
    """Sliding at 20 mm/s, 1 mm deep: first the skin sticks and stretches (the force
    k_lateral times the way slid, plus d_lateral v), then it slides: the friction
    opposes the motion with mu N + d_lateral v."""
    spec = TissueModel(k_relax=0.0, k_lateral=500.0, d_lateral=5.0)
    emu = _emulator(_only(tissue=spec), friction=0.3, d_object=0.0)
    v = 0.02
    fn, ft, way = _slide(emu, v, 450)
    stick = 0.3 * fn / 500.0 > way + v * emu.dt  # the stretch is below its limit
    assert stick[:20].all() and not stick[-100:].any()
    k = np.flatnonzero(stick)[5:]
    assert ft[k] == pytest.approx(-(500.0 * (way[k] + v * emu.dt) + 5.0 * v), abs=1e-3)
    assert ft[-100:] == pytest.approx(-(0.3 * fn[-100:] + 5.0 * v), abs=1e-3)
    # the ideal tissue: smoothed Coulomb alone, mu N at once
    ideal = _emulator(None, friction=0.3, d_object=0.0)
    fn0, ft0, _ = _slide(ideal, v, 5)
    assert ft0 == pytest.approx(-0.3 * fn0 * v / (v + 1e-3), abs=1e-3)


def _wrenches(emu: E.Emulator, steps: int) -> np.ndarray:
    for _ in range(steps):
        emu.step()
    return np.array([s.wrench for s in emu.link.states])  # type: ignore[attr-defined]


def test_the_ft_reading_carries_the_drawn_bias_and_the_noise() -> None:
    """The braked arm in the air, the wrench of the state frames against the ideal
    emulator's (the same physics): its mean is the bias the seed drew, its spread the
    noise (both beside the protocol's 0.02 N / 0.0025 Nm quantization)."""
    spec = SensorModel(force_noise=0.1, torque_noise=0.01, force_bias=0.3, torque_bias=0.02)
    real, ideal = _emulator(_only(sensor=spec, seed=3)), _emulator(None)
    n = 3000
    diff = _wrenches(real, n) - _wrenches(ideal, n)
    bias = real.sensor.bias
    assert np.abs(bias[:3]).max() > 0.1  # a bias worth the name was drawn
    sigma = np.array([0.1] * 3 + [0.01] * 3)
    quantum = np.array([0.02] * 3 + [0.0025] * 3)
    assert (np.abs(diff.mean(axis=0) - bias) < 4 * sigma / math.sqrt(n) + quantum / 2).all()
    assert diff.std(axis=0) == pytest.approx(sigma, rel=0.1)
    assert real.summary()["realism"]["wrench_bias"] == pytest.approx(bias.tolist())


def _spin(emu: E.Emulator, tau1: float, steps: int) -> float:
    """Joint 1 (the vertical axis) under ``tau1`` beyond the gravity compensation of
    every joint, from rest, brought in at 900 Nm/s (the drives fault on a step beyond
    their 1000); returns how far it turned (rad)."""
    q = emu.link  # type: ignore[assignment]
    q.inbox.append((P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, P.CMD_ENABLE, 1, 0)))
    q0 = float(emu.d.qpos[0])
    for i in range(steps):
        tau = emu.d.qfrc_bias.copy()
        tau[0] += min(tau1, 0.3 * (i + 1))
        frame = P.encode_torque(P.TorqueFrame(emu.seq % 256, P.FLAG_ENABLE, tau))
        q.inbox.append((P.TORQUE_ID, frame))
        emu.step()
    assert not emu.braked and emu.missed == 0
    return float(emu.d.qpos[0]) - q0


def test_joint_friction_needs_a_torque_to_move() -> None:
    """Coulomb 0.3 Nm: half of it leaves joint 1 nearly at rest (MuJoCo's friction is a
    soft constraint and creeps: 0.7 mrad in 0.3 s here), twice it turns the joint (15
    mrad); the ideal arm (the MJCF's 0.05 Nm) turns under the half already (8 mrad)."""
    joints = JointModel(coulomb=0.3, viscous=0.3)
    half = _spin(_emulator(_only(joints=joints), t_wd=0.01), 0.15, 900)
    twice = _spin(_emulator(_only(joints=joints), t_wd=0.01), 0.6, 900)
    ideal = _spin(_emulator(None, t_wd=0.01), 0.15, 900)
    assert abs(half) < 0.1 * abs(twice)
    assert abs(ideal) > 10 * abs(half)


def test_joint_viscous_friction_decays_a_spin_at_its_rate() -> None:
    """No Coulomb, viscous b: joint 1 spun at 0.5 rad/s with the others held slows as
    exp(-b (M^-1)_11 t) (M the joint-space inertia, with the MJCF's armature)."""
    emu = _emulator(_only(joints=JointModel(coulomb=0.0, viscous=2.0)), t_wd=0.01)
    emu.d.qvel[0] = 0.5
    mujoco.mj_forward(emu.m, emu.d)
    minv = np.zeros((emu.m.nv, emu.m.nv))
    mujoco.mj_solveM(emu.m, emu.d, minv, np.eye(emu.m.nv))
    rate = 2.0 * minv[0, 0]
    emu.braked = False  # released without the protocol: the spin starts at once
    emu.enabled = True
    w0 = float(emu.d.qvel[0])
    steps = 30  # 10 ms: before the other joints, dragged along, change the inertia seen
    for _ in range(steps):
        emu.tau = emu.d.qfrc_bias.copy()
        emu.untorqued = 0
        emu._brakes()
        mujoco.mj_step(emu.m, emu.d)
    expect = w0 * math.exp(-rate * steps * emu.dt)
    assert float(emu.d.qvel[0]) == pytest.approx(expect, rel=0.03)
    assert expect < 0.95 * w0  # it did slow


def test_realism_is_off_unless_asked_and_its_ranges_are_checked() -> None:
    assert EmulatorSection().realism is None
    on = EmulatorSection.model_validate({"realism": {}})
    assert on.realism == Realism() and on.realism.body is not None
    off = EmulatorSection.model_validate({"realism": {"sensor": None}})
    assert off.realism is not None and off.realism.sensor is None
    for bad in (
        {"body": {"offset": 0.5}},
        {"body": {"shape": {"rms": 0.001, "wavelength": [0.1, 0.05]}}},
        {"tissue": {"tau_relax": 0.0}},
        {"sensor": {"force_noise": -1.0}},
        {"joints": {"coulomb": 100.0}},
        {"seed": -1},
    ):
        with pytest.raises(ValueError):
            EmulatorSection.model_validate({"realism": bad})


def test_the_body_offset_along_the_normal_is_the_registration_where_it_is_known() -> None:
    """``Body.along``: moved by t = e n(p) along the normal at a point p of the closed
    form (no rotation, no shape error), the body crosses the normal line at p + t, so
    delta(p) = e exactly; moved by a general t, delta = t . n to first order (the rest is
    of the order of the curvature times |t|^2); the body that is the mesh: delta = 0."""
    from meshimp.hw_sim.realism import Body

    spec = BodyModel(offset=0.0, rotation=0.0, shape=None, noise=None)
    pts = [(0.02, -0.03), (-0.06, 0.03), (0.08, 0.0), (0.0, -0.06), (0.1, 0.05)]
    p = np.array([[x, y, float(phantom.height(np.array(x), np.array(y)))] for x, y in pts])
    n = np.array([_normal(x, y) for x, y in pts])
    world = p + np.array(ORIGIN)
    for i in range(len(pts)):
        body = Body(spec, ORIGIN, np.random.default_rng(0))
        body.offset = 0.004 * n[i]
        assert body.along(world[i : i + 1], n[i : i + 1])[0] == pytest.approx(0.004, abs=1e-9)
    body = Body(spec, ORIGIN, np.random.default_rng(0))
    body.offset = np.array([0.0006, -0.0008, 0.0010])
    delta = body.along(world, n)
    assert np.abs(delta - n @ body.offset).max() < 20.0 * 0.0014**2  # kappa <= ~20 1/m here
    assert np.abs(Body(None, ORIGIN, np.random.default_rng(0)).along(world, n)).max() < 1e-9
    # rotated and deformed: the point p + delta n is on the body's surface
    full = Body(BodyModel(), ORIGIN, np.random.default_rng(3))
    delta = full.along(world, n)
    u = (world + delta[:, None] * n - full.origin - full.offset) @ full.R
    assert np.abs(u[:, 2] - full.height(u[:, 0], u[:, 1])).max() < 1e-9
    assert np.abs(delta).max() > 0.001  # millimetres: the registration moved it


def _on_the_phantom(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random world points of the closed form inside the mesh's footprint (a
    centimetre in from its rim) and the closed form's unit normals there."""
    rng = np.random.default_rng(seed)
    r, a = np.sqrt(rng.uniform(0.0, 1.0, n)), rng.uniform(0.0, 2.0 * math.pi, n)
    x, y = (
        (phantom.SEMI_AXES_M[0] - 0.01) * r * np.cos(a),
        (phantom.SEMI_AXES_M[1] - 0.01) * r * np.sin(a),
    )
    p = np.column_stack([x, y, phantom.height(x, y)]) + np.array(ORIGIN)
    return p, np.array([_normal(float(u), float(v)) for u, v in zip(x, y, strict=True)])


@pytest.mark.parametrize("seed", [0, 5, 11])
def test_the_body_offset_is_the_nearest_crossing_a_dense_bracket_and_brentq_find(
    seed: int,
) -> None:
    """``Body.along`` on a body with the registration, the shape error and the scan noise
    (the experiments' defaults) against brute force: g(delta) = u_z - z(u_x, u_y) on the
    line, from ``Body.height`` itself (no gradient), sampled every 20 um over +-30 mm;
    brentq on the sign change nearest the mesh (delta = 0) finds the crossing Newton
    must."""
    from scipy.optimize import brentq

    from meshimp.hw_sim.realism import Body

    body = Body(BodyModel(), ORIGIN, Realism(seed=seed).rng("body"))
    p, n = _on_the_phantom(200, seed)

    def g(i: int, delta: np.ndarray | float) -> np.ndarray:
        line = np.asarray(delta, dtype=np.float64)[..., None] * n[i]
        u = (p[i] + line - body.origin - body.offset) @ body.R
        return np.asarray(u[..., 2] - body.height(u[..., 0], u[..., 1]))

    grid = np.linspace(-0.03, 0.03, 3001)
    truth = np.empty(len(p))
    for i in range(len(p)):
        s = np.sign(g(i, grid))
        k = np.flatnonzero(s[:-1] != s[1:])
        assert len(k), i  # the line crosses the body within 30 mm
        j = k[np.argmin(np.abs(grid[k]))]
        truth[i] = brentq(lambda x, i=i: float(g(i, x)), grid[j], grid[j + 1], xtol=1e-14)
    delta = body.along(p, n)
    assert np.abs(delta - truth).max() < 1e-9, np.abs(delta - truth).max()
    assert np.abs(truth).max() > 0.002  # (millimetres off the mesh: not the trivial case)


def test_a_line_that_misses_the_body_is_an_error_naming_its_point() -> None:
    """Newton's non-convergence is not a delta: a normal tangent to the body (here,
    horizontal 10 mm above the torso's crest, a line that never meets it), among good
    ones, raises naming that point's index and coordinates; the good ones alone pass."""
    from meshimp.hw_sim.realism import Body

    body = Body(BodyModel(), ORIGIN, Realism(seed=2).rng("body"))
    p, n = _on_the_phantom(5, 2)
    crest = np.array(ORIGIN) + np.array(
        [0.0, 0.0, float(phantom.height(np.zeros(1), np.zeros(1))[0]) + 0.01]
    )
    p[3], n[3] = crest, (1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"^point 3 \(0\.55, 0, 0\.09\d*\) m along \(1, 0, 0\): "):
        body.along(p, n)
    assert np.all(np.isfinite(body.along(np.delete(p, 3, 0), np.delete(n, 3, 0))))


# the roughest scan noise the ranges allow: 10 mm rms at 15 mm, slopes of about 4
ROUGH = BodyModel(noise=RandomSurface(rms=0.01, wavelength=(0.015, 0.015)))


def test_a_body_too_rough_for_one_crossing_is_an_error_and_the_force_model_names_its_s(
    tmp_path: Path,
) -> None:
    """On a body rougher than a point contact's force model (the line crosses it several
    times near the mesh), Newton does not settle on one: an error, not a delta; the
    experiment's force model says so in one line naming the s, for the experiment that
    has it (III-B3) and not for one that does not use it (III-A)."""
    from meshimp.demo import DemoError, loopback_config
    from meshimp.experiment import _series, config_path
    from meshimp.geometry import SurfaceModel
    from meshimp.hw_sim.realism import Body, NoCrossing
    from meshimp.schema import load

    p, n = _on_the_phantom(300, 1)
    with pytest.raises(NoCrossing, match=r"^point \d+ \(.*\) m along \(.*\): no crossing"):
        Body(ROUGH, ORIGIN, Realism(seed=1).rng("body")).along(p, n)
    rough = Realism(seed=1, body=ROUGH)
    s = np.random.default_rng(1).uniform((-0.08, -0.06), (0.08, 0.06), (1000, 2))
    records = [
        {"t": 0.01 * i, "rho": [*x, -0.01, 0, 0, 0], "rho_d": [*x, -0.01, 0, 0, 0]}
        for i, x in enumerate(s)
    ]
    truth = {"t": [0.0], "contact_force": [0.0]}
    for name, fails in (("III-B3", True), ("III-A", False)):
        (tmp_path / name).mkdir()
        cfg = load(loopback_config(tmp_path / name, config_path(name)))
        cfg = cfg.model_copy(
            update={"emulator": cfg.emulator.model_copy(update={"realism": rough})}
        )
        surface = SurfaceModel.from_file(cfg.surface.mesh)
        if fails:
            with pytest.raises(
                DemoError,
                match=r"^force model: the body at s = \(-?\d+\.\d, -?\d+\.\d\) mm: point \d+ ",
            ):
                _series(cfg, surface, records, truth)
        else:
            assert _series(cfg, surface, records, truth).delta is None
