"""MuJoCo stand-in for the arm: the same MJCF, a compliant phantom, the bridge protocol.

The phantom is the closed form ``geometry.phantom.height`` (the emulator never uses the
controller's mesh code, so contact is independent truth): a MuJoCo height field sampled
from it is added for viewing, and the contact is a penalty force on the probe's spherical
tip computed from the closed form, a spring-damper along the surface normal with the
configured physical k_O (N/m) and d_O (N s/m) and regularized Coulomb friction. (MuJoCo's
own soft contact scales its stiffness by the effective mass and impedance, measured
here at about 4e5 N/m for solref = (-3000, -30): not a physical k_O.) With
``emulator.realism`` (``hw_sim.realism``) the body is moved and deformed away from the
mesh, the tissue is viscoelastic with stick-slip friction, the F/T reading is noisy and
biased and the joints have friction.

The emulator is the clock: each cycle it sends an ArmState, waits for the answer,
applies it and steps the physics. ``lockstep``: it waits until the torque arrives or
``wait_s`` passes (a missed cycle); a state its fault injection dropped has no answer
to wait for, and is a missed cycle at once. ``realtime``: the states leave on an
absolute schedule, one a period, and the physics step runs as soon as the answer is
in, so that the next state is ready at its tick; when no answer has come by the last
moment that still lets the step end before the next tick (the period less twice the
step's running cost), it steps with the torque it holds while the controller
computes, and an answer in the rest of the period still counts as on time and drives
the next step (as a drive applies a command that came after its sample at the next
one). Drive-side
watchdog, as on a real arm: no valid enabled torque for ``t_wd`` of simulated time
released (counted in periods; time braked does not count) -> brakes engage (joints
come to rest and hold) and status reports it; only a Lifecycle reset followed by enable
releases them (``t_wd`` at least one period: ``EmulatorConfig``).
Also the service's loss budget on the answers (``LOSS_BUDGET``): each enabled state whose
answer brings no valid enabled torque adds 2, each one whose does takes 1 off, and at
2 x the cycles ``t_wd`` spans + ``LOSS_BUDGET`` the drives brake on the same watchdog
path (``watchdog_reason`` in the summary says which tripped): more than one cycle in
three without a torque, in runs or not (answers lost on their way back to the arm,
which the service cannot see). A state the fault injection dropped neither adds nor
takes off (t_wd still counts its cycle): the link lost the state, not an answer, and the
service's own budget counts it from the seq. A release clears the budget and t_wd's
count only once the brakes have been engaged for ``t_wd``; one that would trip t_wd at
once (a reset and an enable right after its trip) is refused until then.
Drive-side torque check, as a drive protects itself: an enabled torque frame that steps a
joint from the torque it applies by more than ``tau_rate_max`` over the periods between
the states they answer, or exceeds ``tau_max`` (``drive_limits``, the bridge's), faults
the drive (as a scripted ``drive_fault`` does, code ``TORQUE_FAULT``), the joint and
the values in the summary. Released from the brakes, a drive holds the arm's gravity
until the first command, which may step from it one period's worth for each enabled
state before it (the bridge's reference for its first command too,
``meshimp.run.gravity_torque``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator
from pydantic_core import PydanticCustomError
from scipy.spatial.transform import Rotation

from meshimp.bridge import protocol as P
from meshimp.bridge.service import LIMIT_SLACK, LOSS_BUDGET, WatchdogLimits, sub_quantum
from meshimp.bridge.transport import Transport
from meshimp.geometry import phantom
from meshimp.geometry.errors import shown
from meshimp.hw_sim.faults import EmulatorSection, Injector
from meshimp.hw_sim.realism import Body, Realism, Sensor, Tissue

HFIELD_SAMPLES = (401, 301)  # columns (x), rows (y)
# Brakes, as a holding brake behaves: engaged on a moving arm they slip with their
# friction torque on every joint (MuJoCo's frictionloss) until the joints have nearly
# stopped, then hold (a joint equality constraint at the pose they stopped in). Friction
# alone would not hold: MuJoCo's friction is a soft constraint and creeps under gravity,
# about a centimetre a second at the tip, which pressed a braked probe into the phantom.
# realtime: a physics step of the arm takes tens of microseconds; one that took longer
# than this was this process descheduled, not the step's cost
PREEMPTED_S = 0.001
BRAKE_TORQUE = 100.0  # Nm
BRAKE_HOLD_SPEED = 0.05  # rad/s: slower than this on every joint, the brakes hold
BRAKE_SLIP_MAX = 0.1  # s: they hold after this long at the latest
# the drive's torque check: CiA 402's error class "torque control"
TORQUE_FAULT = 0x8300


class EmulatorConfig(EmulatorSection):
    """The emulator's config section (every default is the section's) with the fields
    it shares with the service, given by the caller: the arm's MJCF, the rate, where
    the phantom lies and the drives' torque limits, the bridge's (``meshimp.sim.
    emulator_config`` takes them from the service's config, the limits from its
    watchdog section: the emulated drives check that what arrives keeps the bridge's
    contract).

    Raises:
        pydantic.ValidationError: a drive watchdog ``t_wd`` shorter than one period
            (it would trip after every cycle, whatever the timing); a rate limit below
            one torque quantum a period (no command could change the torque).
    """

    robot: Path
    rate_hz: float = Field(gt=0.0, description="Hz")
    phantom_position: tuple[float, float, float] = Field(strict=False, description="m")
    # the drives' torque limits: tau_rate_max, and tau_max (none: the MJCF's joint limits)
    drive_limits: WatchdogLimits = WatchdogLimits()

    @model_validator(mode="after")
    def _watchdog_spans_a_period(self) -> EmulatorConfig:
        period = 1.0 / self.rate_hz
        if self.t_wd < period:
            raise PydanticCustomError(
                "t_wd",
                "t_wd: {t_wd} s is shorter than one period at rate_hz {rate} ({period} s): "
                "the drive watchdog would trip after every cycle; allowed >= one period",
                {"t_wd": f"{self.t_wd:g}", "rate": f"{self.rate_hz:g}", "period": f"{period:.3g}"},
            )
        if (why := sub_quantum(self.drive_limits.tau_rate_max, self.rate_hz)) is not None:
            raise PydanticCustomError(
                "tau_rate_max", "drive_limits.tau_rate_max: {why}", {"why": why}
            )
        return self


@dataclass
class GroundTruth:
    t: list[float] = field(default_factory=list)
    contact_force: list[float] = field(default_factory=list)  # N, normal, on the probe tip
    penetration: list[float] = field(default_factory=list)  # m, >= 0
    tip: list[list[float]] = field(default_factory=list)
    braked: list[bool] = field(default_factory=list)
    answered: list[bool] = field(default_factory=list)  # a torque arrived this cycle
    enabled: list[bool] = field(default_factory=list)  # the drives took torque (a miss counts)
    wall: list[float] = field(default_factory=list)  # s, monotonic clock at the state's send


class EmulatorModelError(ValueError):
    """The robot model is not an arm the emulator can run (``robot.model``)."""


def _model_defects(spec: mujoco.MjSpec) -> list[str]:
    """What the emulator takes from the MJCF by name and by count, where it is missing:
    a URDF (MuJoCo reads one) or another arm's MJCF passes the controller's checks
    (pinocchio needs only the joints and the tool frame)."""
    said = []
    hinges = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    if len(spec.joints) != P.N_JOINTS or len(hinges) != P.N_JOINTS:
        said.append(f"{P.N_JOINTS} hinge joints (it has {len(hinges)} of {len(spec.joints)})")
    motors = [a for a in spec.actuators if a.target in {j.name for j in spec.joints}]
    if len(spec.actuators) != P.N_JOINTS or len(motors) != P.N_JOINTS:
        said.append(f"a motor on each joint ({len(motors)} of {len(spec.actuators)} actuators)")
    kinds = {s.name: s.type for s in spec.sensors}
    force, torque = mujoco.mjtSensor.mjSENS_FORCE, mujoco.mjtSensor.mjSENS_TORQUE
    if [s.type for s in spec.sensors[:2]] != [force, torque]:
        said.append(f"a force then a torque sensor first (the F/T; it has {list(kinds) or 'none'})")
    for kind, name in (("site", "tool_tip"), ("body", "probe"), ("geom", "probe_tip")):
        if getattr(spec, kind)(name) is None:
            said.append(f"a {kind} {name!r}")
    tip = spec.geom("probe_tip")
    if tip is not None and tip.type != mujoco.mjtGeom.mjGEOM_SPHERE:
        said.append("'probe_tip' a sphere (the contact is the tip sphere's)")
    return said


def build_model(cfg: EmulatorConfig, body: Body) -> mujoco.MjModel:
    """The arm MJCF with the body's height field added (for viewing), its joint friction
    the realism model's if there is one.

    Raises:
        EmulatorModelError: MuJoCo cannot read the model, or it lacks what the emulator
            runs (``_model_defects``).
    """
    try:
        spec = mujoco.MjSpec.from_file(str(cfg.robot))
    except ValueError as exc:  # MuJoCo's parse error, one line
        raise EmulatorModelError(
            f"{shown(cfg.robot)}: MuJoCo cannot read it: {' '.join(str(exc).split())}"
        ) from None
    if said := _model_defects(spec):
        raise EmulatorModelError(
            f"{shown(cfg.robot)}: the emulator runs an MJCF arm like "
            f"config/robots/miro.xml and needs {'; '.join(said)}"
        )
    a, b = phantom.SEMI_AXES_M
    nx, ny = HFIELD_SAMPLES
    X, Y = np.meshgrid(np.linspace(-a, a, nx), np.linspace(-b, b, ny))
    Z = body.height(X, Y)
    lo, hi = float(Z.min()), float(Z.max())
    hf = spec.add_hfield()
    hf.name, hf.nrow, hf.ncol = "phantom", ny, nx
    hf.size = [a, b, hi - lo, 0.01]
    hf.userdata = ((Z - lo) / (hi - lo)).ravel().tolist()
    g = spec.worldbody.add_geom()
    g.name = "phantom"
    g.type = mujoco.mjtGeom.mjGEOM_HFIELD
    g.hfieldname = "phantom"
    g.pos = (body.origin + body.offset + body.R @ np.array([0.0, 0.0, lo])).tolist()
    g.quat = Rotation.from_matrix(body.R).as_quat(scalar_first=True).tolist()
    g.contype = g.conaffinity = 0  # contact comes from ``Emulator._contact``
    for j in range(P.N_JOINTS):  # the holding brakes, inactive until engaged
        eq = spec.add_equality()
        eq.name, eq.type, eq.objtype = (
            f"brake{j + 1}",
            mujoco.mjtEq.mjEQ_JOINT,
            mujoco.mjtObj.mjOBJ_JOINT,
        )
        eq.name1 = spec.joints[j].name
        eq.active = False
        eq.solref = [0.005, 1.0]  # stiff: a holding brake sags by micrometres, not mm
    model = spec.compile()
    model.opt.timestep = 1.0 / cfg.rate_hz
    joints = cfg.realism.joints if cfg.realism else None
    if joints is not None:
        model.dof_frictionloss[:] = joints.coulomb
        model.dof_damping[:] = joints.viscous
    return model


class Emulator:
    def __init__(self, cfg: EmulatorConfig, transport: Transport) -> None:
        self.cfg, self.link = cfg, transport
        real = cfg.realism
        rng = (real or Realism()).rng
        self.body = Body(real.body if real else None, cfg.phantom_position, rng("body"))
        self.m = build_model(cfg, self.body)
        self.d = mujoco.MjData(self.m)
        self.d.qpos[:] = cfg.q_start
        mujoco.mj_forward(self.m, self.d)
        self.dt = self.m.opt.timestep
        self.seq = 0
        self.enabled = False
        self.braked = True
        self.watchdog = False
        self.watchdog_reason: str | None = None  # the last trip's (kept after a reset)
        self.untorqued = 0  # steps released without a valid enabled torque (t_wd's count)
        # the loss budget on the answers, the service's on the states (bridge/service.py
        # ``_miss``): its cap is a run just short of the one t_wd trips at (the cycles it
        # spans, as missed_cycles is the service's), and LOSS_BUDGET more
        self._wd_cycles = max(int(cfg.t_wd * cfg.rate_hz + 1e-9), 1)
        self.loss_cap = 2 * self._wd_cycles + LOSS_BUDGET
        self.lossy = 0
        self._took = False  # the current state's answer was applied (a valid enabled torque)
        self.tau = np.zeros(P.N_JOINTS)
        self.truth = GroundTruth()
        self.missed = 0
        self.injector = Injector(cfg.faults)
        self._tip = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
        self._probe = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, "probe")
        self._tip_geom = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_GEOM, "probe_tip")
        self._tip_radius = float(self.m.geom_size[self._tip_geom, 0])
        self._contact = (0.0, 0.0)  # normal force (N), penetration (m)
        self.tissue = Tissue(
            cfg.k_object, cfg.d_object, cfg.friction, real.tissue if real else None, self.dt
        )
        self.sensor = Sensor(real.sensor if real else None, rng("sensor"))
        self._answered = False  # the current state's answer has been taken
        self._went_out = False  # the current state was sent (not dropped by the injection)
        self._physics_s = 0.0  # realtime: the physics step's wall-clock cost, a decaying max
        self._cycle = (0.0, False)  # wall clock at the state's send, drives enabled
        self._friction = self.m.dof_frictionloss.copy()
        self._braking = 0.0  # s since the brakes engaged, while they slip
        self._braked_steps = 0  # steps with the brakes engaged, since they last were
        self._heartbeat_every = max(round(cfg.rate_hz / 100), 1)
        self._tick = -math.inf  # realtime: wall-clock time of the current cycle's state
        self.resyncs = -1  # realtime: times the schedule was lost (the first start counts)
        self._heartbeats = 0
        limits = cfg.drive_limits
        self._tau_max = np.array(limits.tau_max or self.m.jnt_actfrcrange[:, 1], dtype=np.float64)
        self._tau_step = np.array(limits.tau_rate_max) * self.dt
        self._holding = False  # released, no command taken yet: self.tau is the gravity
        # the state self.tau answered (its count, not mod 256); held: the last braked one
        self._applied_at = 0
        self._gravity = mujoco.MjData(self.m)  # scratch: the gravity at rest at a pose
        self.estop = False  # the emergency stop is pressed
        self.drive_fault = 0  # the faulted drive's fault code (0: none), latched to a reset
        self.drive_fault_reason: str | None = None  # the last one's (kept after a reset)
        self._events_done: set[int] = set()

    def status(self) -> int:
        s = P.STATUS_FT_VALID
        if self.enabled and not self.braked:
            s |= P.STATUS_ENABLED
        if self.braked:
            s |= P.STATUS_BRAKED
        if self.watchdog:
            s |= P.STATUS_WATCHDOG
        if self.estop:
            s |= P.STATUS_ESTOP
        if self.drive_fault:
            s |= P.STATUS_DRIVE_FAULT
        return s

    def _events(self) -> None:
        """The scripted e-stops and drive faults at this simulated time: the drives drop
        out and the brakes engage, as a safety circuit does, whatever the torque."""
        t = float(self.d.time)
        estop = False
        for i, ev in enumerate(self.cfg.events):
            if ev.kind == "estop":
                estop |= ev.at <= t < (math.inf if ev.until is None else ev.until)
            elif t >= ev.at and i not in self._events_done:  # once: a reset clears it
                self._events_done.add(i)
                self._fault(ev.code, f"joint {ev.joint}: scripted at {ev.at:g} s")
        if estop and not self.estop:
            self.enabled, self.braked = False, True
        self.estop = estop

    def _fault(self, code: int, reason: str) -> None:
        """A drive faults: the drives drop out and the brakes engage, latched to a
        reset."""
        self.drive_fault, self.drive_fault_reason = code, reason
        self.enabled, self.braked = False, True

    def _check(self, tau: NDArray[np.float64]) -> bool:
        """The drives' own check of a torque to apply: within ``tau_max`` and a step
        from the torque applied of at most ``tau_rate_max`` over the periods between the
        states they answer (a controller that steps each answer within a period's
        worth may step further across an answer the drives did not take: late, or to a
        lost state); else a drive fault. The first from the hold: as though the hold
        were the answer to the last state sent braked (the controller's first command
        answers an enabled state, and steps from the gravity at its pose)."""
        over = np.flatnonzero(~(np.abs(tau) <= self._tau_max + LIMIT_SLACK))  # NaN: over
        steps = np.abs(tau - self.tau)
        cycles = max(self.seq - 1 - self._applied_at, 1)
        fast = np.flatnonzero(~(steps <= cycles * self._tau_step + LIMIT_SLACK))
        if over.size:
            j = int(over[0])
            why = f"torque {tau[j]:.6g} Nm beyond its limit {self._tau_max[j]:g} Nm"
        elif fast.size:
            j = int(fast[0])
            since = "the hold torque (gravity)" if self._holding else "the torque applied"
            why = (
                f"torque {tau[j]:.6g} Nm steps {steps[j]:.6g} Nm from {since} "
                f"{self.tau[j]:.6g} Nm, beyond {self._tau_step[j]:.6g} Nm a cycle "
                f"({self.cfg.drive_limits.tau_rate_max[j]:g} Nm/s) over {cycles}"
            )
        else:
            return True
        self._fault(TORQUE_FAULT, f"joint {j + 1}: {why}")
        return False

    def _hold(self) -> None:
        """Released and no command taken yet: the drives hold the gravity at this pose
        (at rest: the bridge's reference, ``meshimp.run.gravity_torque``)."""
        g = self._gravity
        g.qpos[:] = self.d.qpos
        mujoco.mj_forward(self.m, g)
        self.tau = g.qfrc_bias.copy()

    def _wrench(self) -> NDArray[np.float64]:
        f = self.d.sensordata[0:3]
        t = self.d.sensordata[3:6]
        lim = np.array([40.9] * 3 + [5.1] * 3)  # the protocol's wrench range
        w = self.sensor.read(np.concatenate([f, t]))
        return np.asarray(np.clip(w, -lim, lim), dtype=np.float64)

    def _send_state(self) -> None:
        """The state out, as the fault injection has it (``_went_out``: any copy of it;
        an attribute, not a return value, for subclasses that wrap this)."""
        st = P.ArmState(
            self.seq % 256,
            self.status(),
            self.d.qpos.copy(),
            self.d.qvel.copy(),
            self.d.qfrc_actuator.copy(),
            self._wrench(),
        )
        delay, copies = self.injector.outgoing(P.encode_state(st))
        if delay:
            time.sleep(delay)
        for payload in copies:
            self.link.send(P.STATE_ID, payload)
        self.seq += 1
        self._went_out = bool(copies)

    def _handle(self, fid: int, data: bytes) -> bool:
        """Process one frame; True if it was the torque answer to the current state."""
        try:
            msg = P.decode(fid, data)
        except P.ProtocolError:
            return False
        if fid == P.LIFECYCLE_ID:
            command = msg[0]
            # (an enable while enabled changes nothing: it is no torque, and restarting
            # t_wd with it let a peer that repeats it hold the last torque for ever)
            if command == P.CMD_ENABLE and not (
                self.enabled or self.watchdog or self.estop or self.drive_fault
            ):
                # the budget and t_wd start afresh only once the brakes held for t_wd
                # (or were not engaged): a disable and an enable between
                # two states, no braked step, cleared them, and a peer doing that every
                # few states was never braked. A release that would trip t_wd at once
                # (a reset and an enable right after its trip) is refused until then
                held = not self.braked or self._braked_steps >= self._wd_cycles
                if not held and self.untorqued >= self._wd_cycles:
                    return False
                if held:
                    self.lossy, self.untorqued = 0, 0
                if self.braked:
                    self._holding, self._applied_at = True, self.seq - 1
                    self._hold()
                self.enabled, self.braked = True, False
            elif command == P.CMD_RESET:
                self.watchdog = False
                self.drive_fault = 0
            elif command in (P.CMD_DISABLE, P.CMD_BRAKE):
                self.enabled, self.braked = False, True
            return False
        if fid == P.TORQUE_ID:
            cmd: P.TorqueFrame = msg  # type: ignore[assignment]
            if cmd.seq != (self.seq - 1) % 256 or self._answered:
                return False  # an answer to an older state, or a copy of the one taken
            self._answered = True
            if (
                cmd.flags & P.FLAG_ENABLE
                and self.enabled
                and not self.braked
                and self._check(cmd.tau)
            ):
                self.tau, self._holding, self._applied_at = cmd.tau, False, self.seq - 1
                self.untorqued = 0
                self._took = True
            return True
        return False

    def step(self) -> None:
        """One cycle: state out, torque in (per the timing mode), physics step."""
        realtime = self.cfg.timing == "realtime"
        if realtime:
            # ticks on an absolute schedule. Behind by a period or more (this process
            # was not scheduled: the emulator's hiccup, not the arm's), start the
            # schedule again from now and count it, rather than catch up with a burst
            # of states nobody could answer in time
            self._tick += self.dt
            if time.monotonic() - self._tick >= self.dt:
                self._tick = time.monotonic()
                self.resyncs += 1
        self._events()
        if self._holding and self.enabled and not self.braked:
            self._hold()  # at the pose of the state the first command answers
        sent = time.monotonic()
        self._answered = self._took = False
        budgeted = self.enabled and not self.braked  # the state goes out enabled
        self._send_state()
        if self.seq % self._heartbeat_every == 0:  # 100 Hz, also while not enabled
            self._heartbeats = (self._heartbeats + 1) % 256
            beat = P.encode_small(P.HEARTBEAT_ID, self.status(), self.drive_fault, self._heartbeats)
            self.link.send(P.HEARTBEAT_ID, beat)
        next_tick = self._tick + self.dt  # realtime
        if realtime:  # the last moment the physics step can start and end before the tick
            self._receive(next_tick - 2.0 * self._physics_s, to_answer=True)
        else:
            # lockstep stands in for an arm that runs at the controller's pace: a state
            # lost on the way costs a real arm its period, nothing the controller
            # computes, and waiting for its answer made the link's loss a silent arm to
            # the service's watchdog (what is queued is still taken)
            self._receive(sent + (self.cfg.wait_s if self._went_out else 0.0), to_answer=True)
        enabled = self.enabled
        began = time.monotonic()
        # counted in steps released (time braked is no time without torque; a float sum
        # of periods tripped one step early at some rates)
        if self.enabled and not self.braked:
            self.untorqued += 1
            if self.untorqued > self._wd_cycles:
                self._trip(
                    f"t_wd: no valid enabled torque for {self.untorqued * self.dt * 1e3:.3g} "
                    f"ms of arm time (t_wd {self.cfg.t_wd * 1e3:g} ms)"
                )
        self._brakes()
        self._apply_contact()
        mujoco.mj_step(self.m, self.d)
        if realtime:
            # an answer after the step began is still on time and drives the next step,
            # as a drive takes a torque that came after its sample at the next one
            # the estimate follows a rise at once and a fall slowly (over ~100 steps): a
            # step that ends after the tick costs the schedule, one that starts early
            # only delays an answer by a step; a preemption is no cost of the step
            cost = time.monotonic() - began
            self._physics_s = max(cost if cost < PREEMPTED_S else 0.0, 0.99 * self._physics_s)
            self._receive(next_tick, to_answer=False)
            if (left := next_tick - time.monotonic()) > 0.0:  # sleep(0) would yield the CPU
                time.sleep(left)
        if not self._answered and enabled:
            self.missed += 1  # a deadline miss only counts while the drives take torque
        if budgeted and self._went_out and self.enabled and not self.braked:
            self._budget()
        self._cycle = (sent, enabled)
        self._record()

    def _trip(self, why: str) -> None:
        """The drive watchdog: brakes, status bit 4, latched to a reset then enable."""
        self.braked, self.watchdog, self.enabled = True, True, False
        self.watchdog_reason = why

    def _budget(self) -> None:
        """The loss budget's count for the state that went out enabled this cycle, once
        its answer had all the time it has (realtime: to the next tick)."""
        if self._took:
            self.lossy = max(self.lossy - 1, 0)
            return
        self.lossy = min(self.lossy + 2, self.loss_cap)
        if self.lossy >= self.loss_cap:
            self._trip(
                f"loss budget: more than one cycle in three without a valid enabled torque "
                f"(cap {self.loss_cap}: 2 x the {self._wd_cycles} cycles of t_wd + "
                f"{LOSS_BUDGET})"
            )

    def _receive(self, deadline: float, to_answer: bool) -> None:
        """Take the frames that come before ``deadline`` (monotonic clock); with
        ``to_answer``, stop at the answer to the current state."""
        while not (to_answer and self._answered):
            frame = self.link.recv(max(deadline - time.monotonic(), 0.0))
            if frame is None:
                return
            self._handle(*frame)

    def _brakes(self) -> None:
        if not self.braked:
            self._braking, self._braked_steps = 0.0, 0
            self.d.eq_active[:] = 0
            self.d.ctrl[:] = self.tau
            self.m.dof_frictionloss[:] = self._friction
            return
        self.d.ctrl[:] = 0.0
        self._braked_steps += 1
        if self.d.eq_active[0]:
            return  # holding
        self.m.dof_frictionloss[:] = BRAKE_TORQUE  # slipping
        self._braking += self.dt
        if np.abs(self.d.qvel).max() < BRAKE_HOLD_SPEED or self._braking >= BRAKE_SLIP_MAX:
            self.m.eq_data[:, 0] = self.d.qpos - self.m.qpos0  # MuJoCo: relative to qpos0
            self.d.eq_active[:] = 1

    def _apply_contact(self) -> None:
        """Penalty contact of the tip sphere with the body, plus the scripted external
        force, as a wrench on the probe body."""
        c = self.d.geom_xpos[self._tip_geom]
        dz = self.cfg.phantom_motion.offset(float(self.d.time))
        depth, n = self.body.contact(c, self._tip_radius, dz)
        v = np.zeros(6)
        if depth > 0.0:
            mujoco.mj_objectVelocity(self.m, self.d, mujoco.mjtObj.mjOBJ_GEOM, self._tip_geom, v, 0)
        fn, contact = self.tissue.force(depth, n, v[3:])
        force = self.cfg.hand.force(float(self.d.time)) + contact
        self._contact = (fn, max(depth, 0.0))
        arm = c - self.d.xipos[self._probe]
        self.d.xfrc_applied[self._probe, :3] = force
        self.d.xfrc_applied[self._probe, 3:] = np.cross(arm, force)

    def _record(self) -> None:
        force, depth = self._contact
        tr = self.truth
        tr.t.append(float(self.d.time))
        tr.contact_force.append(force)
        tr.penetration.append(depth)
        tr.tip.append(self.d.site_xpos[self._tip].tolist())
        tr.braked.append(self.braked)
        tr.answered.append(self._answered)
        tr.wall.append(self._cycle[0])
        tr.enabled.append(self._cycle[1])

    def summary(self) -> dict[str, Any]:
        realism = None
        if self.cfg.realism is not None:  # what the seed drew
            realism = {
                "offset_m": self.body.offset.tolist(),
                "rotation_rad": self.body.rotvec.tolist(),
                "wrench_bias": self.sensor.bias.tolist(),
            }
        return {
            "cycles": self.seq,
            "missed": self.missed,
            "resyncs": max(self.resyncs, 0),
            "braked": self.braked,
            "watchdog": self.watchdog,
            "watchdog_reason": self.watchdog_reason,
            "estop": self.estop,
            "drive_fault": self.drive_fault,
            "drive_fault_reason": self.drive_fault_reason,
            "link": vars(self.link.counters),
            "injected": vars(self.injector.counts),
            "realism": realism,
        }
