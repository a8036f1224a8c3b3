"""Turn a validated ``ServiceConfig`` into the controller the service loop calls."""

from __future__ import annotations

import dataclasses
import math

import igl
import numpy as np
from scipy.spatial.transform import Rotation

from meshimp.bridge.collision import CollisionMonitor
from meshimp.bridge.reflexes import ForceReflex
from meshimp.bridge.service import Monitor, WatchdogLimits
from meshimp.control.controller import Gains, MeshImpedanceLaw
from meshimp.control.force import ForceDistance, ObjectStiffnessEstimator, distance_for_force
from meshimp.control.law import D_INDEX
from meshimp.control.messages import show
from meshimp.control.modes import (
    Autonomous,
    CartesianFeedForward,
    Controller,
    HandsOn,
    MeshFeedForward,
    Mode,
    Teleop,
)
from meshimp.control.robot import RobotModel, RobotModelError
from meshimp.control.task import SurfaceTask
from meshimp.control.trajectory import Lissajous, Polyline, Trajectory, raster, waypoints_csv
from meshimp.geometry import SurfaceModel
from meshimp.geometry.errors import shown
from meshimp.schema import (
    TRAJECTORY_MODES,
    ConfigError,
    LissajousConfig,
    ModeConfig,
    RasterConfig,
    ServiceConfig,
    TrajectoryConfig,
    WaypointsConfig,
)

Q_NULL_DEFAULT = (0.0, 0.5, 0.0, 1.7, 0.0, 0.9, 0.0)


def trajectory(spec: TrajectoryConfig, where: str) -> Trajectory:
    """The configured trajectory; ``where``: the mode's field path, for messages.

    Raises:
        ConfigError: what the schema cannot see (a waypoints file's content).
    """
    # the section's fields are the trajectory's arguments (raster names its distance d)
    fields = spec.model_dump(exclude={"type"})
    try:
        if isinstance(spec, LissajousConfig):
            return Lissajous(**fields)
        if isinstance(spec, RasterConfig):
            fields["d"] = fields.pop("d0")
            return raster(**fields)
        return waypoints_csv(spec.file, speed=spec.speed)
    except ValueError as exc:
        raise ConfigError(f"{where}.trajectory: {exc}") from exc


def _distance(mode: ModeConfig, k_d: float) -> float:
    if mode.force_n is None:
        return mode.d
    assert mode.k_object is not None  # the schema requires it with force_n
    return distance_for_force(mode.force_n, k_d, mode.k_object)


def _held_distances(
    name: str, m: ModeConfig, k_d: float, traj: Trajectory | None
) -> list[tuple[str, float, str]]:
    """The constant distance set-points mode ``name`` commands: (field, d in m, what
    the field asks for it). A Lissajous's A_d sin(c w t) is none: eq. (23)'s swing beyond
    d_max is clamped on purpose (seed III-A); its centre d0 is one. mesh_ff has no d
    spring (k_d = 0) and cartesian_ff no d coordinate: what they hold of d commands
    nothing."""
    if name in ("hands_on", "teleop"):
        if m.force_n is None:
            return [("d", m.d, "")]
        asks = f"{m.force_n:g} N (k_d {k_d:g} N/m in series with k_object {m.k_object:g} N/m) is d "
        return [("force_n", _distance(m, k_d), asks)]
    if name != "autonomous":
        return []
    spec = _followed(m)
    if isinstance(spec, WaypointsConfig):
        assert isinstance(traj, Polyline)  # waypoints_csv's
        return [
            (f"trajectory.file: waypoint {i + 1}", float(d), "") for i, d in enumerate(traj.W[:, 2])
        ]
    return [("trajectory.d0", spec.d0, "")]


def _outside_the_clamp(
    where: str, held: list[tuple[str, float, str]], law: MeshImpedanceLaw
) -> list[str]:
    """A line for each set-point the law would clamp (it commands at most d_max -
    d_margin either way): the clamp would move it without a word."""
    limit = law.d_max - law.gains.d_margin
    return [
        f"{where}.{field}: {asks}{d:.6g} m, outside [{-limit:.6g}, {limit:.6g}] m, the "
        f"distances the controller commands here (surface d_max {law.d_max:.6g} m less "
        f"control.d_margin {law.gains.d_margin:g} m): it would be clamped to "
        f"{math.copysign(limit, d):.6g} m"
        for field, d, asks in held
        # (a picometre: d_max - d_margin's round-off, 9 - 2 mm is 6.999999999999999 mm,
        # is no move of a set-point written on the edge)
        if abs(d) > limit + 1e-12
    ]


def _out_of_reach(surface: SurfaceModel, T: np.ndarray, robot: RobotModel) -> list[str]:
    """A line if no vertex of the placed surface lies within the tool's reach (the
    schema holds surface.position to 3 m, not the mesh's own coordinates: a mesh in a
    scanner's frame, metres off its origin, or in other units than surface.units). The
    controller would pull the probe towards it at the torque limits."""
    centre, radius = robot.reach()
    here = (centre - T[:3, 3]) @ T[:3, :3]  # (the centre in the mesh's frame)
    squared, _, _ = igl.point_mesh_squared_distance(here[None, :], surface.V, surface.F)
    nearest = float(np.sqrt(squared[0]))  # (to a face: a coarse patch's vertices may all be far)
    if nearest <= radius:
        return []
    return [
        f"surface: the mesh placed by surface.position and surface.rpy lies {nearest:.4g} m "
        f"from the arm's first joint at its nearest point, beyond the tool's reach "
        f"({radius:.4g} m, {shown(robot.path)}): is the mesh in another frame (move it "
        "by surface.position) or in other units than surface.units?"
    ]


def robot_of(cfg: ServiceConfig) -> RobotModel:
    """The robot model ``robot`` names.

    Raises:
        ConfigError: a model the controller's robot cannot read, naming the field at
            fault as every config error does ("robot.model: ...", "robot.tool_frame:
            ...": ``RobotModelError.field``).
    """
    try:
        return RobotModel(cfg.robot.model, cfg.robot.tool_frame)
    except RobotModelError as exc:
        raise ConfigError(f"robot.{exc.field}: {exc}") from exc


def above_the_model(watchdog: WatchdogLimits, robot: RobotModel) -> list[str]:
    """A line for each joint whose ``watchdog.tau_max`` (the bridge's clamp, the second
    line) is above the model's effort limit: the controller's limiter clamps at the
    model's limits first, so such a clamp never acts, and behind a faulty limiter it
    would pass a torque the joint cannot take. At the model's limits it is the default
    (``meshimp.run.bridge_limits``); below, a tighter bench clamp."""
    if watchdog.tau_max is None:
        return []
    return [
        f"watchdog.tau_max[{i}]: {show(tau)} Nm is above the effort limit of joint {i + 1} "
        f"({show(name)}) in robot.model, {limit:g} Nm: the controller's limiter stops at "
        "the model's limits, so this clamp would never act, and would pass torques the "
        f"joint cannot take; allowed: <= {limit:g} Nm (none: the model's limits)"
        for i, (tau, limit, name) in enumerate(
            zip(watchdog.tau_max, robot.tau_max, robot.joint_names, strict=True)
        )
        if tau > limit
    ]


def _force(mode: ModeConfig, k_d: float, cfg: ServiceConfig) -> ForceDistance | None:
    if not mode.estimate_k_object:
        return None
    # the schema requires all three with estimate_k_object
    assert mode.force_n is not None and mode.k_object is not None
    assert cfg.robot.tool_mass is not None
    estimator = ObjectStiffnessEstimator(mode.k_object)
    return ForceDistance(mode.force_n, k_d, mode.k_object, estimator, cfg.robot.tool_mass)


def _followed(mode: ModeConfig) -> TrajectoryConfig:
    assert mode.trajectory is not None  # the schema requires one in the modes that follow it
    return mode.trajectory


def _built(traj: Trajectory | None) -> Trajectory:
    assert traj is not None  # built for every mode in TRAJECTORY_MODES
    return traj


def surface_pose(cfg: ServiceConfig) -> np.ndarray:
    """(4, 4) where the surface lies in the robot's world frame."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", cfg.surface.rpy).as_matrix()
    T[:3, 3] = cfg.surface.position
    return T


def build_monitors(cfg: ServiceConfig, controller: Controller) -> list[Monitor]:
    """The bridge's safety monitors the config enables, on the controller's surface and
    with a robot model of their own (the force reflex, the collision monitor, which
    slows the arm through ``controller.set_extra_damping``).

    Raises:
        ConfigError: a collision.exclude the robot has no body of, or nothing to check.
    """
    monitors: list[Monitor] = []
    surface = controller.law.task.surface
    T = surface_pose(cfg)
    robot = RobotModel(cfg.robot.model, cfg.robot.tool_frame)
    if cfg.reflex.enabled:
        tool_mass = cfg.robot.tool_mass or 0.0
        monitors.append(ForceReflex(robot, surface, T, cfg.reflex, tool_mass))
    if cfg.collision.enabled:
        try:
            monitors.append(
                CollisionMonitor(
                    robot.model,
                    cfg.robot.model,
                    surface.V,
                    surface.F,
                    T,
                    cfg.collision,
                    controller.set_extra_damping,
                )
            )
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
    return monitors


def build_controller(cfg: ServiceConfig) -> Controller:
    """Robot, surface, task, law and the configured modes.

    Raises:
        ConfigError: an unusable robot file, or what only shows when the pieces meet
            (e.g. d_max above r_min).
        MeshError: unusable mesh.
    """
    robot = robot_of(cfg)
    problems = above_the_model(cfg.watchdog, robot)
    s = cfg.surface
    try:
        surface = SurfaceModel.from_file(
            s.mesh, units=s.units, parametrize=s.parametrize, d_max=s.d_max
        )
    except ValueError as exc:
        raise ConfigError(f"surface: {exc}") from exc
    T = surface_pose(cfg)
    problems += _out_of_reach(surface, T, robot)
    roll = None if s.roll_axis is None else np.array(s.roll_axis)
    task = SurfaceTask(surface, roll, T)
    c = cfg.control
    gains = Gains(
        stiffness=np.array(c.stiffness),
        damping_ratio=c.damping_ratio,
        free_damping=c.free_damping,
        null_stiffness=np.array(c.null_stiffness),
        null_damping=np.array(c.null_damping),
        q_null=np.array(Q_NULL_DEFAULT),
        fade_width=c.fade_width,
        d_margin=c.d_margin,
        tau_rate_max=np.array(c.tau_rate_max),
    )
    fc = c.friction_compensation
    if fc is not None:
        gains = dataclasses.replace(
            gains,
            friction_coulomb=fc.fraction * np.array(fc.coulomb),
            friction_viscous=fc.fraction * np.array(fc.viscous),
            friction_v_smooth=fc.v_smooth,
        )
    tf = c.tracking_feedforward
    if tf is not None:
        gains = dataclasses.replace(
            gains,
            tracking_window=tf.window,
            tracking_force_max=tf.force_max,
            tracking_torque_max=tf.torque_max,
        )
    try:
        law = MeshImpedanceLaw(robot, task, gains, 1.0 / c.rate_hz)
    except ValueError as exc:  # what only shows with the surface (d_margin against d_max)
        raise ConfigError(f"control.{exc}") from exc
    k = np.array(c.stiffness)
    k_d = float(k[D_INDEX])
    modes: dict[str, Mode] = {}
    for name, m in c.modes.items():
        where = f"control.modes.{name}"
        traj = trajectory(_followed(m), where) if name in TRAJECTORY_MODES else None
        problems += _outside_the_clamp(where, _held_distances(name, m, k_d, traj), law)
        if name == "hands_on":
            free = k.copy()
            free[:2] = 0.0
            modes[name] = HandsOn(law, free, _distance(m, k_d), _force(m, k_d, cfg))
        elif name == "teleop":
            modes[name] = Teleop(law, k, _distance(m, k_d), m.v_max, m.deadman, _force(m, k_d, cfg))
        elif name == "autonomous":
            modes[name] = Autonomous(law, k, _built(traj))
        elif name == "mesh_ff":
            modes[name] = MeshFeedForward(law, k, _built(traj), m.feedforward_n)
        else:
            modes[name] = CartesianFeedForward(
                law, np.array(m.cartesian_stiffness), _built(traj), m.feedforward_n
            )
    if problems:
        raise ConfigError(problems)
    return Controller(law, modes, c.initial_mode, c.ramp_time)
