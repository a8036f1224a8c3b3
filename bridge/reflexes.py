"""The contact-force reflex: a service-loop monitor that FAULTs (brakes) when the probe
pushes on the patient harder or deeper than the configured limits.

Two independent measures, both every ACTIVE cycle, before the controller's update:

- the contact force: from the flange F/T sensor when the state says its wrench is valid,
  otherwise estimated from the joint torques with the robot model (quasi-static:
  ``J^T F_ext = h(q, dq) - tau``, the inertial term ``M ddq`` left out: there is no
  measured acceleration, so fast motion reads as force and errs towards a stop);
- the penetration: the tool tip's signed distance ``d`` to the patient surface (the
  task coordinate; negative is in the tissue). A hand pushing on the probe below the
  F/T sensor presses it into the patient while the sensor sees only the difference of
  the two forces; the depth sees it (docs/protocol.md, "Reflexes").

Reaction: FAULT, so the loop sends the brake request and zero torque (the reasons are
in docs/protocol.md).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from meshimp.control.controller import JointState
from meshimp.control.robot import Dynamics, RobotModel
from meshimp.geometry import SurfaceModel

GRAVITY = np.array([0.0, 0.0, -9.81])


class ReflexLimits(BaseModel):
    """The ``reflex`` section of the service config.

    max_force: N, the contact force that stops the scan (default 20 N: diagnostic
        scans press with 5-20 N, and ISO/TS 15066's quasi-static limits for the chest
        and the abdomen, 140 N and 110 N, are five times higher; docs/protocol.md).
    max_penetration: m, the tip's depth below the patient surface (-d) that stops it.

    Raises:
        pydantic.ValidationError: a value out of range (a ValueError).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)

    enabled: bool = Field(default=True, description="run the reflex while ACTIVE")
    # the protocol's wrench field reaches +-40.9 N an axis: a larger limit could not be seen
    max_force: float = Field(default=20.0, gt=0.0, le=40.0, description="N, contact force")
    max_penetration: float = Field(
        default=0.01, gt=0.0, le=0.05, description="m below the surface (-d)"
    )


class ForceReflex:
    """``check(state, t) -> reason | None`` (``bridge.service.Monitor``).

    Args:
        robot: its own model of the arm (not the controller's: this one's pinocchio data
            is refreshed here, at the measured state, before the controller's update).
        surface: the patient surface, in its own frame.
        T_world_surface: (4, 4) where the surface lies in the world.
        limits: the ``reflex`` section.
        tool_mass: kg beyond the F/T sensor, whose weight the sensor also reads.
    """

    name = "force reflex"

    def __init__(
        self,
        robot: RobotModel,
        surface: SurfaceModel,
        T_world_surface: NDArray[np.float64],
        limits: ReflexLimits,
        tool_mass: float = 0.0,
    ) -> None:
        self.robot, self.surface, self.limits = robot, surface, limits
        T = np.asarray(T_world_surface, dtype=np.float64)
        self._R_ws, self._t_ws = T[:3, :3].copy(), T[:3, 3].copy()
        self.tool_mass = tool_mass
        self._face: int | None = None
        self.force = 0.0  # N, the last check's contact force
        self.depth = 0.0  # m, the last check's penetration (-d)
        self.source = ""  # where the force came from

    def contact_force(self, state: JointState, dyn: Dynamics) -> tuple[float, str]:
        """The contact force's magnitude (N) and where it came from; ``dyn`` at the
        state."""
        if state.wrench is not None:
            # the flange pushes the tool with R w; the rest of the tool's balance is its
            # weight and the contact: f_contact = -(R w + m G)
            f = dyn.R @ state.wrench[:3] + self.tool_mass * GRAVITY
            return float(np.linalg.norm(f)), "F/T"
        # the wrench on the tip that explains the torques the gravity and motion do not
        F_ext = np.linalg.lstsq(dyn.J.T, dyn.h - np.asarray(state.tau), rcond=None)[0]
        return float(np.linalg.norm(F_ext[:3])), "joint torques"

    def penetration(self, p_tip: NDArray[np.float64]) -> float:
        """The tool tip's depth below the surface, m (-d; negative outside)."""
        x = self._R_ws.T @ (p_tip - self._t_ws)
        sp = self.surface.query(x, self._face)
        self._face = sp.face
        return -sp.distance

    def check(self, state: JointState, t: float) -> str | None:
        lim = self.limits
        dyn = self.robot.dynamics_views(state.q, state.dq)
        self.depth = self.penetration(dyn.p)
        # (not <=: a NaN, a sensor's or the model's on garbage, is no reading within)
        if not self.depth <= lim.max_penetration:
            return (
                f"penetration {self.depth * 1e3:.1f} mm below the surface > "
                f"reflex.max_penetration {lim.max_penetration * 1e3:g} mm"
            )
        self.force, self.source = self.contact_force(state, dyn)
        if not self.force <= lim.max_force:
            return (
                f"contact force {self.force:.1f} N ({self.source}) > "
                f"reflex.max_force {lim.max_force:g} N"
            )
        return None
