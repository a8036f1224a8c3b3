"""The contact-force reflex and the collision monitor (bridge.reflexes, bridge.collision)
on the real arm model (pinocchio), the bundled phantom and coal; the controller's extra
damping. The service-and-emulator tests are in tests/test_hil.py."""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from meshimp.bridge.collision import CollisionLimits, CollisionMonitor, cluster
from meshimp.bridge.reflexes import GRAVITY, ForceReflex, ReflexLimits
from meshimp.config import path
from meshimp.control.controller import JointState
from meshimp.control.robot import RobotModel, inverse_kinematics
from meshimp.geometry import SurfaceModel

Q_START = np.array([0.0, 0.5, 0.0, 1.7, 0.0, 0.9, 0.0])
PHANTOM_AT = np.array([0.55, 0.0, 0.0])
TOOL_MASS = 0.3


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel(path("robots/miro.xml"))


@pytest.fixture(scope="module")
def surface() -> SurfaceModel:
    return SurfaceModel.from_file(path("phantoms/torso.obj"))


def _T(offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = PHANTOM_AT + np.array(offset)
    return T


def _reflex(robot: RobotModel, surface: SurfaceModel) -> ForceReflex:
    return ForceReflex(RobotModel(robot.path), surface, _T(), ReflexLimits(), tool_mass=TOOL_MASS)


def _pose_at_depth(robot: RobotModel, surface: SurfaceModel, depth: float) -> np.ndarray:
    """q with the tool tip ``depth`` m below the phantom's surface along its normal,
    the probe along the inward normal."""
    sp = surface.query(np.array([0.0, 0.0, 0.2]))
    n = sp.normal
    p = sp.point - depth * n + PHANTOM_AT
    z = -n
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return inverse_kinematics(robot, p, R, Q_START)


@pytest.mark.parametrize(
    "depth_mm, fires", [(5.0, False), (9.5, False), (10.5, True), (13.0, True)]
)
def test_the_reflex_stops_at_the_penetration_limit_whatever_the_sensor_reads(
    robot: RobotModel, surface: SurfaceModel, depth_mm: float, fires: bool
) -> None:
    """A hand pushing on the probe below the F/T sensor: the sensor reads nothing, the
    tip is deep in the patient. The depth alone must stop it."""
    q = _pose_at_depth(robot, surface, depth_mm * 1e-3)
    reflex = _reflex(robot, surface)
    R = robot.dynamics(q, np.zeros(7)).R
    wrench = np.concatenate([-R.T @ (TOOL_MASS * GRAVITY), np.zeros(3)])  # weight only
    reason = reflex.check(JointState(q, np.zeros(7), np.zeros(7), wrench), 0.0)
    assert reflex.depth == pytest.approx(depth_mm * 1e-3, abs=2e-4)
    if fires:
        assert reason is not None and "reflex.max_penetration 10 mm" in reason, reason
    else:
        assert reason is None and reflex.force < 0.01  # the weight taken out


@pytest.mark.parametrize("force, fires", [(15.0, False), (19.5, False), (20.5, True), (38.8, True)])
def test_the_reflex_stops_at_the_force_limit_from_the_ft_sensor(
    robot: RobotModel, surface: SurfaceModel, force: float, fires: bool
) -> None:
    q = _pose_at_depth(robot, surface, 0.002)
    R = robot.dynamics(q, np.zeros(7)).R
    # the patient pushes back along the normal, the probe's axis (-z): the flange's push
    # R w balances the contact and the weight
    f_contact = -force * R[:, 2]
    wrench = np.concatenate([R.T @ (-f_contact - TOOL_MASS * GRAVITY), np.zeros(3)])
    reflex = _reflex(robot, surface)
    reason = reflex.check(JointState(q, np.zeros(7), np.zeros(7), wrench), 0.0)
    assert reflex.force == pytest.approx(force, abs=1e-6) and reflex.source == "F/T"
    assert (reason is not None) == fires, reason
    if fires:
        assert reason is not None and f"contact force {force:.1f} N (F/T)" in reason


@pytest.mark.parametrize("source", ["F/T", "joint torques"])
def test_a_force_that_is_not_a_number_stops(
    robot: RobotModel, surface: SurfaceModel, source: str
) -> None:
    """A NaN reading (a sensor's, or the model's on garbage) is no force within the
    limit: ``nan > max_force`` is False, and the reflex let it through (red team
    helper-85; the wire's fixed point cannot carry NaN, a driver's float could)."""
    q = _pose_at_depth(robot, surface, 0.002)
    bad = np.full(7, np.nan)
    state = (
        JointState(q, np.zeros(7), np.zeros(7), np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0]))
        if source == "F/T"
        else JointState(q, np.zeros(7), bad, None)
    )
    reason = _reflex(robot, surface).check(state, 0.0)
    assert reason is not None and f"contact force nan N ({source})" in reason, reason


@pytest.mark.parametrize("force, fires", [(0.0, False), (15.0, False), (25.0, True)])
def test_without_a_valid_wrench_the_reflex_estimates_the_force_from_joint_torques(
    robot: RobotModel, surface: SurfaceModel, force: float, fires: bool
) -> None:
    """No F/T (status bit 5 clear): the torques the arm measures, gravity and motion
    taken out by the model, are the contact's J^T F."""
    q = _pose_at_depth(robot, surface, 0.002)
    dq = np.array([0.05, -0.03, 0.02, 0.04, -0.01, 0.02, 0.0])  # slow motion: h, not g
    dyn = robot.dynamics(q, dq)
    F_ext = np.zeros(6)
    F_ext[:3] = force * dyn.R[:, 2] * -1.0  # the patient pushes the tip back
    tau = dyn.h - dyn.J.T @ F_ext
    reflex = _reflex(robot, surface)
    reason = reflex.check(JointState(q, dq, tau, None), 0.0)
    assert reflex.source == "joint torques"
    assert reflex.force == pytest.approx(force, abs=1e-6)
    assert (reason is not None) == fires, reason


def _monitor(
    robot: RobotModel,
    surface: SurfaceModel,
    offset: tuple[float, float, float],
    slowed: list[float] | None = None,
) -> CollisionMonitor:
    return CollisionMonitor(
        robot.model,
        robot.path,
        surface.V,
        surface.F,
        _T(offset),
        CollisionLimits(),
        None if slowed is None else slowed.append,
    )


def _segment_distances(
    robot: RobotModel, mon: CollisionMonitor, q: np.ndarray, points: np.ndarray
) -> dict[str, float]:
    """Brute force: each link's cylinder (or sphere) against every point, analytically."""
    pin.updateGeometryPlacements(mon.model, mon.data, mon.geom, mon.gdata, q)
    out: dict[str, float] = {}
    for i, o in enumerate(mon.geom.geometryObjects):
        M = mon.gdata.oMg[i]
        local = (points - M.translation) @ M.rotation  # in the geometry's frame
        g = o.geometry
        r = g.radius
        h = getattr(g, "halfLength", 0.0)
        radial = np.linalg.norm(local[:, :2], axis=1)
        axial = np.abs(local[:, 2])
        dr, dz = np.maximum(radial - r, 0.0), np.maximum(axial - h, 0.0)
        out[mon.names[i]] = float(np.sqrt(dr * dr + dz * dz).min())
    return out


def test_the_collision_monitor_measures_the_links_against_brute_force(
    robot: RobotModel, surface: SurfaceModel
) -> None:
    """The phantom raised under the arm in the scan pose, link 7 within the warning
    distance: coal's distance for it within the clustering error of the brute-force
    distance to the mesh's vertices (which is above the distance to its triangles by
    at most an edge), the probe never checked."""
    mon = _monitor(robot, surface, (0.0, 0.0, 0.125))
    assert "probe" not in mon.names and "link7" in mon.names
    d_min = mon.check_all(Q_START)
    brute = _segment_distances(robot, mon, Q_START, surface.V + PHANTOM_AT + [0, 0, 0.125])
    name, d = mon.closest
    assert name == min(brute, key=brute.__getitem__) == "link7"
    edge = float(
        np.linalg.norm(surface.V[surface.F[:, 0]] - surface.V[surface.F[:, 1]], axis=1).max()
    )
    assert brute[name] - edge - mon.error <= d <= brute[name], (d, brute[name], edge, mon.error)
    assert d_min == d < mon.limits.warning_distance
    for i, n in enumerate(mon.names):  # beyond the warning: the broad phase says so
        if brute[n] > mon.limits.warning_distance + 0.01:
            assert mon.distances[i] == np.inf


@pytest.mark.parametrize("lift, expect", [(0.0, "clear"), (0.125, "slow"), (0.15, "stop")])
def test_the_collision_monitor_slows_within_warning_and_faults_within_stop(
    robot: RobotModel, surface: SurfaceModel, lift: float, expect: str
) -> None:
    slowed: list[float] = []
    mon = _monitor(robot, surface, (0.0, 0.0, lift), slowed)
    state = JointState(Q_START, np.zeros(7), np.zeros(7))
    reasons = [mon.check(state, 0.0) for _ in range(mon.geom.ngeoms)]  # one round
    fired = [r for r in reasons if r is not None]
    name, d = mon.closest
    if expect == "clear":
        assert not fired and not slowed and mon.damping == 0.0
    elif expect == "slow":
        assert not fired and 0.0 < slowed[-1] < mon.limits.max_damping
        lim = mon.limits
        x = (lim.warning_distance - d) / (lim.warning_distance - lim.stop_distance)
        assert slowed[-1] == pytest.approx(lim.max_damping * x)
    else:
        assert (
            fired
            and fired[0].startswith(f"{name} ")
            and "collision.stop_distance 20 mm" in fired[0]
        )
        assert "patient at [" in fired[0]
        assert slowed[-1] == mon.limits.max_damping


def test_collision_config_refuses_a_stop_beyond_the_warning_and_unknown_bodies(
    robot: RobotModel, surface: SurfaceModel
) -> None:
    with pytest.raises(ValueError, match="stop_distance 0.06 must be < warning_distance 0.05"):
        CollisionLimits(stop_distance=0.06)
    with pytest.raises(ValueError, match=r"collision.exclude: no bodies \['tool'\]"):
        CollisionMonitor(
            robot.model, robot.path, surface.V, surface.F, _T(), CollisionLimits(exclude=("tool",))
        )


def test_cluster_keeps_the_mesh_within_its_reported_error(surface: SurfaceModel) -> None:
    W, G, err = cluster(surface.V, surface.F, 0.01)
    assert len(G) < len(surface.F) / 5 and 0.0 < err < 0.01 * np.sqrt(3)
    W0, G0, e0 = cluster(surface.V, surface.F, 0.0)
    assert W0 is surface.V and e0 == 0.0


def _settled(ctl: Any, state: JointState) -> np.ndarray:
    """The command at a held state once the rate limiter no longer changes it."""
    tau = ctl.update(state, 0.0).tau
    for i in range(1, 20_000):
        new = ctl.update(state, i / 3000).tau
        if np.array_equal(new, tau):
            return new
        tau = new
    raise AssertionError("the command did not settle")


def test_extra_damping_only_takes_energy_out() -> None:
    """``Controller.set_extra_damping``: the command changes by -d dq exactly (below the
    limits: each held until the rate limiter has let it settle, as the first command
    steps from g(q)), so the power it adds, dq . dtau, is never positive."""
    from meshimp import build, schema

    cfg = schema.validate(
        {
            "robot": {"model": str(path("robots/miro.xml"))},
            "surface": {"mesh": str(path("phantoms/torso.obj")), "position": PHANTOM_AT.tolist()},
            "bus": {"transport": "inproc"},
        }
    )
    ctl = build.build_controller(cfg)
    rng = np.random.default_rng(1)
    for _ in range(5):
        dq = rng.normal(scale=0.05, size=7)
        state = JointState(Q_START, dq, np.zeros(7))
        ctl.restart()
        ctl.set_extra_damping(0.0)
        plain = _settled(ctl, state)
        ctl.restart()
        ctl.set_extra_damping(4.0)
        damped = _settled(ctl, state)
        np.testing.assert_allclose(damped - plain, -4.0 * dq, atol=1e-9)
        assert dq @ (damped - plain) <= 0.0
    with pytest.raises(ValueError, match="extra damping must be finite and >= 0"):
        ctl.set_extra_damping(-1.0)


def test_bench_collision_times_both_libraries_on_the_same_query() -> None:
    """``meshimp bench collision``: every case timed for coal (python-fcl where it is
    installed, then on the same distances), beside the same-run reference."""
    from meshimp.bench import collision

    row = collision.run(calls=20)
    rows = {(r["library"], r["mesh"], r["case"]): r for r in row["rows"]}
    for mesh in ("full", "clustered"):
        for case in ("distance", "broad"):
            assert rows["coal", mesh, case]["median_us"] > 0
        d = rows["coal", mesh, "distance"]["distance_m"]
        assert 0.0 < d < CollisionLimits().warning_distance  # within the warning zone
        if row["fcl_installed"]:
            assert rows["python-fcl", mesh, "distance"]["distance_m"] == pytest.approx(d, abs=1e-4)
    assert row["faces"]["clustered"] < row["faces"]["full"] and row["reference"]["median_us"] > 0
