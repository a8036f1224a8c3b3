"""Operating modes and bumpless switching: ``Controller.update(state, t)``.

A mode turns time (and, for teleoperation, the operator's commands) into a set-point
for a law. Four modes drive the mesh impedance law (``MeshImpedanceLaw``):

- ``hands_on``: d and orientation held, s free (zero stiffness, ``free_damping`` only);
- ``autonomous``: a trajectory in s and d (Lissajous eq. 23, raster, CSV waypoints);
- ``teleop``: s velocity commands integrated to s_d; no command for ``deadman`` seconds
  and s_d stops where it is;
- ``mesh_ff``: the seed's baseline III-B2, k_d = 0 and a feed-forward force into the
  surface along the d coordinate;

and ``cartesian_ff`` is the seed's baseline III-B1 (eq. 24): 6-D Cartesian impedance
along poses precomputed from the same trajectory, zero stiffness along the surface
normal and a feed-forward force into the surface.

Every mode is anchored at the state when it starts (its set-point starts at the current
rho, or pose), and a switch blends the old and new laws' torques over ``ramp_time``
with a C1 smoothstep, so the torque is continuous across the switch whatever the modes
(a switch asked for during a ramp waits for its end: cutting it short would drop the old
mode's share of the torque at once; of several asked for meanwhile, the last runs);
the law's state (search hint, the fade's alpha and tank) is stepped by the new mode
alone, the old one evaluated without committing it (``MeshImpedanceLaw.uncommitted``).
The controller then limits the command it sends (``control.limits.TorqueLimiter``): one
place for torque and rate limits, whichever mode is active.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from meshimp.control.controller import JointState, MeshImpedanceLaw, Setpoint, TorqueCommand
from meshimp.control.force import ForceDistance
from meshimp.control.law import D_INDEX, FAULTS, CartesianParams, cartesian_step, finite_state
from meshimp.control.limits import TorqueLimiter
from meshimp.control.robot import DOF
from meshimp.control.trajectory import Trajectory


class Mode(Protocol):
    """A set-point generator with its law."""

    name: str

    def start(self, t: float, state: JointState) -> None:
        """Anchor at the current state; called when the mode becomes active."""

    def command(self, t: float, state: JointState) -> TorqueCommand:
        """The law's torque (before limits) at time t."""


def _rho_now(law: MeshImpedanceLaw, state: JointState) -> NDArray[np.float64]:
    kin = law.robot.dynamics_views(np.asarray(state.q, float), np.asarray(state.dq, float))
    if law.task.evaluate_inplace(kin.p, kin.R, None) < 0:
        raise ValueError("cannot start a mode from a non-finite state")
    return law.task.rho.copy()


def _regulate_distance(
    force: ForceDistance | None,
    rho_d: NDArray[np.float64],
    law: MeshImpedanceLaw,
    state: JointState,
    cmd: TorqueCommand,
) -> None:
    """Next cycle's d_d from this cycle's force and penetration (k_O estimated online)."""
    if force is not None and cmd.fault is None:
        rho_d[D_INDEX] = force.update(state.wrench, law.R_tool, float(cmd.rho[D_INDEX]), law.dt)


class HandsOn:
    """d and orientation springs; s free. Stiffness (m,) with zeros for s1, s2."""

    name = "hands_on"

    def __init__(
        self,
        law: MeshImpedanceLaw,
        stiffness: NDArray[np.float64],
        d: float,
        force: ForceDistance | None = None,
    ):
        self.law, self.k, self.d = law, np.asarray(stiffness, dtype=np.float64), d
        if np.any(self.k[:2] != 0):
            raise ValueError("hands_on leaves s free: its s stiffness must be 0")
        self.rho_d = np.zeros(law.task.dim)
        self._rest = np.zeros(law.task.dim)  # rho_dot: hands-on holds still
        self.force = force  # d from an online k_O estimate (force set-point), if given

    def start(self, t: float, state: JointState) -> None:
        self.rho_d = _rho_now(self.law, state)
        self.rho_d[D_INDEX] = self.d if self.force is None else self.force.d
        self.rho_d[3:5] = 0.0

    def command(self, t: float, state: JointState) -> TorqueCommand:
        cmd = self.law.torque(state, Setpoint(self.rho_d, self._rest, self.k))
        _regulate_distance(self.force, self.rho_d, self.law, state, cmd)
        return cmd


class Autonomous:
    """Follow ``trajectory`` (s, d); the first ``approach`` seconds blend from where the
    probe is to the trajectory, so the mode starts at the current rho."""

    name = "autonomous"

    def __init__(
        self,
        law: MeshImpedanceLaw,
        stiffness: NDArray[np.float64],
        trajectory: Trajectory,
        approach: float = 1.0,
    ):
        self.law, self.k, self.traj, self.approach = (
            law,
            np.asarray(stiffness, float),
            trajectory,
            approach,
        )
        self.t0 = 0.0
        self.rho0 = np.zeros(law.task.dim)
        self._start = [0.0] * law.task.dim  # rho0 with the tilt zeroed, as floats

    def start(self, t: float, state: JointState) -> None:
        self.t0, self.rho0 = t, _rho_now(self.law, state)
        self._start = [float(r) for r in self.rho0]
        self._start[3:5] = [0.0, 0.0]

    def setpoint(self, t: float) -> Setpoint:
        # in floats, two arrays at the end: every cycle of a scan runs this, and numpy's
        # per-call cost on 5-vectors is many times the arithmetic
        tau = t - self.t0
        smp = self.traj.sample(tau)
        s, s_dot, s_ddot = smp.s, smp.s_dot, smp.s_ddot
        roll = self._start[5:]  # held where the mode started ([] without the roll)
        still = [0.0 for _ in roll]
        rho = [float(s[0]), float(s[1]), smp.d, 0.0, 0.0, *roll]
        rho_dot = [float(s_dot[0]), float(s_dot[1]), smp.d_dot, 0.0, 0.0, *still]
        rho_ddot = [float(s_ddot[0]), float(s_ddot[1]), smp.d_ddot, 0.0, 0.0, *still]
        if tau < self.approach:
            # rho0 + a (rho - rho0) and its first two derivatives
            x, T = tau / self.approach, self.approach
            a, da, dda = x * x * (3 - 2 * x), 6 * x * (1 - x) / T, 6 * (1 - 2 * x) / (T * T)
            rows = list(zip(rho, rho_dot, rho_ddot, self._start, strict=True))
            rho_ddot = [a * w + 2 * da * v + dda * (r - r0) for r, v, w, r0 in rows]
            rho_dot = [a * v + da * (r - r0) for r, v, _, r0 in rows]
            rho = [r0 + a * (r - r0) for r, r0 in zip(rho, self._start, strict=True)]
        return Setpoint(np.array(rho), np.array(rho_dot), self.k, None, np.array(rho_ddot))

    def command(self, t: float, state: JointState) -> TorqueCommand:
        return self.law.torque(state, self.setpoint(t))


class Teleop:
    """s_d integrates the operator's s velocity (clamped to ``v_max``); commands older
    than ``deadman`` seconds count as zero velocity (s_d holds)."""

    name = "teleop"

    def __init__(
        self,
        law: MeshImpedanceLaw,
        stiffness: NDArray[np.float64],
        d: float,
        v_max: float = 0.05,
        deadman: float = 0.2,
        force: ForceDistance | None = None,
    ):
        self.law, self.k, self.d = law, np.asarray(stiffness, float), d
        self.force = force
        self.v_max, self.deadman = v_max, deadman
        self.rho_d = np.zeros(law.task.dim)
        self.v = np.zeros(2)
        self.t_cmd = -math.inf
        self.t_last = 0.0

    def start(self, t: float, state: JointState) -> None:
        self.rho_d = _rho_now(self.law, state)
        self.rho_d[D_INDEX] = self.d if self.force is None else self.force.d
        self.rho_d[3:5] = 0.0
        self.t_last, self.t_cmd, self.v = t, -math.inf, np.zeros(2)

    def set_velocity(self, t: float, s_velocity: NDArray[np.float64]) -> None:
        """A command from the operator's device at time t (m/s in s)."""
        # (a copy: a caller's buffer written later must not become the command in force)
        v = np.array(s_velocity, dtype=np.float64)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"teleop command must be 2 finite numbers, got {s_velocity!r}")
        # (the norm of the command scaled to its largest component: the plain norm of a
        # huge one overflows to inf, and v_max / inf made it zero velocity, not v_max)
        scale = float(np.max(np.abs(v)))
        if scale == 0.0 or scale * float(np.linalg.norm(v / scale)) <= self.v_max:
            self.v = v
        else:
            u = v / scale
            self.v = u * (self.v_max / float(np.linalg.norm(u)))
        self.t_cmd = t

    def command(self, t: float, state: JointState) -> TorqueCommand:
        v = self.v if t - self.t_cmd <= self.deadman else np.zeros(2)
        self.rho_d[:2] += v * max(t - self.t_last, 0.0)
        self.t_last = t
        rho_dot = np.zeros_like(self.rho_d)
        rho_dot[:2] = v
        cmd = self.law.torque(state, Setpoint(self.rho_d.copy(), rho_dot, self.k))
        _regulate_distance(self.force, self.rho_d, self.law, state, cmd)
        return cmd


class MeshFeedForward:
    """Seed III-B2: the mesh controller with k_d = 0 and ``force`` (N) pushed along -d."""

    name = "mesh_ff"

    def __init__(
        self,
        law: MeshImpedanceLaw,
        stiffness: NDArray[np.float64],
        trajectory: Trajectory,
        force: float,
    ):
        k = np.asarray(stiffness, float).copy()
        k[D_INDEX] = 0.0
        self.inner = Autonomous(law, k, trajectory)
        self.f = np.zeros(law.task.dim)
        self.f[D_INDEX] = -force

    def start(self, t: float, state: JointState) -> None:
        self.inner.start(t, state)

    def command(self, t: float, state: JointState) -> TorqueCommand:
        sp = self.inner.setpoint(t)
        return self.inner.law.torque(state, sp._replace(f_ff=self.f))


class CartesianFeedForward:
    """Seed III-B1, eq. (24): tau = g + J^T [F_d + K (x_d - x) + D (x_dot_d - x_dot)].

    Poses come from the trajectory's s mapped onto the surface (``SurfaceModel.at_s``),
    probe along the inward normal; K (N/m, Nm/rad, 6,) acts in the desired frame, whose
    z is the probe axis, with zero along z; F_d pushes ``force`` N along that z. Damping
    by double diagonalization on the Cartesian inertia; the same posture nullspace. The
    law is one compiled kernel (``control.law.cartesian_step``), as the mesh law's.
    """

    name = "cartesian_ff"
    FF_STEP = 1e-3  # s: the desired twist is a finite difference of the pose trajectory

    def __init__(
        self,
        law: MeshImpedanceLaw,
        stiffness: NDArray[np.float64],
        trajectory: Trajectory,
        force: float,
        approach: float = 1.0,
    ):
        self.law, self.k, self.traj, self.force = (
            law,
            np.asarray(stiffness, float),
            trajectory,
            force,
        )
        if self.k.shape != (6,):
            raise ValueError("cartesian_ff stiffness is (x, y, z, rx, ry, rz) in the desired frame")
        self.approach = approach
        self.t0 = 0.0
        self.anchor = np.zeros((4, 3))  # the pose at the start: rows 0-2 R, row 3 p
        self.anchor[0:3] = np.eye(3)
        self.desired = np.zeros((2, 4, 3))  # the desired poses at t and t + FF_STEP
        self._targets = np.zeros((4, 3))  # surface point and normal at t and t + FF_STEP
        self._blend = np.ones(2)
        self._hint = -1
        params = CartesianParams(self.k, float(force), self.FF_STEP, self.anchor, self.desired)
        # the compiled step's arguments, made once (geometry.bvh.Fields), the law's own
        self._args = (
            tuple(law.robot.terms),
            tuple(law.task.frame),
            tuple(law.task.surface.tree),
            tuple(law.task.tables),
            tuple(law.params),
            tuple(params),
            tuple(law.buffers),
        )  # control.law.cartesian_step's args

    def start(self, t: float, state: JointState) -> None:
        p, R = self.law.robot.tool_pose(np.asarray(state.q, float))
        self.t0, self.anchor[0:3], self.anchor[3] = t, R, p
        self._hint = -1

    def command(self, t: float, state: JointState) -> TorqueCommand:
        law = self.law
        q = np.ascontiguousarray(state.q, dtype=np.float64)
        dq = np.ascontiguousarray(state.dq, dtype=np.float64)
        law.robot.refresh_terms(q)
        for i, ti in enumerate((t, t + self.FF_STEP)):
            tau = ti - self.t0
            at = law.task.surface.at_s(self.traj.sample(tau).s)
            self._targets[2 * i], self._targets[2 * i + 1] = at
            x = tau / self.approach
            self._blend[i] = x * x * (3.0 - 2.0 * x) if tau < self.approach else 1.0
        torque = np.empty(DOF)  # the caller's: a switch blends two of these
        # the law's pose and task buffers receive the cycle's tool pose and rho whichever
        # mode ran (the service reports the tip from them, for meshimp ctl touch)
        k = cartesian_step(q, dq, self._targets, self._blend, self._hint, self._args, torque)
        if k < 0:
            nan = np.full(law.task.dim, np.nan)
            return TorqueCommand(np.zeros(DOF), FAULTS[k], nan, nan)
        self._hint = k
        rho = law.task.rho.copy()
        return TorqueCommand(torque, None, rho, rho)


class ModeSwitch(NamedTuple):
    t: float
    old: Mode
    new: Mode


class Controller:
    """``update(state, t) -> TorqueCommand`` with named modes and bumpless switches.

    Args:
        law: the mesh impedance law (robot, task, gains, dt). Its robot's joint torque
            limits and its gains' ``tau_rate_max`` are the limits of every command.
        modes: the configured modes by name.
        initial: the mode active from the first update.
        ramp_time: duration of the torque blend at a switch (s).
    """

    def __init__(
        self,
        law: MeshImpedanceLaw,
        modes: dict[str, Mode],
        initial: str,
        ramp_time: float = 0.5,
    ) -> None:
        if initial not in modes:
            raise ValueError(f"unknown mode {initial!r}; configured: {sorted(modes)}")
        if not (math.isfinite(ramp_time) and ramp_time > 0):  # (NaN: a ramp never ending)
            raise ValueError(f"ramp_time must be finite and > 0, got {ramp_time}")
        self.law, self.modes, self.ramp_time = law, modes, ramp_time
        self.mode: Mode = modes[initial]
        self._started = False
        self._switch: ModeSwitch | None = None
        self._pending: str | None = None
        self.limiter = TorqueLimiter.for_law(law)
        self.extra_damping = 0.0  # Nm s/rad a joint (set_extra_damping)

    def warm_up(self, q: NDArray[np.float64]) -> None:
        """Run the compiled kernels once at posture q (numba compiles, or loads its cache,
        on first use: seconds on a fresh install), then forget that cycle. Call before
        the loop goes ACTIVE."""
        state = JointState(np.asarray(q, dtype=np.float64), np.zeros(DOF), np.zeros(DOF))
        for mode in self.modes.values():  # every mode's code path, kernels included
            mode.start(0.0, state)
            self.limiter.apply(mode.command(0.0, state))
        self.law.reset()
        self.restart()

    def set_extra_damping(self, damping: float) -> None:
        """Add ``-damping * dq`` (Nm s/rad, every joint) to every command from the next
        update, before the limits: the safety layer's way to slow the arm (a link near
        the patient, ``bridge.collision``). Damping only takes energy out, so whatever
        the mode the closed loop stays passive. 0 removes it.

        Raises:
            ValueError: a negative or non-finite damping.
        """
        if not (np.isfinite(damping) and damping >= 0.0):
            raise ValueError(f"extra damping must be finite and >= 0, got {damping}")
        self.extra_damping = float(damping)

    def restart(self) -> None:
        """The next update starts the current mode afresh, anchored at its state; the
        torque limiter and any switch in progress are forgotten (caches stay warm)."""
        self.limiter.reset()
        self._switch = None
        self._started = False

    def teleop(self, t: float, s_velocity: NDArray[np.float64]) -> None:
        """An operator command for the teleop mode (ValueError in any other mode)."""
        if not isinstance(self.mode, Teleop) or self._pending not in (None, "teleop"):
            pending = f" (switching to {self._pending})" if self._pending else ""
            raise ValueError(f"teleop commands need mode teleop; now {self.mode.name}{pending}")
        self.mode.set_velocity(t, s_velocity)

    @property
    def pending(self) -> str | None:
        """The mode a switch was asked for and has not started yet (None: none waits)."""
        return self._pending

    def switch(self, name: str) -> None:
        """Switch to mode ``name`` at the next update (bumpless); during a switch's ramp,
        when it has ended (a ramp cut short would step the torque by the old mode's
        share), a later request replacing a waiting one."""
        if name not in self.modes:
            raise ValueError(f"unknown mode {name!r}; configured: {sorted(self.modes)}")
        self._pending = name

    def update(self, state: JointState, t: float) -> TorqueCommand:
        """One cycle: the active mode's command (blended with the previous mode's while
        a switch ramps), then the torque and rate limits."""
        q, dq = np.asarray(state.q, dtype=np.float64), np.asarray(state.dq, dtype=np.float64)
        if not finite_state(q, dq):
            self.limiter.reset()
            return TorqueCommand(
                np.zeros(DOF), "non-finite joint state", np.array([]), np.array([])
            )
        if not self._started:
            self.mode.start(t, state)
            self._started = True
        sw = self._switch
        if sw is not None and (t - sw.t) >= self.ramp_time:
            self._switch = sw = None
        if self._pending is not None and sw is None:  # (during a ramp it waits for its end)
            if self.modes[self._pending] is not self.mode:
                new = self.modes[self._pending]
                new.start(t, state)
                self._switch = sw = ModeSwitch(t, self.mode, new)
                self.mode = new
            self._pending = None
        old, a = None, 1.0
        if sw is not None:
            # (within [0, 1]: a t before the switch's, an update given an earlier time,
            # took the smoothstep outside it, a = 107 at x = -3.3, not a blend)
            x = min(max((t - sw.t) / self.ramp_time, 0.0), 1.0)
            a = x * x * (3.0 - 2.0 * x)
            # the old mode first and uncommitted: the law's fade and hint are stepped
            # once, by the new mode, and its buffers (the tip the service reports,
            # rho, the set-point) are the new mode's
            with self.law.uncommitted():
                old = sw.old.command(t, state)
        cmd = self.mode.command(t, state)
        if old is not None and cmd.fault is None and old.fault is None:
            cmd = cmd._replace(tau=(1.0 - a) * old.tau + a * cmd.tau)
        if self.extra_damping > 0.0 and cmd.fault is None:
            cmd = cmd._replace(tau=cmd.tau - self.extra_damping * dq)
        return self.limiter.apply(cmd)
