"""The service configuration: one typed, frozen schema loaded from YAML, with defaults.

Each component owns its section (``bridge.service.WatchdogLimits``,
``bridge.transport.BusConfig``, ``hw_sim.faults.EmulatorSection``); this module owns the
rest and the rules between sections. Every field has its default here or in its
section, once. Every error names the field (dotted path), the value and what is allowed,
and the service refuses to start (``ConfigError``). Paths in the file are relative to the
file. Precedence: CLI options > environment (``MESHIMP_*`` where documented) > file >
defaults. ``meshimp config schema`` exports the JSON Schema for editors, ``meshimp config
check`` validates a file.
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import os
import re
import stat
import sys
import types
from collections import defaultdict
from pathlib import Path
from typing import Annotated, Any, Literal, TypeGuard, Union, get_args, get_origin

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    RootModel,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import ErrorDetails, PydanticCustomError

from meshimp.bridge import busload
from meshimp.bridge.collision import CollisionLimits
from meshimp.bridge.ctl import not_a_socket
from meshimp.bridge.protocol import TAU_QUANTUM
from meshimp.bridge.reflexes import ReflexLimits
from meshimp.bridge.service import SEQ_AMBIGUOUS, WatchdogLimits, sub_quantum
from meshimp.bridge.transport import BusConfig, ExistingFile, TransportError
from meshimp.bridge.transport import refuse as _refuse
from meshimp.bridge.udp import read_key
from meshimp.control.messages import show as _show
from meshimp.control.trajectory import MAX_DEPTH, MAX_HEIGHT
from meshimp.geometry import table
from meshimp.geometry.errors import shown
from meshimp.hw_sim.faults import EmulatorSection

ModeName = Literal["hands_on", "autonomous", "teleop", "mesh_ff", "cartesian_ff"]
MODES: tuple[str, ...] = get_args(ModeName)
TRAJECTORY_MODES = ("autonomous", "mesh_ff", "cartesian_ff")  # they follow a trajectory
FORCE_MODES = ("hands_on", "teleop")  # those that may estimate k_object
CAN_TRANSPORTS = ("socketcan", "python-can")  # the CAN FD bus, loaded by the protocol
ROLL_STIFFNESS = 50.0  # Nm/rad: the 6th stiffness when surface.roll_axis is set alone
# s1, s2, d (N/m) and the orientations (Nm/rad): what the arm's impedance can render
# (DLR LWR/MIRO: a few kN/m Cartesian; the seed uses 2500) with a margin of four
STIFFNESS_MAX = (10_000.0, 10_000.0, 10_000.0, 500.0)
STIFFNESS_UNIT = ("N/m", "N/m", "N/m", "Nm/rad", "Nm/rad", "Nm/rad")
STIFFNESS_NAME = ("s1", "s2", "d", "eps1", "eps2", "the roll axis")
MAX_WAIT_S = 1.0  # a state wait longer than this is no watchdog
# Ranges of the numbers below: what a 7-DoF arm with a probe on a patient can sensibly be
# set to, wide enough for any such arm and narrow enough that a slip (mm for m, degrees
# for radians, a dropped decimal point, 1e300) is refused by name.
REACH = 3.0  # m: no arm of this class reaches further (MIRO, LWR, iiwa: about 1 m)
SCAN_SPEED = 0.25  # m/s: ISO 10218-1's reduced speed, the most a probe on a patient moves
MAX_FORCE = 40.0  # N: reflex.max_force's ceiling (the protocol's wrench range)


class ConfigError(ValueError):
    """The configuration cannot be used; the message names the field.

    ``problems``: every problem found, one line each; the message is the first (and how
    many more there are), so that a command says it in one line.
    """

    def __init__(self, problems: str | list[str]) -> None:
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        more = len(self.problems) - 1
        super().__init__(
            self.problems[0]
            + (f" (and {more} more: meshimp config check lists them)" if more else "")
        )


class Section(BaseModel):
    """A frozen part of the schema: unknown keys refused; numbers refuse strings and
    booleans, integers fractions, and none is NaN or infinite."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)


def _word(key: object) -> str:
    """A mapping's key in a dotted path: a string cut short and escaped (repr's, without
    its quotes), so that a line break in it cannot split a message's line."""
    return _show(key)[1:-1] if isinstance(key, str) else str(key)


def _relative_path(value: object, info: ValidationInfo) -> Path:
    if not isinstance(value, str | Path) or not str(value):
        raise PydanticCustomError("path_type", "{value}; expected a path", {"value": _show(value)})
    path = Path(value).expanduser()  # (as the existing files' paths are)
    return path if path.is_absolute() else Path((info.context or {}).get("base", ".")) / path


# a path the service creates (a socket): relative to the config file, need not exist
RelativePath = Annotated[Path, BeforeValidator(_relative_path)]
SUN_PATH_MAX = 107  # bytes: sockaddr_un's sun_path holds 108 with the closing NUL
RUNTIME_ROOT = Path("/run")  # systemd's RuntimeDirectory= makes its folders at start
KERNEL_TREES = (Path("/proc"), Path("/sys"), Path("/dev"))
FILES_TMPFS = Path("/dev/shm")  # in /dev, but a tmpfs for files


def kernel_tree(path: Path) -> Path | None:
    """The kernel's tree (/proc, /sys, /dev) ``path`` lies in, symlinks followed, or
    None. Nothing the service writes belongs there: as root, writes into /dev succeed
    (a file among the devices) and those into /proc and /sys fail deep in a run."""
    real = Path(os.path.realpath(path))
    if real.is_relative_to(FILES_TMPFS):
        return None
    return next((tree for tree in KERNEL_TREES if real.is_relative_to(tree)), None)


def _bindable(path: Path) -> Path:
    """A path the service can bind its control socket at (``bridge.ctl``, which refuses
    the same at start, and a live service's socket too): short enough, in a directory
    (or one systemd makes at start, in /run), free or a stale socket, never another
    file (left as it is)."""

    def refuse(why: str) -> PydanticCustomError:
        return PydanticCustomError(
            "control_socket", "{path}: {why}", {"path": shown(path), "why": why}
        )

    size = len(os.fsencode(path))
    if size > SUN_PATH_MAX:
        raise refuse(f"{size} bytes; a Unix socket's path holds at most {SUN_PATH_MAX}")
    tree = kernel_tree(path)
    if tree is not None:
        raise refuse(f"under {tree}, the kernel's; name a path in /run or the service's own")
    try:
        st = path.lstat()
    except OSError as exc:
        parent = path.parent
        if parent.is_dir():
            if isinstance(exc, FileNotFoundError):
                return path
            raise refuse(f"cannot check: {exc.strerror}") from None
        if parent.exists():
            raise refuse(f"not a directory: {shown(parent)}") from None
        if parent.parent == RUNTIME_ROOT:
            return path
        raise refuse(f"no such directory {shown(parent)}") from None
    if not stat.S_ISSOCK(st.st_mode):
        raise refuse(not_a_socket(path, st))
    return path


SocketPath = Annotated[RelativePath, AfterValidator(_bindable)]
Position = Annotated[float, Field(ge=-REACH, le=REACH)]  # m
Vec3 = Annotated[tuple[Position, Position, Position], Field(strict=False)]
# rad: more than a turn either way is degrees written for radians
Angle = Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi)]
# s, in m on the mesh: a patient's surface is smaller than a metre each way
Coordinate = Annotated[float, Field(ge=-1.0, le=1.0)]
Vec2 = Annotated[tuple[Coordinate, Coordinate], Field(strict=False)]
# a direction's component (it is normalized where it is used): [-1, 1] names any direction
Unit = Annotated[float, Field(ge=-1.0, le=1.0)]
# m, d from the surface (as a waypoint file's, control.trajectory)
Distance = Annotated[float, Field(ge=-MAX_DEPTH, le=MAX_HEIGHT)]
Translation = Annotated[float, Field(ge=0.0, le=STIFFNESS_MAX[0])]  # N/m
Rotation = Annotated[float, Field(ge=0.0, le=STIFFNESS_MAX[3])]  # Nm/rad
PerJoint = Annotated[tuple[Rotation, ...], Field(min_length=7, max_length=7, strict=False)]
Harmonic = Annotated[float, Field(ge=0.0, le=100.0)]  # a Lissajous frequency ratio


class RobotConfig(Section):
    """The arm's model and the probe on it."""

    model: ExistingFile = Field(description="the arm: an MJCF or URDF file")
    tool_frame: str = Field(default="tool_tip", description="the probe tip's frame in the model")
    # 15 kg: above the payload of any arm of this class (KUKA iiwa 14: 14 kg)
    tool_mass: float | None = Field(
        default=None, ge=0.0, le=15.0, description="kg beyond the F/T sensor (its load calibration)"
    )


class SurfaceConfig(Section):
    """The patient surface and where it lies in the robot's base frame."""

    mesh: ExistingFile = Field(description="the patient surface: an STL, OBJ or PLY file")
    units: Literal["m", "cm", "mm"] = Field(default="m", description="of the mesh file")
    parametrize: bool = Field(default=True, description="ARAP coordinates s (else d only)")
    d_max: float | None = Field(
        default=None, gt=0.0, le=0.5, description="m; default: from the curvature"
    )
    position: Vec3 = Field(
        default=(0.55, 0.0, 0.0), description="m, the mesh frame in the base frame"
    )
    rpy: Annotated[tuple[Angle, Angle, Angle], Field(strict=False)] = Field(
        default=(0.0, 0.0, 0.0), description="rad, roll-pitch-yaw of the mesh frame"
    )
    roll_axis: Annotated[tuple[Unit, Unit, Unit], Field(strict=False)] | None = Field(
        default=None, description="mesh frame; adds the roll coordinate (a 6th stiffness)"
    )

    @field_validator("roll_axis")
    @classmethod
    def _non_zero(cls, axis: tuple[float, float, float] | None) -> Any:
        if axis is not None and not any(axis):
            raise PydanticCustomError(
                "roll_axis", "{axis} must be a non-zero direction", {"axis": _show(list(axis))}
            )
        return axis


class LissajousConfig(Section):
    """Seed eq. (23): s = A (sin(a w t), sin(b w t)) + centre, d = d0 + A_d sin(c w t).
    The seed uses A = A_d = 45 mm, w = 0.12 1/s, (a, b, c) = (3, 4, 4); its d swing
    exceeds d_max and was clamped by the controller. The default scans at a constant
    negative distance (A_d = 0), as the demo does."""

    type: Literal["lissajous"]
    amplitude: float = Field(default=0.045, ge=0.0, le=0.5, description="m, A")
    omega0: float = Field(default=0.12, gt=0.0, le=10.0, description="1/s, w")
    harmonics: Annotated[tuple[Harmonic, Harmonic, Harmonic], Field(strict=False)] = Field(
        default=(3.0, 4.0, 4.0), description="(a, b, c)"
    )
    centre: Vec2 = Field(default=(0.0, 0.0), description="m, in s")
    d0: Distance = Field(default=-0.003, description="m")
    d_amplitude: float = Field(default=0.0, ge=-0.5, le=0.5, description="m, A_d")


class RasterConfig(Section):
    """Boustrophedon lines along s1, ``spacing`` apart in s2, at distance d0."""

    type: Literal["raster"]
    width: float = Field(gt=0.0, le=1.0, description="m, along s1")
    height: float = Field(ge=0.0, le=1.0, description="m, along s2")
    spacing: float = Field(gt=0.0, le=1.0, description="m, between lines")
    d0: Distance = Field(default=-0.003, description="m")
    speed: float = Field(default=0.02, gt=0.0, le=SCAN_SPEED, description="m/s at most")
    centre: Vec2 = Field(default=(0.0, 0.0), description="m, in s")


class WaypointsConfig(Section):
    """Waypoints from a CSV file with a header ``s1,s2,d`` (m)."""

    type: Literal["waypoints"]
    file: ExistingFile = Field(description="CSV with a header s1,s2,d (m)")
    speed: float = Field(default=0.02, gt=0.0, le=SCAN_SPEED, description="m/s at most")


TrajectoryConfig = Annotated[
    Union[LissajousConfig, RasterConfig, WaypointsConfig],  # noqa: UP007
    Field(discriminator="type"),
]


class ModeConfig(Section):
    """One mode's settings (each mode reads the fields it uses)."""

    d: Distance = Field(default=-0.003, description="m, the distance set-point (or from force_n)")
    force_n: float | None = Field(
        default=None, ge=0.0, le=MAX_FORCE, description="N, contact force; needs k_object"
    )
    # soft tissue is 0.1-10 kN/m; 100 kN/m is harder than any phantom
    k_object: float | None = Field(
        default=None, gt=0.0, le=100_000.0, description="N/m, the tissue stiffness"
    )
    trajectory: TrajectoryConfig | None = Field(
        default=None, description="autonomous, mesh_ff, cartesian_ff"
    )
    v_max: float = Field(default=0.05, gt=0.0, le=SCAN_SPEED, description="m/s, teleop")
    # longer than a second without a command is no deadman
    deadman: float = Field(default=0.2, gt=0.0, le=1.0, description="s without a command, teleop")
    feedforward_n: float = Field(
        default=2.0, ge=0.0, le=MAX_FORCE, description="N, the mesh_ff / cartesian_ff push"
    )
    cartesian_stiffness: Annotated[
        tuple[Translation, Translation, Translation, Rotation, Rotation, Rotation],
        Field(strict=False),
    ] = Field(
        default=(2500.0, 2500.0, 0.0, 50.0, 50.0, 50.0), description="cartesian_ff (N/m, Nm/rad)"
    )
    estimate_k_object: bool = Field(
        default=False, description="hands_on / teleop with force_n: k_object online (F/T)"
    )


_ONE_MODE: dict[ModeName, ModeConfig] = {"hands_on": ModeConfig()}

# Nm, Nm s/rad: a torque-sensing arm's joints leave a few tenths (Gaz et al., RA-L 2019);
# 20 Nm and 50 Nm s/rad would be a gearbox without a torque loop, no friction to cancel
Coulomb = Annotated[float, Field(ge=0.0, le=20.0)]
Viscous = Annotated[float, Field(ge=0.0, le=50.0)]


class FrictionCompensationConfig(Section):
    """``control.friction_compensation``: the joints' identified friction, added to the
    commanded torque as fraction (coulomb tanh(dq / v_smooth) + viscous dq). Passive
    while fraction times the identified values is at most the true friction; more than
    that feeds energy in (docs/derivations.md, "Joint friction compensation")."""

    coulomb: Annotated[tuple[Coulomb, ...], Field(min_length=7, max_length=7, strict=False)] = (
        Field(description="Nm per joint")
    )
    viscous: Annotated[tuple[Viscous, ...], Field(min_length=7, max_length=7, strict=False)] = (
        Field(description="Nm s/rad per joint")
    )
    # below twice the wire's velocity quantum (1 mrad/s, docs/protocol.md) the tanh is
    # a sign function that one quantum of noise flips by the whole Coulomb torque; past
    # 1 rad/s (about the arm's top speed) it no longer models Coulomb friction
    v_smooth: float = Field(
        default=0.01, ge=2e-3, le=1.0, description="rad/s over which the Coulomb part turns"
    )
    # above 1 the compensation exceeds the model it was identified as: not passive. No
    # default: the margin below 1 is against an identification biased high, which only
    # whoever identified it can judge, and 1 (the old default) is no margin at all
    fraction: float = Field(
        ge=0.0,
        le=1.0,
        description="share of the identified values compensated; passive while that share "
        "of them is at most the true friction",
    )


class TrackingFeedforwardConfig(Section):
    """``control.tracking_feedforward``: Ott's tracking impedance on top of eq. (20),
    adding Lambda rho_ddot_d + mu rho_dot_d while the set-point moves (nothing at rest;
    docs/derivations.md, "Tracking a moving set-point with eq. (20)"), in every mode of
    the mesh law (``cartesian_ff`` runs eq. 24, which has no such term). Not the seed's
    law: its experiments run without it."""

    # the Jacobian's rate is a difference over +-window of the arm's motion: at least a
    # 4 kHz cycle, at most 20 ms (past that it smooths what it should follow)
    window: float = Field(
        default=0.005, ge=2.5e-4, le=0.02, description="s, the Jacobian rate's difference step"
    )
    # what it may push the tool with: no default, the margin over what a scan needs is
    # the user's to set (docs/results.md has what III-A needs); at most the 20 N force
    # reflex's order, and a torque a hand resists
    force_max: float = Field(ge=0.0, le=20.0, description="N on the tool, at most")
    torque_max: float = Field(ge=0.0, le=5.0, description="Nm on the tool, at most")


class ControlConfig(Section):
    """The impedance controller and its modes."""

    # 100 Hz: the heartbeat's and the enable repeat's rate; 4 kHz: the most one CAN FD bus
    # carries at 1 / 5 Mbit/s is below it (docs/protocol.md, "Bus budget")
    rate_hz: float = Field(
        default=3000.0, ge=100.0, le=4000.0, description="the loop's rate (the arm's clock)"
    )
    # (the orientations' own ceiling, 500 Nm/rad, is checked with the others below)
    stiffness: tuple[Translation, ...] = Field(
        default=(2500.0, 2500.0, 1000.0, 50.0, 50.0),
        strict=False,
        description="s1, s2, d (N/m), eps1, eps2 (Nm/rad)[, roll (Nm/rad)]",
    )
    damping_ratio: float = Field(default=0.7, gt=0.0, le=2.0)
    # above the critical damping of the stiffest s on the arm's few kg (2 sqrt(k m) at
    # 10 kN/m and 10 kg: 630 N s/m)
    free_damping: float = Field(
        default=5.0, ge=0.0, le=1000.0, description="N s/m on a free (zero-stiffness) s"
    )
    # the nullspace holds a posture softly, below the task's orientation ceiling; its
    # damping at most critical for that on a 1 kg m^2 link (2 sqrt(500) = 45)
    null_stiffness: PerJoint = Field(default=(5.0,) * 7, description="Nm/rad")
    null_damping: Annotated[
        tuple[Annotated[float, Field(ge=0.0, le=50.0)], ...],
        Field(min_length=7, max_length=7, strict=False),
    ] = Field(default=(0.5,) * 7, description="Nm s/rad")
    # a band beyond d_max (which is at most 0.5 m)
    fade_width: float = Field(default=0.01, gt=0.0, le=0.1, description="m")
    d_margin: float = Field(
        default=0.002,
        gt=0.0,
        le=0.05,
        description="m: the commanded d is clamped this far inside d_max (below surface.d_max)",
    )
    tau_rate_max: Annotated[
        tuple[Annotated[float, Field(gt=0.0, le=100_000.0)], ...],
        Field(min_length=7, max_length=7, strict=False),
    ] = Field(
        default=(1000.0,) * 7, description="Nm/s, the controller's limiter (libfranka's 1000)"
    )
    free_orientation: bool = Field(
        default=False, description="an orientation stiffness of 0 is meant (the probe tilts freely)"
    )
    friction_compensation: FrictionCompensationConfig | None = Field(
        default=None, description="the joints' friction feed-forward; default none"
    )
    tracking_feedforward: TrackingFeedforwardConfig | None = Field(
        default=None, description="the tracking impedance's feed-forward; default none (eq. 20)"
    )
    # a switch slower than 10 s is a stall, not a ramp
    ramp_time: float = Field(default=0.5, gt=0.0, le=10.0, description="s, bumpless switching")
    initial_mode: str = Field(
        default="hands_on",
        json_schema_extra={"enum": list(MODES)},
        description="default: the first mode",
    )
    modes: dict[ModeName, ModeConfig] = Field(
        default_factory=lambda: _ONE_MODE.copy(),
        description="mode name -> its settings",
    )

    @model_validator(mode="before")
    @classmethod
    def _first_mode_by_default(cls, data: Any) -> Any:
        if isinstance(data, dict) and "initial_mode" not in data:
            modes = data.get("modes")
            if isinstance(modes, dict) and modes:
                return {**data, "initial_mode": next(iter(modes))}
        return data

    @field_validator("stiffness", mode="before")
    @classmethod
    def _five_or_six(cls, k: Any) -> Any:
        if isinstance(k, list | tuple) and len(k) not in (5, 6):
            raise PydanticCustomError(
                "stiffness",
                "{k} must be a list of 5 numbers (s1, s2, d, eps1, eps2), or 6 with "
                "surface.roll_axis",
                {"k": _show(list(k))},
            )
        if isinstance(k, list | tuple):
            # the ceilings with their units, before the numbers' own check (which knows
            # only the translations' 10 kN/m)
            over = [
                ((i,), f"{_show(x)} must be <= {STIFFNESS_MAX[min(i, 3)]:g} ({STIFFNESS_UNIT[i]})")
                for i, x in enumerate(k)
                if type(x) in (int, float) and math.isfinite(x) and x > STIFFNESS_MAX[min(i, 3)]
            ]
            _refuse(*over)
        return k

    @field_validator("modes", mode="before")
    @classmethod
    def _known_modes(cls, modes: Any) -> Any:
        if not isinstance(modes, dict) or not modes:
            raise PydanticCustomError(
                "modes",
                "{modes} must map mode names to settings; modes: {allowed}",
                {"modes": _show(modes), "allowed": str(list(MODES))},
            )
        unknown = [(n,) for n in modes if n not in MODES]
        _refuse(*((at, f"unknown mode {_show(at[0])}; modes: {list(MODES)}") for at in unknown))
        # ``hands_on:`` with nothing under it (YAML's null): the mode with its defaults
        return {name: {} if settings is None else settings for name, settings in modes.items()}

    @model_validator(mode="after")
    def _modes_have_what_they_need(self) -> ControlConfig:
        problems: list[tuple[tuple[str | int, ...], str]] = []
        if self.stiffness[2] <= 0:
            problems.append(
                (("stiffness", 2), "the d stiffness must be > 0 (positive definite on d)")
            )
        for i, k in enumerate(self.stiffness):
            if i >= 3 and k == 0 and not self.free_orientation:
                problems.append(
                    (
                        ("stiffness", i),
                        f"an orientation stiffness of 0 leaves the probe free to tilt about "
                        f"{STIFFNESS_NAME[i]}; allowed: > 0, or 0 with control.free_orientation: "
                        "true",
                    )
                )
        for name, m in self.modes.items():
            if m.force_n is not None and m.k_object is None:
                problems.append(
                    (
                        ("modes", name, "force_n"),
                        f"{_show(m.force_n)} needs k_object in the same mode (N/m, the tissue "
                        "stiffness)",
                    )
                )
            if m.estimate_k_object and (name not in FORCE_MODES or m.force_n is None):
                problems.append(
                    (
                        ("modes", name, "estimate_k_object"),
                        "needs force_n, in hands_on or teleop (k_object is the prior)",
                    )
                )
            if name in TRAJECTORY_MODES and m.trajectory is None:
                kinds = [_tag(t) for t in _TRAJECTORIES]
                problems.append(
                    (("modes", name), f"mode {name!r} needs a trajectory (types: {kinds})")
                )
        if self.initial_mode not in self.modes:
            problems.append(
                (
                    ("initial_mode",),
                    f"{_show(self.initial_mode)} is not configured; configured: {list(self.modes)}",
                )
            )
        _refuse(*problems)
        return self


_TRAJECTORIES = (LissajousConfig, RasterConfig, WaypointsConfig)


class RealtimeConfig(Section):
    """priority: SCHED_FIFO 1..99; cpus: the loop's CPUs; mlockall: lock all memory;
    busy_poll: spin on the socket while waiting for the state instead of sleeping in
    poll (saves the wake-up from an idle CPU, docs/benchmarks.md; needs ``cpus``, the
    isolated core it takes); cpu_latency_us: while the service runs, no CPU idles in a
    state slower to leave (a PM QoS request, ``meshimp.realtime.cpu_latency``; 0: idle
    CPUs poll instead of halting)."""

    priority: int | None = Field(default=None, ge=1, le=99, description="SCHED_FIFO priority")
    # below 65536: more than any Linux configures (NR_CPUS <= 8192), and a CPU set
    # that size is small; which CPUs exist is checked when the service starts
    cpus: (
        Annotated[
            tuple[Annotated[int, Field(ge=0, le=65535)], ...],
            Field(min_length=1, max_length=256, strict=False),
        ]
        | None
    ) = Field(default=None, description="the loop's CPUs (an isolated core)")
    mlockall: bool = Field(default=False, description="lock all memory")
    busy_poll: bool = Field(default=False, description="spin for states on realtime.cpus")
    cpu_latency_us: int | None = Field(
        default=None, ge=0, le=2_000_000_000, description="PM QoS request; 0: idle CPUs poll"
    )

    @field_validator("busy_poll")
    @classmethod
    def _needs_a_core(cls, busy_poll: bool, info: ValidationInfo) -> bool:
        if busy_poll and "cpus" in info.data and info.data["cpus"] is None:
            raise PydanticCustomError(
                "busy_poll",
                "spinning takes a whole core; set realtime.cpus to the isolated core it may take",
            )
        return busy_poll


def _emulator_bus(bus: BusConfig) -> bool:
    """Whether ``bus`` can only lead to the emulator (never a real arm): in this
    process, UDP to a loopback address (not resolved here: ``localhost`` by name),
    a virtual CAN interface, python-can's buses of processes (``virtual``,
    ``udp_multicast``, which no arm speaks). A config with an emulator section may
    still drive a real arm (demo.yaml with the bus changed to can0): the section says
    how ``meshimp sim`` runs, not what is at the other end."""
    if bus.transport == "inproc":
        return True
    if bus.transport == "udp":
        host = bus.peer[0]
        with contextlib.suppress(ValueError):
            return ipaddress.ip_address(host).is_loopback
        return host == "localhost"
    if bus.transport == "socketcan" or (
        bus.transport == "python-can" and bus.interface == "socketcan"
    ):
        return bus.channel.startswith("vcan")
    return bus.transport == "python-can" and bus.interface in ("virtual", "udp_multicast")


class ServiceConfig(Section):
    """The whole service: ``meshimp run`` and ``meshimp sim`` read one of these."""

    robot: RobotConfig
    surface: SurfaceConfig
    control: ControlConfig = ControlConfig()
    bus: BusConfig = BusConfig()
    watchdog: WatchdogLimits = WatchdogLimits()
    reflex: ReflexLimits = Field(default=ReflexLimits(), description="the contact-force reflex")
    collision: CollisionLimits = Field(
        default=CollisionLimits(), description="the link-vs-patient collision monitor"
    )
    realtime: RealtimeConfig = RealtimeConfig()
    telemetry_queue: int = Field(
        default=1024, ge=1, le=1 << 20, description="records the telemetry ring holds"
    )
    emulator: EmulatorSection = EmulatorSection()
    control_socket: SocketPath | None = Field(
        default=None, description="bridge.ctl's socket; none: no runtime control"
    )

    @property
    def lockstep_emulator(self) -> bool:
        """Whether the arm is the lockstep emulator, by this config: an emulator section
        with ``timing: lockstep`` written in it (the field's default is lockstep too, and
        a real arm's config may carry an emulator section for its start pose alone), on
        a bus only it can be on (``_emulator_bus``). Such an arm sends its next state on
        the answer (or its own wait), at the controller's pace, faster or slower than
        real time; any other arm on its own clock."""
        return (
            "emulator" in self.model_fields_set
            and "timing" in self.emulator.model_fields_set
            and self.emulator.timing == "lockstep"
            and _emulator_bus(self.bus)
        )

    @model_validator(mode="before")
    @classmethod
    def _defaults_where_the_file_has_none(cls, data: Any) -> Any:
        """A section with nothing under it (YAML's null) is the section's defaults; with
        surface.roll_axis and no control.stiffness: the defaults and a roll stiffness."""
        if not isinstance(data, dict):
            return data
        sections = {k for k, f in cls.model_fields.items() if _is_model(f.annotation)}
        data = {k: v for k, v in data.items() if not (v is None and k in sections)}
        surface, control = data.get("surface"), data.get("control") or {}
        if (
            isinstance(surface, dict)
            and surface.get("roll_axis") is not None
            and isinstance(control, dict)
            and "stiffness" not in control
        ):
            k = ControlConfig.model_fields["stiffness"].default
            return {**data, "control": {**control, "stiffness": [*k, ROLL_STIFFNESS]}}
        return data

    @model_validator(mode="after")
    def _sections_agree(self) -> ServiceConfig:
        c, bus = self.control, self.bus
        problems: list[tuple[tuple[str | int, ...], str]] = []
        dim = 6 if self.surface.roll_axis is not None else 5
        if len(c.stiffness) != dim:
            problems.append(
                (
                    ("control", "stiffness"),
                    f"{_show(list(c.stiffness))} must be a list of {dim} numbers "
                    + (
                        "(surface.roll_axis adds the roll stiffness)"
                        if dim == 6
                        else "(a 6th, the roll stiffness, needs surface.roll_axis)"
                    ),
                )
            )
        if bus.transport == "udp" and bus.key_file is None:
            problems.append((("bus", "key_file"), "the udp transport needs a key file (chmod 600)"))
        elif bus.transport == "udp" and bus.key_file is not None:
            try:  # as the service will read it: refused here, not first at start
                read_key(bus.key_file)
            except TransportError as exc:
                problems.append((("bus", "key_file"), str(exc)))
        if bus.transport == "python-can" and bus.interface is None:
            problems.append(
                (
                    ("bus", "interface"),
                    "the python-can transport needs an interface (a python-can interface "
                    "name: pcan, kvaser, slcan, socketcan, virtual, ...)",
                )
            )
        if bus.transport in CAN_TRANSPORTS:
            load = busload.load(
                busload.default_layout(c.rate_hz), c.rate_hz, bus.bitrate_nominal, bus.bitrate_data
            )
            if load > busload.MAX_LOAD:
                problems.append(
                    (
                        ("control", "rate_hz"),
                        f"{c.rate_hz:g} Hz loads the CAN FD bus to {load:.0%} at "
                        f"{bus.bitrate_nominal / 1e6:g} / {bus.bitrate_data / 1e6:g} Mbit/s; "
                        f"allowed <= {busload.MAX_LOAD:.0%} (meshimp busload)",
                    )
                )
        wd = self.watchdog
        wait = wd.wait_factor / c.rate_hz
        lockstep = self.lockstep_emulator
        if wait > MAX_WAIT_S:
            problems.append(
                (
                    ("watchdog", "wait_factor"),
                    f"{_show(self.watchdog.wait_factor)} periods at {c.rate_hz:g} Hz wait "
                    f"{wait:g} s for a state; allowed: <= {MAX_WAIT_S:g} s "
                    f"(wait_factor <= {MAX_WAIT_S * c.rate_hz:g})",
                )
            )
        elif wd.silence_periods > SEQ_AMBIGUOUS and not lockstep:
            problems.append(
                (
                    ("watchdog", "wait_factor"),
                    f"{_show(wd.wait_factor)} periods a window, {wd.missed_cycles} windows "
                    f"(watchdog.missed_cycles): a streaming arm silent for "
                    f"{wd.silence_periods:.12g} periods is not FAULTed, and past "
                    f"{SEQ_AMBIGUOUS} the 8-bit seq wraps unseen (256 states lost read as "
                    f"a duplicate); allowed: 1 + missed_cycles * wait_factor <= "
                    f"{SEQ_AMBIGUOUS}, or more for the lockstep emulator (emulator.timing: "
                    f"lockstep) on a bus only it can be on (inproc, UDP to a loopback "
                    f"address, vcan, python-can's virtual or udp_multicast)",
                )
            )
        # the bridge's own test (bridge/service.py, ServiceLoop), refused here in a line
        short = sub_quantum(self.watchdog.tau_rate_max, c.rate_hz)
        # the controller's limit, joint by joint by that test: the bridge sends the nearest
        # quantum, so below one a cycle the torque on the wire stands still, then steps a
        # whole quantum in one cycle (30 Nm/s at 3 kHz), whatever the limit says
        slow = [i for i, r in enumerate(c.tau_rate_max) if sub_quantum([r], c.rate_hz)]
        tighter = [
            i
            for i, (wd, ctl) in enumerate(
                zip(self.watchdog.tau_rate_max, c.tau_rate_max, strict=True)
            )
            if wd < ctl
        ]
        if short is not None:  # (the controller's too, or tighter than it, most likely)
            problems.append((("watchdog", "tau_rate_max"), short))
        elif slow:
            problems.append(
                (
                    ("control", "tau_rate_max"),
                    f"{_show(list(c.tau_rate_max))} is below one torque quantum "
                    f"({TAU_QUANTUM:g} Nm) a cycle at {c.rate_hz:g} Hz at joint index(es) "
                    f"{slow}: the wire would step the torque a quantum in one cycle, not "
                    f"limit its rate; allowed: >= {TAU_QUANTUM * c.rate_hz:g} Nm/s on every joint",
                )
            )
        elif tighter:
            problems.append(
                (
                    ("watchdog", "tau_rate_max"),
                    f"{_show(list(self.watchdog.tau_rate_max))} is below control.tau_rate_max "
                    f"{_show(list(c.tau_rate_max))} at joint index(es) {tighter}: the bridge's "
                    "second line would fault on every command the controller rate-limits; "
                    "allowed: >= control.tau_rate_max on every joint",
                )
            )
        for name, m in c.modes.items():
            if m.estimate_k_object and self.robot.tool_mass is None:
                problems.append(
                    (
                        ("control", "modes", name, "estimate_k_object"),
                        "needs robot.tool_mass (kg beyond the F/T sensor) to take the tool's "
                        "weight out of the measured force",
                    )
                )
        _refuse(*problems)
        return self


# ---- reading a file -----------------------------------------------------------------


# a config is a page of YAML: a file this large is a mistake (a log, an image, a device
# read without end), refused before it is read or parsed
MAX_CONFIG_BYTES = 1 << 20


def _read_yaml(p: Path) -> Any:
    """The YAML document in ``p``: a regular file of at most MAX_CONFIG_BYTES, no key
    given twice in one mapping (YAML would keep the last without a word).

    Raises:
        OSError, yaml.YAMLError, ConfigError.
    """
    try:
        text = table.read_small(p, MAX_CONFIG_BYTES, "a config is a page of YAML")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return parse_yaml(text, shown(p))


def parse_yaml(text: str | bytes, where: str) -> Any:
    """The YAML document in ``text`` as a config holds it (``where`` names it in a
    message): no key written twice in one mapping, merge keys (``<<``) as YAML means
    them (``_Loader``), no word or number YAML 1.1 reads as another (``_plain_scalar``).
    The one reading of a config's YAML, the file's and an override's (``meshimp
    experiment --set``).

    Raises:
        yaml.YAMLError, ConfigError.
    """
    loader = _Loader(text, where)
    try:
        root = loader.get_single_node()
        if root is None:
            return None
        _keys_once(root, "", where, set())
        return loader.construct_document(root)
    finally:
        loader.dispose()


_MERGE = "tag:yaml.org,2002:merge"
# a config has a few hundred keys; each merge reads its mappings' keys, so many merges of
# a large mapping (into many mappings, or many times into one) are quadratic in the
# file's size (10**7 keys from a 1 MB file): the keys merges read are counted
MAX_MERGED_KEYS = 100_000


class _Loader(yaml.SafeLoader):  # type: ignore[misc]  # (PyYAML has no types here)
    """PyYAML's safe loader with merge keys as yaml.org/type/merge.html means them: a
    key written in the mapping overrides a merged one, and of a list of merged mappings
    an earlier one overrides a later. PyYAML's own (6.0.4) tells keys apart by the
    identity of their strings: the later mapping wins unless the name is one letter,
    whose string CPython shares, and then a merged mapping's own key is dropped for the
    one it merged (yaml/pyyaml#953)."""

    def __init__(self, text: str | bytes, where: str) -> None:
        super().__init__(text)
        self.where = where
        self.flat: set[int] = set()  # the mappings merged already (aliases share them)
        self.open: set[int] = set()  # those being merged (a merge of its own ancestor)
        self.merged = 0  # the keys merges have read

    def flatten_mapping(self, node: yaml.MappingNode) -> None:
        if id(node) not in self.flat:
            self.open.add(id(node))
            written = {_name(key) for key, _ in node.value if key.tag != _MERGE}
            pairs: dict[object, tuple[yaml.Node, yaml.Node]] = {}
            for key, value in node.value:
                if key.tag != _MERGE:
                    pairs[_name(key)] = (key, value)
                    continue
                for source in self._sources(key, value):
                    self.merged += len(source.value)
                    if self.merged > MAX_MERGED_KEYS:
                        raise ConfigError(
                            f"{self.where}:{key.start_mark.line + 1}: merges (<<) give more "
                            f"than {MAX_MERGED_KEYS:,} keys; a config has a few hundred"
                        )
                    for pair in source.value:
                        if _name(pair[0]) not in written and _name(pair[0]) not in pairs:
                            pairs[_name(pair[0])] = pair
            node.value = list(pairs.values())
            super().flatten_mapping(node)  # (what else PyYAML does there: the value key, =)
            self.open.discard(id(node))
            self.flat.add(id(node))

    def _sources(self, key: yaml.Node, value: yaml.Node) -> list[yaml.MappingNode]:
        """The mappings ``<<: value`` merges, each merged in turn; a merge of anything
        else, or of a mapping that holds it, refused with the line of the ``<<``."""
        at = f"{self.where}:{key.start_mark.line + 1}: a merge (<<)"
        sources = value.value if isinstance(value, yaml.SequenceNode) else [value]
        for source in sources:
            there = source.start_mark.line + 1
            line = "" if there == key.start_mark.line + 1 else f" (line {there})"
            if not isinstance(source, yaml.MappingNode):
                what = "a list"
                if isinstance(source, yaml.ScalarNode):  # (as written, on one line)
                    what = " ".join(source.value.split())[:60] or "nothing"
                raise ConfigError(f"{at} takes a mapping or a list of mappings, not {what}{line}")
            if id(source) in self.open:
                raise ConfigError(f"{at} of a mapping it is part of{line}")
            self.flatten_mapping(source)
        return sources


def _name(key: yaml.Node) -> object:
    """What tells a mapping's keys apart before they are constructed."""
    return (key.tag, key.value) if isinstance(key, yaml.ScalarNode) else id(key)


def _keys_once(node: yaml.Node, path: str, top: str, seen: set[int]) -> None:
    """Refuse a mapping key written twice anywhere under ``node`` (``path``: its dotted
    path, empty at the top, which messages call ``top``); a merged mapping's keys are
    its own, and a key written beside a merge of the same overrides it (as YAML means
    it). Each node is visited once: aliases share nodes, and a walk of every path
    through them would be as large as the document they expand to."""
    if id(node) in seen:
        return
    seen.add(id(node))
    if isinstance(node, yaml.ScalarNode):
        _plain_scalar(node, top)
    if isinstance(node, yaml.MappingNode):
        lines: dict[str, int] = {}
        for key, value in node.value:
            inner = path
            if not isinstance(key, yaml.ScalarNode):  # (PyYAML: "found unhashable key")
                kind = "a list" if isinstance(key, yaml.SequenceNode) else "a mapping"
                raise ConfigError(
                    f"{top}:{key.start_mark.line + 1}: {path or 'the top'}: a key that is "
                    f"{kind}; keys are field names (strings)"
                )
            if isinstance(key, yaml.ScalarNode):
                _plain_scalar(key, top)
                line = key.start_mark.line + 1
                if key.value in lines:
                    raise ConfigError(
                        f"{path or top}: {key.value} given twice (lines {lines[key.value]} "
                        f"and {line}); YAML would keep the last"
                    )
                lines[key.value] = line
                inner = f"{path}.{key.value}" if path else key.value
            if key.tag == _MERGE and isinstance(value, yaml.SequenceNode):
                for item in value.value:  # (its mappings' keys are this mapping's)
                    _keys_once(item, path, top, seen)
            else:
                _keys_once(value, path if key.tag == _MERGE else inner, top, seen)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _keys_once(item, f"{path}[{i}]", top, seen)


_NUMBER_TAGS = ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")
_OCTAL = re.compile(r"[-+]?0[0-7_]+")  # YAML 1.1's octal integers: 03000 is 1536


def _plain_scalar(node: yaml.ScalarNode, top: str) -> None:
    """Refuse a word YAML 1.1 reads as a boolean (``no``, ``on``: YAML 1.2 and people
    read words; only true and false pass), a number it would read as another (``50:00``
    is base 60: 3000; ``03000`` octal) or Python could not read (an integer of more
    digits than int() converts)."""
    where = f"{top}:{node.start_mark.line + 1}"
    text = node.value
    if node.tag == "tag:yaml.org,2002:bool" and text.lower() not in ("true", "false"):
        raise ConfigError(
            f"{where}: {text} reads as a boolean in YAML 1.1; write true or false, or quote a text"
        )
    if node.tag not in _NUMBER_TAGS:
        return
    if ":" in text:
        raise ConfigError(
            f"{where}: {text} reads as a base 60 number in YAML 1.1; write the number "
            "(or quote a text)"
        )
    digits = sum(c.isdigit() for c in text)
    if node.tag.endswith(":int") and digits > sys.get_int_max_str_digits():
        raise ConfigError(f"{where}: an integer of {digits} digits; no setting has as many")
    if node.tag.endswith(":int") and _OCTAL.fullmatch(text):
        octal = int(text.replace("_", ""), 8)
        raise ConfigError(
            f"{where}: {text} reads as an octal number in YAML 1.1 ({octal}); write it "
            "without the leading 0"
        )


def load(path: str | Path, overrides: dict[str, Any] | None = None) -> ServiceConfig:
    """Read and validate a service configuration.

    Args:
        path: the YAML file; paths in it are relative to it.
        overrides: nested values that take precedence over the file's (the command
            line's), validated with it.

    Raises:
        ConfigError: unreadable file, bad YAML, or any field that is not allowed.
    """
    p = Path(path)
    try:
        raw = _read_yaml(p)
    except OSError as exc:
        raise ConfigError(f"{shown(p)}: cannot read: {exc.strerror}") from exc
    except yaml.YAMLError as exc:  # binary or non-UTF-8 files end here too
        raise ConfigError(f"{shown(p)}: not valid YAML: {' '.join(str(exc).split())}") from exc
    except RecursionError as exc:
        raise ConfigError(f"{shown(p)}: not valid YAML: nested too deeply") from exc
    if raw is None:
        raw = {}
    if overrides:
        raw = _merged(raw, overrides)
    return validate(raw, base=p.resolve().parent, where=shown(p))


def validate(data: Any, base: Path | None = None, where: str = "config") -> ServiceConfig:
    """``data`` (as YAML gives it) as a ServiceConfig; ``base``: the folder relative
    paths are taken from; ``where``: names the whole (the file) in messages.

    Raises:
        ConfigError: every problem, one line each (``.problems``).
    """
    try:
        return ServiceConfig.model_validate(
            data, context={"base": base if base is not None else Path.cwd()}
        )
    except ValidationError as exc:
        raise ConfigError(problems(exc, where)) from None
    except RecursionError:
        raise ConfigError(f"{where}: nested too deeply") from None


def _merged(data: Any, overrides: dict[str, Any]) -> Any:
    if not isinstance(data, dict):
        return data  # refused as it is
    out = dict(data)
    for k, v in overrides.items():
        out[k] = _merged(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def problems(exc: ValidationError, where: str = "config") -> list[str]:
    """pydantic's errors as lines ``field.path: what is wrong; what is allowed``, in the
    order of the fields; the unknown keys of one mapping are one line."""
    lines: list[str | tuple[Any, ...]] = []
    unknown: dict[tuple[Any, ...], list[str]] = defaultdict(list)
    errors = exc.errors(include_url=False)
    for err in errors:
        loc = tuple(err["loc"])
        if err["type"] in ("too_short", "too_long") and any(
            len(e["loc"]) > len(loc) and tuple(e["loc"][: len(loc)]) == loc for e in errors
        ):
            continue  # it counted what was left after its items' own errors
        if err["type"] == "extra_forbidden":
            if loc[:-1] not in unknown:
                lines.append(loc[:-1])  # its place among the others
            unknown[loc[:-1]].append(str(loc[-1]))
        else:
            lines.append(_line(err, loc, where))
    out = []
    for line in lines:
        if isinstance(line, tuple):
            path, node, _ = _walk(line)
            allowed = list(_bare(node).model_fields) if _is_model(_bare(node)) else []
            names = sorted(unknown[line])
            more = f" and {len(names) - UNKNOWN_SHOWN} more" if len(names) > UNKNOWN_SHOWN else ""
            shown = f"[{', '.join(_show(n) for n in names[:UNKNOWN_SHOWN])}{more}]"
            line = f"{path or where}: unknown field(s) {shown}; allowed: {allowed}"
        out.append(line)
    return out


UNKNOWN_SHOWN = 8  # unknown keys a line names (a pasted file has thousands)


def _line(err: ErrorDetails, loc: tuple[Any, ...], where: str) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    value = _show(err.get("input"))
    if kind == "missing" and loc and isinstance(loc[-1], int):
        loc, kind = loc[:-1], "too_short"  # a short fixed-length list: say so of the list
    if kind == "invalid_key":
        loc = loc[:-1]  # (the key is the last part of its location)
    path, node, field = _walk(loc)
    path, bare = path or where, _bare(node)
    if isinstance(bare, type) and issubclass(bare, RootModel):  # a list in the file
        node = bare.model_fields["root"].annotation
        bare = _bare(node)
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        got = repr(ctx["tag"]) if kind == "union_tag_invalid" else "missing"
        return f"{path}.type: {got}; allowed: {[_tag(t) for t in get_args(bare)]}"
    if kind == "float_type" and _numeric_text(err.get("input")):
        # YAML 1.1 reads 1e300 (no dot) as text
        number = f"{float(err['input']):.6e}"
        return f"{path}: {value} is a string, not a number (YAML wants a dot: {number})"
    if kind in _MESSAGES:
        allowed = _interval(node, field) if kind in _NUMBER_TYPES else ""
        return f"{path}: {value}{_MESSAGES[kind]}" + (f"; allowed: {allowed}" if allowed else "")
    if kind in _BOUNDS:
        op, key = _BOUNDS[kind]
        return f"{path}: {value} must be {op} {_number(ctx[key])}"
    if kind in ("too_short", "too_long"):
        return f"{path}: {value} must be a list of {_length(node, field)}"
    if kind == "missing":
        hint = field.description if field is not None else None
        return f"{path}: missing" + (f" ({hint})" if hint else "")
    if kind == "literal_error":
        return f"{path}: {value}; allowed: {list(get_args(bare))}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"{path}: {value}; expected a mapping"
    if kind in ("tuple_type", "list_type"):
        return f"{path}: {value}; expected a list{_items(bare)}"
    if kind == "invalid_key":
        return f"{path}: key {value}; keys are field names (strings)"
    if kind == "value_error":  # a library's ValueError in a validator (a path's NUL)
        return f"{path}: {value}: {ctx['error']}"
    return f"{path}: {err['msg']}"  # our own rules, which say it all


def _numeric_text(x: Any) -> bool:
    """A string that reads as a number."""
    if not isinstance(x, str):
        return False
    try:
        float(x)
    except ValueError:
        return False
    return True


_MESSAGES = {
    "float_type": " is not a finite number",
    "finite_number": " is not a finite number",
    "int_type": " is not an integer",
    "bool_type": "; true/false",
    "string_type": " is not a string",
}
_NUMBER_TYPES = ("float_type", "finite_number", "int_type")
_BOUNDS = {
    "greater_than": (">", "gt"),
    "greater_than_equal": (">=", "ge"),
    "less_than": ("<", "lt"),
    "less_than_equal": ("<=", "le"),
}


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(x)


def _walk(loc: tuple[Any, ...]) -> tuple[str, Any, Any]:
    """The dotted path of an error location (``control.modes.hands_on.force_n``,
    ``emulator.hand[1].end``), the type there (with its metadata) and the field it is
    (or None)."""
    node: Any = ServiceConfig
    field = None
    path = ""
    for key in loc:
        node = _bare(node)
        if isinstance(node, type) and issubclass(node, RootModel):
            node = node.model_fields["root"].annotation
            node = _bare(node)
        field_here = None
        origin, args = get_origin(node), get_args(node)
        if _is_model(node):
            field_here = node.model_fields.get(key) if isinstance(key, str) else None
            node = field_here.annotation if field_here is not None else None
            path += f".{key}"
        elif origin is tuple and isinstance(key, int):
            variable = len(args) == 2 and args[1] is Ellipsis
            node = args[0] if variable else args[min(key, len(args) - 1)]
            path += f"[{key}]"
        elif origin in (Union, types.UnionType):
            node = next((a for a in args if _tag(a) == key), None)  # a tag: not in the file
        elif origin is dict and key == "[key]":
            node = args[0]
        else:
            node = args[1] if origin is dict else None
            path += f"[{key}]" if isinstance(key, int) else f".{_word(key)}"
        field = field_here
    return path.lstrip("."), node, field


def _bare(t: Any) -> Any:
    """``t`` without Annotated metadata and without ``| None``."""
    while True:
        if get_origin(t) is Annotated:
            t = get_args(t)[0]
        elif get_origin(t) in (Union, types.UnionType) and type(None) in get_args(t):
            rest = tuple(a for a in get_args(t) if a is not type(None))
            t = rest[0] if len(rest) == 1 else Union[rest]  # noqa: UP007
        else:
            return t


def _is_model(t: Any) -> TypeGuard[type[BaseModel]]:
    return isinstance(t, type) and issubclass(t, BaseModel) and not issubclass(t, RootModel)


def _tag(model: Any) -> Any:
    """The ``type`` a member of a tagged union answers to."""
    if not _is_model(model) or "type" not in model.model_fields:
        return None
    return get_args(model.model_fields["type"].annotation)[0]


def _metadata(node: Any, field: Any) -> list[Any]:
    """The constraints on the type at ``node`` (of ``field``): the field's, its
    Annotated layers' (inside ``| None`` too) and theirs in turn."""
    bare = _bare(node)
    metadata = list(getattr(field, "metadata", ()))
    while node is not bare:
        if get_origin(node) is Annotated:
            metadata += node.__metadata__
            node = get_args(node)[0]
        else:
            node = next(a for a in get_args(node) if a is not type(None))
    return [*metadata, *(inner for outer in metadata for inner in getattr(outer, "metadata", ()))]


def _length(node: Any, field: Any) -> str:
    """How many numbers the list at ``node`` (of ``field``) holds."""
    bare = _bare(node)
    args = get_args(bare)
    if get_origin(bare) is tuple and args and args[-1] is not Ellipsis:
        return f"{len(args)} numbers"
    lo = hi = None
    for m in _metadata(node, field):
        lo = getattr(m, "min_length", lo)
        hi = getattr(m, "max_length", hi)
    return f"{lo} numbers" if lo == hi else f"{lo} to {hi} numbers"


def _interval(node: Any, field: Any) -> str:
    """The range of the number at ``node`` (of ``field``): ``[100, 4000]``, ``(0, 1]``,
    ``>= 0``; empty if it has none."""
    bound: dict[str, Any] = {}
    for m in _metadata(node, field):
        for key in ("gt", "ge", "lt", "le"):
            if getattr(m, key, None) is not None:
                bound[key] = getattr(m, key)
    lo = ("(", bound["gt"]) if "gt" in bound else ("[", bound["ge"]) if "ge" in bound else None
    hi = (")", bound["lt"]) if "lt" in bound else ("]", bound["le"]) if "le" in bound else None
    if lo and hi:
        return f"{lo[0]}{_number(lo[1])}, {_number(hi[1])}{hi[0]}"
    if lo:
        return f"{'>' if lo[0] == '(' else '>='} {_number(lo[1])}"
    if hi:
        return f"{'<' if hi[0] == ')' else '<='} {_number(hi[1])}"
    return ""


def _items(bare: Any) -> str:
    """What the list at ``bare`` holds, for a message."""
    args = get_args(bare)
    item = _bare(args[0]) if get_origin(bare) is tuple and args else None
    if _is_model(item):
        return " of {" + ", ".join(item.model_fields) + "}"
    if get_origin(item) is tuple:
        return " of lists of numbers"
    return " of numbers" if item in (float, int) else ""
