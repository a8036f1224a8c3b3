"""The mesh impedance controller: joint state in, joint torque out (seed eq. 20).

    tau = g(q) + J^T F + (I - J^T Jbar^T) tau_null + tau_f,      J = J_rho_x J_x  (m, 7)
    F   = -dV/drho + D(q) (rho_dot_d - rho_dot)

with -dV/drho the spring forces:

- the distance spring is quadratic for |d| <= d_max and linear beyond, so the distance
  force saturates at k_d (d_max + |d_d|) and never steps; the commanded d is clamped to
  d_max - d_margin (its rate 0 where clamped), so beyond d_max it pulls back with at
  least k_d d_margin;
- alpha scales the s and orientation springs from 1 at |d| = d_max towards 0 at
  |d| = d_max + fade_width (C1 smoothstep), where the closest point stops being a smooth
  function of the tool position. alpha is a state with an energy tank
  (``control.law.fade_tank``): it falls with alpha(|d|) and rises only as far as the
  energy it releases and the damping dissipates pay for, so the law is passive
  everywhere (docs/derivations.md, "Beyond d_max");
- D(q) comes from double diagonalization (seed ref. 19) of the task inertia
  Lambda = (J M^-1 J^T)^-1 with the nominal stiffness: Lambda = Q Q^T, K = Q K0 Q^T,
  D = Q 2 zeta sqrt(K0) Q^T; coordinates with zero stiffness get ``free_damping``;
- the posture impedance tau_null (a joint spring towards ``q_null``, seed Sec. III: the
  elbow, and joint 7 without the roll coordinate) acts through the dynamically
  consistent projector (seed ref. 32), Jbar = M^-1 J^T Lambda, so it does not disturb
  the task;
- tau_f = c tanh(dq / v_smooth) + v dq, the joints' identified friction compensated
  (off by default), passive while c and v do not exceed the true friction
  (docs/derivations.md, "Joint friction compensation").

Anything non-finite gives a fault result with zero torque, never a torque. Torque and
torque-rate limits are not the law's: ``control.modes.Controller`` applies them to
whatever its modes command (``control.limits``). The law keeps two pieces of state, the
proxy's search hint and the fade's alpha and tank (a switch's old mode evaluates
without stepping them: ``uncommitted``); no I/O, no threads, no clock of its own.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from meshimp.control.law import D_INDEX, FAULTS, LawParams, RateBuffers, StepBuffers, control_step
from meshimp.control.robot import DOF, RobotModel
from meshimp.control.task import SurfaceTask, TaskBuffers
from meshimp.geometry.query import OUT_WIDTH


class JointState(NamedTuple):
    """One measurement: q, dq (7,), measured joint torques (7,), optional wrench (6,)."""

    q: NDArray[np.float64]
    dq: NDArray[np.float64]
    tau: NDArray[np.float64]
    wrench: NDArray[np.float64] | None = None


class TorqueCommand(NamedTuple):
    """Controller output. ``fault`` is None when ``tau`` may be sent."""

    tau: NDArray[np.float64]
    fault: str | None
    rho: NDArray[np.float64]
    rho_d: NDArray[np.float64]


class Setpoint(NamedTuple):
    """Desired task coordinates and their rates (m,); optionally the stiffness (m,) to
    use this cycle instead of the configured one (modes, ramps), a feed-forward task
    force (m,) and the set-point's acceleration (m,), which only the tracking
    feed-forward reads (``Gains.tracking_window``)."""

    rho: NDArray[np.float64]
    rho_dot: NDArray[np.float64]
    k: NDArray[np.float64] | None = None
    f_ff: NDArray[np.float64] | None = None
    rho_ddot: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class Gains:
    """Impedance parameters, task units (seed Table I: N/m, Nm/rad).

    stiffness: (m,) diagonal of K for (s1, s2, d, eps1, eps2[, roll]).
    damping_ratio: zeta of the double-diagonalization design.
    free_damping: damping on coordinates whose stiffness is 0 (N s/m or N m s/rad).
    null_stiffness, null_damping: (7,) posture joint impedance (Nm/rad, Nm s/rad).
    q_null: (7,) posture the nullspace is pulled to.
    fade_width: distance beyond d_max over which s and orientation springs fade (m).
    d_margin: how far inside d_max the commanded d is clamped (m): beyond d_max the
        distance spring then pulls back with at least k_d d_margin.
    fade_tank: the energy (J) the faded springs may take back when the probe returns
        into d_max before the damping has refilled it (``control.law.fade_tank``).
    tau_rate_max: (7,) torque rate limit (Nm/s), applied by ``control.modes.Controller``.
    friction_coulomb, friction_viscous: (7,) the joint friction feed-forward (Nm,
        Nm s/rad; ``control.law.friction_feedforward``), zero: none. Passive only while
        at most the joints' true friction (docs/derivations.md, "Joint friction
        compensation").
    friction_v_smooth: the speed (rad/s) over which its Coulomb part turns.
    tracking_window: the tracking feed-forward's difference step h (s) for the task
        Jacobian's rate (``control.law.tracking_force``), 0 for none: eq. (20) as the
        seed writes it. While the set-point moves it adds Lambda rho_ddot_d +
        mu rho_dot_d (Ott's tracking impedance); at rest it adds nothing.
    tracking_force_max, tracking_torque_max: the bound on the force (N) and the torque
        (Nm) it puts on the tool (it is scaled down as a whole to meet both).
    """

    stiffness: NDArray[np.float64]
    damping_ratio: float = 0.7
    free_damping: float = 5.0
    null_stiffness: NDArray[np.float64] = field(default_factory=lambda: np.full(DOF, 5.0))
    null_damping: NDArray[np.float64] = field(default_factory=lambda: np.full(DOF, 0.5))
    q_null: NDArray[np.float64] = field(default_factory=lambda: np.zeros(DOF))
    fade_width: float = 0.01
    d_margin: float = 0.002
    fade_tank: float = 1.0
    tau_rate_max: NDArray[np.float64] = field(default_factory=lambda: np.full(DOF, 1000.0))
    friction_coulomb: NDArray[np.float64] = field(default_factory=lambda: np.zeros(DOF))
    friction_viscous: NDArray[np.float64] = field(default_factory=lambda: np.zeros(DOF))
    friction_v_smooth: float = 0.01
    tracking_window: float = 0.0
    tracking_force_max: float = 0.0
    tracking_torque_max: float = 0.0

    def __post_init__(self) -> None:
        k = np.asarray(self.stiffness, dtype=np.float64)
        if k.ndim != 1 or k.shape[0] not in (5, 6) or not np.all(np.isfinite(k)) or np.any(k < 0):
            raise ValueError(f"stiffness must be 5 or 6 finite values >= 0, got {self.stiffness!r}")
        if k[D_INDEX] <= 0:
            raise ValueError("stiffness of d must be > 0: it carries the contact force")
        if not 0.0 < self.damping_ratio <= 2.0:
            raise ValueError(f"damping_ratio must be in (0, 2], got {self.damping_ratio}")
        for name in ("null_stiffness", "null_damping", "q_null", "tau_rate_max"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (DOF,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be {DOF} finite values, got {v!r}")
        for name in ("friction_coulomb", "friction_viscous"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (DOF,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"{name} must be {DOF} finite values >= 0, got {v!r}")
        if not (math.isfinite(self.friction_v_smooth) and self.friction_v_smooth > 0):
            raise ValueError(f"friction_v_smooth must be > 0, got {self.friction_v_smooth}")
        if self.fade_width <= 0 or self.free_damping < 0:
            raise ValueError("fade_width must be > 0 and free_damping >= 0")
        if not (math.isfinite(self.d_margin) and self.d_margin > 0):
            raise ValueError(f"d_margin must be > 0, got {self.d_margin}")
        if not (math.isfinite(self.fade_tank) and self.fade_tank >= 0):
            raise ValueError(f"fade_tank must be >= 0, got {self.fade_tank}")
        if not (math.isfinite(self.tracking_window) and self.tracking_window >= 0):
            raise ValueError(f"tracking_window must be >= 0, got {self.tracking_window}")
        for name in ("tracking_force_max", "tracking_torque_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")


class MeshImpedanceLaw:
    """``torque(state, setpoint) -> TorqueCommand`` for one cycle, before limits (the
    limits are the controller's: ``control.modes.Controller``); keeps the last proxy
    face (search hint) and the fade's alpha and tank."""

    def __init__(self, robot: RobotModel, task: SurfaceTask, gains: Gains, dt: float) -> None:
        if len(gains.stiffness) != task.dim:
            raise ValueError(
                f"stiffness has {len(gains.stiffness)} values, "
                f"the task has {task.dim}: {task.names}"
            )
        if task.surface.S is None and np.any(np.asarray(gains.stiffness)[:2] > 0):
            raise ValueError("s stiffness needs a parametrized surface (set it to 0)")
        self.robot, self.task, self.gains, self.dt = robot, task, gains, dt
        self.k = np.asarray(gains.stiffness, dtype=np.float64)
        self.k_null = np.asarray(gains.null_stiffness, dtype=np.float64)
        self.d_null = np.asarray(gains.null_damping, dtype=np.float64)
        self.q_null = np.asarray(gains.q_null, dtype=np.float64)
        self.d_max = task.surface.d_max
        if gains.d_margin >= self.d_max:
            raise ValueError(
                f"d_margin {gains.d_margin:g} m must be below the surface's "
                f"d_max {self.d_max:.6g} m"
            )
        self.params = LawParams(
            zeta=float(gains.damping_ratio),
            free_damping=float(gains.free_damping),
            d_max=float(self.d_max),
            d_setpoint_max=float(self.d_max - gains.d_margin),
            fade_width=float(gains.fade_width),
            tank_max=float(gains.fade_tank),
            dt=float(dt),
            k_null=self.k_null,
            d_null=self.d_null,
            q_null=self.q_null,
            f_coulomb=np.asarray(gains.friction_coulomb, dtype=np.float64),
            f_viscous=np.asarray(gains.friction_viscous, dtype=np.float64),
            v_smooth=float(gains.friction_v_smooth),
            tracking_window=float(gains.tracking_window),
            tracking_force_max=float(gains.tracking_force_max),
            tracking_torque_max=float(gains.tracking_torque_max),
        )
        self._setpoint = np.zeros((5, task.dim))
        self._pose = np.zeros((4, 3))
        self.fade_state = np.full(4, np.nan)  # alpha, tank (control.law.StepBuffers.fade)
        self.tracking = np.zeros(task.dim)  # this cycle's tracking feed-forward (N, Nm)
        self.rates = RateBuffers(
            _task_buffers(task.dim),
            _task_buffers(task.dim),
            np.zeros((4, 3)),
            np.zeros((4, 3)),
            self.tracking,
            np.zeros(6),
        )
        self.buffers = StepBuffers(
            tuple(task.buffers), self._setpoint, self._pose, self.fade_state, tuple(self.rates)
        )
        self._no_force = np.zeros(task.dim)
        # the compiled step's arguments, made once (geometry.bvh.Fields)
        self._robot, self._frame = tuple(robot.terms), tuple(task.frame)
        self._robot_rates = tuple(robot.rates)
        self._tree, self._tables = tuple(task.surface.tree), tuple(task.tables)
        self._params, self._buffers = tuple(self.params), tuple(self.buffers)
        self.R_tool = self._pose[0:3]  # this cycle's tool orientation, for the mode layer
        self._hint = -1  # leaf-order index of last cycle's proxy face

    def reset(self) -> None:
        """Forget the search hint (the next query searches the whole tree) and the
        fade's state (the next cycle starts with alpha(d) and a full tank)."""
        self._hint = -1
        self.fade_state[:] = np.nan

    @contextmanager
    def uncommitted(self) -> Iterator[None]:
        """Torques evaluated inside leave the law's state (the search hint, the fade's
        alpha and tank) as it was: for a switch's old mode, whose evaluation feeds the
        torque blend while the new mode's steps the law (``control.modes.Controller``)."""
        hint, alpha, tank = self._hint, float(self.fade_state[0]), float(self.fade_state[1])
        try:
            yield
        finally:
            self._hint = hint
            self.fade_state[0], self.fade_state[1] = alpha, tank

    def torque(self, state: JointState, setpoint: Setpoint) -> TorqueCommand:
        """The law's torque before limits (the mode layer blends these, the controller
        limits them)."""
        q = np.ascontiguousarray(state.q, dtype=np.float64)
        dq = np.ascontiguousarray(state.dq, dtype=np.float64)
        task = self.task
        self.robot.refresh_terms(q)  # pinocchio is fine with NaN; checked in the kernel
        rho_ddot = self._no_force if setpoint.rho_ddot is None else setpoint.rho_ddot
        h = self.params.tracking_window
        # at rest the feed-forward is exactly zero: skip its cost (and keep the torque
        # bit-identical to eq. (20)'s)
        track = h > 0.0 and (bool(np.any(setpoint.rho_dot)) or bool(np.any(rho_ddot)))
        if track:
            self.robot.refresh_rates(q, dq, h)
        tau = np.empty(DOF)  # the caller's: a switch blends two of these
        k = control_step(
            q,
            dq,
            setpoint.rho,
            setpoint.rho_dot,
            self.k if setpoint.k is None else setpoint.k,
            self._no_force if setpoint.f_ff is None else setpoint.f_ff,
            rho_ddot,
            self._hint,
            track,
            self._robot,
            self._robot_rates,
            self._frame,
            self._tree,
            self._tables,
            self._params,
            self._buffers,
            tau,
        )
        rho_d = self._setpoint[0].copy()  # d clamped by the kernel
        if k < 0:
            return TorqueCommand(np.zeros(DOF), FAULTS[k], np.full(task.dim, np.nan), rho_d)
        self._hint = k
        return TorqueCommand(tau, None, task.rho.copy(), rho_d)


def _task_buffers(m: int) -> tuple[NDArray[np.float64], ...]:
    """Fields of a ``control.task.TaskBuffers`` for the rate evaluations."""
    return tuple(TaskBuffers(np.empty(OUT_WIDTH), np.empty(m), np.empty((m, 6))))
