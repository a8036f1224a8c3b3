"""The cyclic service loop: lifecycle, watchdogs, the controller as a pure callback.

Lifecycle (ros2_control style): UNCONFIGURED -> INACTIVE (states read, zero torque)
-> ACTIVE (controller torque, only after an explicit ``enable``) -> FAULT (latched until
``reset``) -> FINALIZED. The arm is the clock: each valid ArmState triggers exactly one
controller update and one TorqueCommand. Watchdogs (each with a limit, a counter and a
log line): missed state frames (missing, undecodable, or time since the last valid state,
whatever else arrives, wherever the loop spent it), compute overruns (an answer
SEQ_AMBIGUOUS periods after its state FAULTs at once), duplicate and out-of-order
sequence numbers, implausible states (``StateLimits``: q outside the robot model's
ranges, jumping faster than the joints move, absurd dq or measured torque: refused like
an undecodable frame), the arm's heartbeat (missing, or reporting a fault), monitors
(``Monitor``), controller faults (NaN included), and the bridge's own torque clamp and
torque-rate check. Its clock (``_now``) runs through a host suspend. On FAULT
the loop sends a Lifecycle brake request and from then on answers states with zero
torque and the enable flag clear: never a controller torque until ``reset``.
"""

from __future__ import annotations

import enum
import gc
import logging
import math
import queue
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, NamedTuple, Protocol

import numba
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from meshimp.bridge import protocol as P
from meshimp.bridge.telemetry import TelemetryRing
from meshimp.bridge.transport import Transport
from meshimp.control.controller import JointState, TorqueCommand

log = logging.getLogger("meshimp.bridge")

_F8 = numba.float64[::1]
Arr = NDArray[np.float64]  # (7,): one value a joint
# Nm: how far past a limit the second line lets a value be, the float rounding of the
# limit itself (a controller's limiter clamping to prev + step lands within it), far
# below a quantum
LIMIT_SLACK = 1e-9


def sub_quantum(tau_rate_max: Sequence[float], rate_hz: float) -> str | None:
    """Why a torque-rate limit lets no torque on the wire change at ``rate_hz``, or None:
    below one torque quantum a cycle on some joint. The one test by which the bridge
    (``ServiceLoop``), the config check and the emulated drives refuse a limit."""
    quanta = [r / rate_hz + LIMIT_SLACK for r in tau_rate_max]
    short = [i for i, x in enumerate(quanta) if x < P.TAU_QUANTUM]
    if not short:
        return None
    return (
        f"{list(tau_rate_max)} is below one torque quantum ({P.TAU_QUANTUM:g} Nm) a cycle at "
        f"{rate_hz:g} Hz at joint index(es) {short}: the torque on the wire could never "
        f"change; allowed: >= {P.TAU_QUANTUM * rate_hz:g} Nm/s on every joint"
    )


# compiled at import (explicit signature): as numpy calls the check cost more than the
# compare it does, the more so with cold caches (docs/benchmarks-log.md, 2026-12-15,
# "Bridge: first series")
@numba.njit(numba.int64(_F8, _F8, _F8, _F8, _F8), cache=True)
def _second_line(  # pragma: no cover - compiled
    tau: Arr, prev: Arr, step: Arr, tau_max: Arr, sent: Arr
) -> int:
    """The bridge's second line, on what goes on the wire. The request, ``tau`` clamped
    to +-``tau_max``, may step at most ``step`` from ``prev`` (the last request, or the
    hold torque); it goes on the wire as the multiple of the torque quantum nearest it
    within ``step`` of ``sent`` (the last command sent, or the hold torque) and within
    ``tau_max``, the one rounding of a command (the encoder's is then exact). Returns
    -1 - i if joint i's request steps too far (or is not a number, or no multiple lies
    within both limits), else how many joints were clamped; ``prev`` and ``sent`` become
    this command's (only partly after a failure: the caller FAULTs, and the next
    command steps from the hold torque)."""
    clamped = 0
    for i in range(tau.shape[0]):
        t = tau[i]
        if t > tau_max[i]:
            t, clamped = tau_max[i], clamped + 1
        elif t < -tau_max[i]:
            t, clamped = -tau_max[i], clamped + 1
        # the grid's range within both limits, in quanta
        lo = np.ceil((max(sent[i] - step[i], -tau_max[i]) - LIMIT_SLACK) / P.TAU_QUANTUM)
        hi = np.floor((min(sent[i] + step[i], tau_max[i]) + LIMIT_SLACK) / P.TAU_QUANTUM)
        if not (abs(t - prev[i]) <= step[i] + LIMIT_SLACK and lo <= hi):
            return -1 - i
        prev[i] = t
        sent[i] = min(max(np.rint(t / P.TAU_QUANTUM), lo), hi) * P.TAU_QUANTUM
    return clamped


# The state plausibility check (``StateLimits``), its one place for tolerances. A state
# beyond them is no state of the arm the model describes (an encoder glitch, a bit flip
# the CRC misses, joints in the wrong order, another arm's state), or the arm is out of
# control: either way no torque is computed from it (docs/protocol.md, "State
# plausibility").
# rad past the model's range: homing offsets and the gap from software limits to the
# stops (a degree or two), and the emulator's soft limits (MuJoCo), which let a joint
# pressed at full torque 0.026 rad past and one coasting in at twice its velocity limit
# 0.043 rad
Q_MARGIN = 0.05
# the arm at twice its rated joint speed is out of control or the value is false: its
# drives limit the speed, the controller's motion stays well below it
DQ_FACTOR = 2.0
# q may step from the last accepted state by DQ_FACTOR x the velocity limit x the arm
# time between them, the seq gap's periods (the arm's clock, in real time or in
# lockstep; the service's wall-clock also counts its own stalls, in which a lockstep arm
# waited unmoved: a 40 ms stall let a 0.15 rad glitch pass), plus STEP_SLACK rad:
# position noise (an elastic joint's link-side encoder rings by milliradians; the
# tests' arms add 1 mrad of white noise, whose steps reach 7 mrad in a few thousand; the
# wire's quantum is 0.48 urad), far below a glitch (tenths of a radian and more)
STEP_SLACK = 0.01
# and from an older accepted state, up to ANCHOR_S of arm time back (the anchor, taken
# afresh once that old), by the same rate over that time, plus STEP_SLACK once: the slack
# is noise's, and steps each within it add up to a motion no joint makes (an encoder
# running away by up to the slack a period, 30 rad/s at 3 kHz, each step legal: the
# controller followed a false q and moved the probe; red team helper-85). Over ANCHOR_S
# a false motion faster than DQ_FACTOR x the limit + STEP_SLACK / ANCHOR_S is refused
ANCHOR_S = 0.02
# |measured torque| above twice the effort limit: beyond what the drives can apply,
# an impact that would break the arm or a sensor fault (the wire carries +-327 Nm)
TAU_FACTOR = 2.0
_KINDS = ("q", "step", "dq", "tau", "drift")  # _implausible's codes


class StateLimits(NamedTuple):
    """What a state of the arm can be: the robot model's joint ranges, velocity and effort
    limits, each (7,); ``names`` the joints' (for messages). ``ServiceLoop`` refuses a
    state beyond them by the margins above."""

    q_min: NDArray[np.float64]  # (7,) rad
    q_max: NDArray[np.float64]  # (7,) rad
    dq_max: NDArray[np.float64]  # (7,) rad/s
    tau_max: NDArray[np.float64]  # (7,) Nm
    names: tuple[str, ...]

    @classmethod
    def of(cls, robot: Any) -> StateLimits:
        """The limits of ``robot`` (a ``control.robot.RobotModel``: ``q_min``, ``q_max``,
        ``dq_max``, ``tau_max``, ``joint_names``)."""
        return cls(
            np.array(robot.q_min, dtype=np.float64),
            np.array(robot.q_max, dtype=np.float64),
            np.array(robot.dq_max, dtype=np.float64),
            np.array(robot.tau_max, dtype=np.float64),
            tuple(robot.joint_names),
        )


# the rows of ``_bounds``' array, each (7,)
_Q_LO, _Q_HI, _STEP_RATE, _DQ_LIM, _TAU_LIM, _Q_REF, _Q_ANCHOR = range(7)


def _bounds(lim: StateLimits) -> NDArray[np.float64]:
    """The check's bounds from ``lim``, (7, 7): rows q's range with the margin (_Q_LO,
    _Q_HI, rad), the step rate (rad/s), the |dq| and |tau| bounds, the reference q
    (_Q_REF, the last accepted state's; zero until one) and the anchor (_Q_ANCHOR, an
    older accepted state's, ``ANCHOR_S``). One array: each array argument
    costs the compiled call's dispatch a few hundred ns.

    A range may be infinite (a continuous joint, a hinge without one in the model:
    pinocchio reads -inf..inf): the comparisons then refuse nothing of that joint's q.

    Raises:
        ValueError: a field that is not 7 values (finite ones for dq_max, tau_max; no
            NaN in the range), a range empty, a velocity or effort limit not positive.
    """
    fields = dict(zip(("q_min", "q_max", "dq_max", "tau_max"), lim[:4], strict=True))
    for name, a in fields.items():
        ok = np.isfinite(a) if name in ("dq_max", "tau_max") else ~np.isnan(a)
        if np.shape(a) != (P.N_JOINTS,) or not np.all(ok):
            kind = "finite values" if name in ("dq_max", "tau_max") else "values, none NaN"
            raise ValueError(f"state_limits.{name} must be {P.N_JOINTS} {kind}, got {a}")
    if len(lim.names) != P.N_JOINTS:
        raise ValueError(f"state_limits.names must be {P.N_JOINTS} names, got {lim.names}")
    if not np.all(lim.q_min < lim.q_max):
        raise ValueError(f"state_limits: an empty range: q_min {lim.q_min} q_max {lim.q_max}")
    if not (np.all(lim.dq_max > 0) and np.all(lim.tau_max > 0)):
        raise ValueError(f"state_limits: dq_max {lim.dq_max}, tau_max {lim.tau_max} must be > 0")
    out = np.zeros((7, P.N_JOINTS))
    out[_Q_LO], out[_Q_HI] = lim.q_min - Q_MARGIN, lim.q_max + Q_MARGIN
    out[_STEP_RATE] = out[_DQ_LIM] = DQ_FACTOR * lim.dq_max
    out[_TAU_LIM] = TAU_FACTOR * lim.tau_max
    return out


@numba.njit(
    numba.int64(_F8, _F8, _F8, numba.float64[:, ::1], numba.float64, numba.float64), cache=True
)
def _implausible(  # pragma: no cover - compiled
    q: Arr, dq: Arr, tau: Arr, bounds: NDArray[np.float64], dt: float, since: float
) -> int:
    """-1 if the state is plausible, and its q becomes the reference (``bounds``' row
    _Q_REF); else ``kind * 7 + i`` (``_KINDS``): joint i's q outside its range (kind 0),
    more than ``step_rate * dt + STEP_SLACK`` from the reference (1; not checked for
    ``dt`` < 0: none), |dq| (2) or |tau| (3) beyond its bound, or more than
    ``step_rate * since + STEP_SLACK`` from the anchor ``since`` s before (4; with the
    step). Written so that a NaN fails every test (the wire's fixed point carries
    none)."""
    n: int = q.shape[0]
    for i in range(n):
        if not (bounds[_Q_LO, i] <= q[i] <= bounds[_Q_HI, i]):
            return i
    if dt >= 0.0:
        for i in range(n):
            if not (abs(q[i] - bounds[_Q_REF, i]) <= bounds[_STEP_RATE, i] * dt + STEP_SLACK):
                return n + i
        for i in range(n):
            far = abs(q[i] - bounds[_Q_ANCHOR, i])
            if not (far <= bounds[_STEP_RATE, i] * since + STEP_SLACK):
                return 4 * n + i
    for i in range(n):
        if not (abs(dq[i]) <= bounds[_DQ_LIM, i]):
            return 2 * n + i
    for i in range(n):
        if not (abs(tau[i]) <= bounds[_TAU_LIM, i]):
            return 3 * n + i
    for i in range(n):
        bounds[_Q_REF, i] = q[i]
    return -1


STOP_SLICE = 0.05  # s: run_cycle returns at least this often, so a stop flag takes effect
# s of arm time or of wall-clock between two Lifecycle frames (docs/protocol.md: <= 100 Hz)
LIFECYCLE_INTERVAL = 0.01
SEQ_AMBIGUOUS = 128  # missed cycles after which an 8-bit seq cannot say how many were lost
# the loss budget's room beyond a run just short of missed_cycles: about a hundred
# cycles of loss above one in three before the FAULT (libfranka reports its link's
# success over the last 100 commands), while random loss well below it (a 5% link's
# runs of two or three) never adds up to it
LOSS_BUDGET = 100
# the rate check (check_rate): arm time over wall-clock between accepted states, summed
# until the wall-clock reaches RATE_WINDOW_S (and 10 x the watchdog's silence at least);
# beyond RATE_FACTOR the arm is faster than rate_hz, below 1 / RATE_FACTOR slower. Left
# out of both sums: an interval longer than the watchdog's silence (silence_periods), by
# the wall-clock or by the seq, which FAULTs while ACTIVE anyway (a stall, a run of lost
# states), the one after it (its catch-up: the state read first after a stall may have
# waited in a full receive buffer), and one whose seq gap is not known (the first, after
# a pause of the loop's, SEQ_AMBIGUOUS misses or periods). A state read late by less than the
# silence at a window's edge moves the reading by a tenth at most
RATE_WINDOW_S = 0.5
RATE_FACTOR = 1.25
WARN_EVERY_S = 1.0  # s between two warnings of dropped (or of refused) states, at least
LIBFRANKA_RATE = 1000.0  # Nm/s: libfranka's kMaxTorqueRate, our default and ceiling


def _raised(exc: Exception) -> str:
    return f"raised {type(exc).__name__}: {exc}"


def _now() -> float:
    """The loop's clock, s: CLOCK_BOOTTIME, which runs on through a host suspend, where
    CLOCK_MONOTONIC (time.monotonic's and time.perf_counter's) stops: on it a resumed
    loop would take the states queued before the suspend as fresh. Every deadline of the
    loop (the state watchdog's, the enable handshake's) and the update's time (the
    overrun budget: a suspend within an update makes its answer that late too) read it;
    on Linux both clocks count the same clock source, so nothing is lost in resolution."""
    return time.clock_gettime(time.CLOCK_BOOTTIME)


class WatchdogLimits(BaseModel):
    """Limits of the bridge's watchdogs (the ``watchdog`` section of the service config).

    missed_cycles: consecutive cycles without a valid state -> FAULT (default 3: 1 ms at
        3 kHz; libfranka tolerates 20 misses at 1 kHz, UR 20 ms; we stop sooner because
        the probe may be in contact with a patient, docs/protocol.md). At most 100.
        Also in the loss budget's cap (2 x missed_cycles + LOSS_BUDGET): more than one
        cycle in three without a valid state, in runs or not, -> FAULT.
    wait_factor: the window of a state, in periods: the next state is due a period
        after the last valid one (whatever else arrives), and each window that passes
        without it counts a miss (a state late by less is answered, not missed). A
        streaming arm's silence goes unFAULTed for ``silence_periods``; past
        SEQ_AMBIGUOUS the 8-bit seq wraps unseen (256 states lost read as a duplicate),
        so the service config allows more only for the lockstep emulator on a bus only
        it can be on, which sends its next state only on an answer or its own wait
        (``meshimp.schema``; docs/protocol.md says what undecodable frames add).
    duplicate_cycles, out_of_order_cycles: consecutive duplicate / out-of-order states
        (no new state between them) -> FAULT.
    heartbeat_timeout: s of arm time without a fresh heartbeat -> FAULT while ACTIVE
        (CiA 301 consumer style: monitoring starts at the first heartbeat).
    overrun_budget: seconds an update may take (default: a third of the period).
    overrun_consecutive: consecutive overruns -> FAULT.
    enable_timeout: seconds of arm time, from the enable command (the first state after
        ``enable``, or after the rate check's first verdict), for the arm to report its
        drives enabled (the enable command is repeated at 100 Hz
        meanwhile), and of wall-clock (at least the state watchdog's missed_cycles *
        wait_factor periods) between two states meanwhile -> FAULT; and seconds of
        wall-clock, from ``enable``, for that first state: none by then and the request
        expires (nothing was sent: no FAULT).
    tau_max: (7,) Nm, the bridge's absolute clamp; none: the robot model's limits (the
        application fills them in), or the protocol's range without a model.
    tau_rate_max: (7,) Nm/s, a second line behind the controller's own limiter, set on
        its own: not tighter than the controller's (the service config refuses that);
        above libfranka's 1000 Nm/s only with ``tau_rate_reason``.

    Raises:
        pydantic.ValidationError: a value out of range (a ValueError).
    """

    # validated once, at construction; the loop reads plain attributes
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)

    missed_cycles: int = Field(
        default=3, ge=1, le=100, description="consecutive cycles without a state"
    )
    wait_factor: float = Field(
        default=1.0, ge=1.0, le=10_000.0, description="wait for a state (periods)"
    )
    duplicate_cycles: int = Field(default=3, ge=1, le=100, description="consecutive duplicates")
    out_of_order_cycles: int = Field(
        default=3, ge=1, le=100, description="consecutive out-of-order states"
    )
    heartbeat_timeout: float = Field(
        default=0.05, ge=0.02, le=1.0, description="s of arm time without a heartbeat"
    )
    overrun_budget: float | None = Field(
        default=None, gt=0, le=1.0, description="s an update may take; none: a third of the period"
    )
    overrun_consecutive: int = Field(default=3, ge=1, le=1000, description="consecutive overruns")
    enable_timeout: float = Field(
        default=1.0, ge=0.01, le=10.0, description="s for the drives to enable"
    )
    tau_max: tuple[Annotated[float, Field(gt=0, le=327.0)], ...] | None = Field(
        default=None,
        min_length=P.N_JOINTS,
        max_length=P.N_JOINTS,
        strict=False,
        description="Nm per joint, the bridge's absolute clamp; none: the robot model's",
    )
    tau_rate_reason: str | None = Field(
        default=None, min_length=1, description="why tau_rate_max exceeds 1000 Nm/s"
    )
    tau_rate_max: tuple[Annotated[float, Field(gt=0, le=100_000.0)], ...] = Field(
        default=(LIBFRANKA_RATE,) * P.N_JOINTS,
        min_length=P.N_JOINTS,
        max_length=P.N_JOINTS,
        strict=False,  # a list in the file; each value stays strict
        description="Nm/s per joint, the bridge's own torque-rate check",
    )

    @property
    def silence_periods(self) -> float:
        """Periods from the last valid state to the FAULT of a silent arm: the next
        state is due one period after it, then ``missed_cycles`` windows run out."""
        return 1.0 + self.missed_cycles * self.wait_factor

    @field_validator("tau_rate_max")
    @classmethod
    def _looser_than_libfranka_says_why(
        cls, rate: tuple[float, ...], info: ValidationInfo
    ) -> tuple[float, ...]:
        if max(rate) > LIBFRANKA_RATE and info.data.get("tau_rate_reason") is None:
            raise PydanticCustomError(
                "tau_rate_reason",
                "{value} exceeds libfranka's 1000 Nm/s; allowed: <= 1000 on every joint, "
                "or say why in watchdog.tau_rate_reason",
                {"value": str(list(rate))},
            )
        return rate


class Lifecycle(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    FINALIZED = "finalized"


class ControlCallback(Protocol):
    def update(self, state: JointState, t: float) -> TorqueCommand: ...

    def restart(self) -> None:
        """Forget anchors and limiter state: the next update starts afresh."""


class Monitor(Protocol):
    """A safety monitor the loop consults every ACTIVE cycle (force reflex, collision
    monitor): ``check`` gets the cycle's valid state before the controller's update;
    a reason (not None) FAULTs the service with ``f"{name}: {reason}"``."""

    name: str

    def check(self, state: JointState, t: float) -> str | None: ...


@dataclass
class Status:
    state: str = Lifecycle.UNCONFIGURED.value
    cycles: int = 0
    missed: int = 0  # cycles without a valid state (seq gaps and timeouts)
    timeouts: int = 0  # waits of wait_factor periods that ended without a state
    late: int = 0  # of the misses, waits that ran out before a state that then came
    overruns: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    stale: int = 0
    bad_frames: int = 0  # state frames refused: undecodable, reserved bits, implausible
    implausible: int = 0  # of them, states beyond the robot model's limits (StateLimits)
    heartbeats: int = 0  # fresh heartbeats consumed
    bad_heartbeats: int = 0  # undecodable heartbeat frames
    foreign_frames: int = 0  # frames of the controller's own ids from the arm's side
    clamped: int = 0  # commands the bridge's absolute clamp cut
    telemetry_drops: int = 0
    faults: int = 0
    # the last FAULT's reason, or an expired enable request's (no FAULT: nothing sent)
    last_fault: str | None = None
    counters: dict[str, int] = field(default_factory=dict)


@dataclass
class _Stream:
    """What the state watchdog knows of the ArmState stream."""

    last_seq: int | None = None  # of the last valid state; None: the next one is first
    since: float = math.inf  # _now: the state frame the deadline counts from
    deadline: float = math.inf  # _now; passed without a valid state: a miss
    missed: int = 0  # consecutive cycles without a valid state
    waits: int = 0  # of them, waits that ran out (the others undecodable frames)
    refused: int = 0  # of them, states refused as implausible (no silence of the arm's)
    duplicates: int = 0  # consecutive, since the last valid state
    out_of_order: int = 0
    gap: int = 1  # cycles the last valid state advanced
    # the last valid state's q (the loop's _bounds[_Q_REF]) is the reference the next
    # one's step is checked against; False: none (the next state is a first one)
    has_ref: bool = False
    # the loss budget: + 2 a cycle without a valid state (lost, late, undecodable or
    # refused), - 1 a state accepted; at most 2 x missed_cycles + LOSS_BUDGET, where it
    # FAULTs while ACTIVE: more than one cycle in three without a state, in runs or not
    lossy: int = 0
    # s the loop paused on purpose since the reference (ServiceLoop._paused), added to
    # the next step's time
    pause: float = 0.0
    # s of arm time from the anchor (_bounds[_Q_ANCHOR], ANCHOR_S) to the reference
    anchor_age: float = 0.0
    # _now at the last accepted state (NaN: none yet), less the loop's own pauses since
    accepted_at: float = math.nan
    # the rate check (RATE_WINDOW_S): the window's sums of wall-clock and arm time, the
    # last window's verdict (why, or None: within)
    window_wall: float = 0.0
    window_arm: float = 0.0
    off_rate: str | None = None
    rated: bool = False  # a window closed on this stream (an enable waits for one)
    catch_up: bool = False  # the last interval was left out: this one is left out too


@dataclass
class _Heartbeat:
    """The heartbeat consumer: monitoring starts at the first heartbeat."""

    counter: int | None = None
    age: float = 0.0  # s of arm time since the last fresh heartbeat


@dataclass
class _Guard:
    """The bridge's second line on the torque: clamp, rate check, the wire's rounding."""

    tau_max: NDArray[np.float64]  # (7,) Nm
    step: NDArray[np.float64]  # (7,) Nm a cycle
    # the last request (clamped) and what went on the wire for it
    prev: NDArray[np.float64] = field(default_factory=lambda: np.zeros(P.N_JOINTS))
    sent: NDArray[np.float64] = field(default_factory=lambda: np.zeros(P.N_JOINTS))
    has_prev: bool = False


class ServiceLoop:
    """Runs the controller against one transport at the arm's rate.

    Args:
        transport: the link to the arm.
        controller: ``update(state, t) -> TorqueCommand``, pure.
        rate_hz: the arm's state rate.
        limits: watchdog limits.
        telemetry: ring that receives one record per active cycle (``bridge.telemetry``);
            a full ring drops the record and counts it, never blocks the loop.
        monitors: consulted in order every ACTIVE cycle, before the controller.
        hold_torque: ``q -> (7,)`` torque the first ACTIVE command is rate-checked
            against (the model's gravity torque); none: the state's measured torque.
        state_limits: what a state of the arm can be; a state beyond them (by
            ``Q_MARGIN``, ``DQ_FACTOR``, ``TAU_FACTOR``, and a step of q from the last
            accepted state beyond ``DQ_FACTOR`` x the velocity limit x the seq gap's
            periods, or from an older one, ``ANCHOR_S``, over its time) is refused
            like an undecodable frame: no answer, ``bad_frames`` and
            ``implausible``, a missed cycle (FAULT while ACTIVE at ``missed_cycles``
            in a row, or with more than one state in three refused). None: the
            limits of the controller's robot model (``controller.law.robot``, as
            ``meshimp run`` builds it); a controller
            without one (a test's fake, a bench) gets no plausibility checks.
        check_rate: the arm sends on its own clock (a real arm, the realtime emulator):
            arm time running faster than RATE_FACTOR x the wall-clock, or slower than
            1 / RATE_FACTOR x, over a window (RATE_WINDOW_S's comment; an arm not at
            ``rate_hz``: the controller's time, the scan's, runs off by as much) FAULTs
            while ACTIVE or an enable is pending; an enable waits for the first window's
            verdict on the stream (``_unrated``). False: the lockstep emulator, at the
            controller's pace, faster than real time or slower (``meshimp run`` decides
            by the config, ``ServiceConfig.lockstep_emulator``).

    Raises:
        ValueError: a rate, a torque-rate limit or state limits that cannot be used.
    """

    def __init__(
        self,
        transport: Transport,
        controller: ControlCallback,
        rate_hz: float,
        limits: WatchdogLimits | None = None,
        telemetry: TelemetryRing | None = None,
        monitors: Sequence[Monitor] = (),
        hold_torque: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
        state_limits: StateLimits | None = None,
        check_rate: bool = False,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.transport, self.controller = transport, controller
        self.period = 1.0 / rate_hz
        self.check_rate = check_rate
        self.limits = limits or WatchdogLimits()
        self._rate_gap = self.limits.silence_periods * self.period
        self.rate_window = max(RATE_WINDOW_S, 10 * self._rate_gap)  # s (RATE_WINDOW_S)
        self._rate_restart = self.rate_window / 10  # s of silence that begin it afresh
        self._warned: dict[str, float] = {}  # _now of the last _warn, by its kind
        self.budget = self.limits.overrun_budget or self.period / 3
        self.telemetry = telemetry
        self.monitors = tuple(monitors)
        self.requests: queue.SimpleQueue[Any] | None = None  # bridge.ctl requests
        self.state = Lifecycle.UNCONFIGURED
        self.status = Status()
        self.hold_torque = hold_torque
        # the tool tip in the base frame as the controller's last update had it (its law's
        # pose buffer, row 3: the forward kinematics of that state's q), NaN while there
        # is none. Copied whole each way by one numpy call (under the GIL): a reader in
        # another thread never gets half of one cycle's position
        law = getattr(controller, "law", None)
        self._tip_source = None if law is None else law.buffers.pose[3]
        self._tip = np.full(3, math.nan)
        # the tracking feed-forward's wrench on the tool this cycle, for telemetry; None
        # for a law without one (control.tracking_feedforward)
        tracks = law is not None and law.params.tracking_window > 0.0
        self._tracking = law.rates.wrench if law is not None and tracks else None
        if state_limits is None and getattr(law, "robot", None) is not None:
            state_limits = StateLimits.of(law.robot)  # type: ignore[union-attr]
        self.state_limits = state_limits
        # the checks' bounds and the last accepted state's q (_Stream.has_ref), (6, 7)
        self._bounds = None if state_limits is None else _bounds(state_limits)
        self._stream = _Stream()
        self._heartbeat = _Heartbeat()
        self._late: list[bytes] = []  # heartbeats queued behind the cycle's state
        self._wait = self.period * self.limits.wait_factor
        self._handshake_s = max(self.limits.enable_timeout, self.limits.missed_cycles * self._wait)
        # the next state is due a period after a valid one; its window opens then, so a
        # state late by less than a wait is answered, not counted missed
        self._next_missed = self.period + self._wait
        # silence after which the seq cannot count the states lost, nor a lockstep arm's
        # seq show that time passed at all: the clock counts it (_overdue)
        self._ambiguous = SEQ_AMBIGUOUS * self.period
        self._overrun_run = 0
        self._t = 0.0
        self.arm_time = 0.0  # seconds of arm time seen, in any lifecycle state
        tau_max = self.limits.tau_max or (32767 * P.TAU_QUANTUM,) * P.N_JOINTS  # the frame's
        step = np.asarray(self.limits.tau_rate_max, dtype=np.float64) * self.period
        if (why := sub_quantum(self.limits.tau_rate_max, rate_hz)) is not None:
            raise ValueError(f"watchdog.tau_rate_max {why}")
        self._guard = _Guard(np.array(tau_max, dtype=np.float64), step)
        self._enable_requested = False
        self._enable_waited = 0  # cycles since the enable command (-1: not sent yet)
        self._held = False  # the request waits for the rate check's first verdict
        self._enable_by = math.inf  # _now: the request expires without a state by then
        self._enable_every = max(round(0.01 * rate_hz), 1)  # resend at <= 100 Hz
        self._lifecycle_counter = 0
        # the last Lifecycle frame's time (_now) and arm time, and a command held back
        self._lifecycle_sent = self._lifecycle_arm = -math.inf
        self._lifecycle_waiting: int | None = None
        # why the last state frame since enable() was refused (none taken since)
        self._refused: str | None = None

    # -- lifecycle commands (outside the loop; typed errors are fine here) ------------

    def configure(self) -> None:
        self._require(Lifecycle.UNCONFIGURED)
        self._set(Lifecycle.INACTIVE)

    def enable(self, wait_for_arm: bool = False) -> None:
        """Request ACTIVE: the arm is told to enable with the answer to the next valid
        state (with ``check_rate``, the next after the rate check's first verdict on the
        stream: ``_unrated``); the controller takes over at the first that reports the
        drives enabled.
        Without a state within ``enable_timeout`` s the request expires (an arm that
        powers up later is not enabled with nobody expecting it to move), unless
        ``wait_for_arm``: it waits for the first state however late (``meshimp run
        --enable``, a unit started with the arm). A request pending is one request: a
        repeat keeps its handshake's timeout running, and its later expiry."""
        self._require(Lifecycle.INACTIVE)
        if self._enable_requested:
            if self._enable_waited < 0:  # (no state answered it yet)
                self._enable_by = max(self._enable_by, self._expiry(wait_for_arm))
            return
        # collect now, outside the cycle: a full collection of this process's heap takes
        # many cycles (docs/benchmarks-log.md, 2026-12-14), which at the transition to
        # ACTIVE would be a burst of missed states
        began = _now()
        gc.collect()
        gc.freeze()  # nothing allocated before ACTIVE is scanned again
        self._paused(_now() - began)
        # the command itself goes out with the next state (_await_enabled): the drives'
        # watchdog runs from their enable, so not before the loop reads states in step
        self._enable_requested = True
        self._enable_waited = -1
        self._held = False  # (_unrated)
        self._refused = None
        # (from after the collection, which may take longer than the timeout)
        self._enable_by = self._expiry(wait_for_arm)

    def _paused(self, pause: float) -> None:
        """The loop paused ``pause`` s on purpose (enable()'s collection, longer than
        SEQ_AMBIGUOUS periods): not the arm's silence, so no misses for it, and the
        stream keeps its reference, the next state's step checked over the pause (the
        arm may have moved that long; its seq cannot say: it may have wrapped). Counted
        as misses, the pause left the handshake's first state with no reference at all:
        taken whatever it was."""
        s = self._stream
        s.accepted_at += pause  # (the rate check's: no silence of the arm's either)
        s.last_seq = None  # (the next state's gap is one; the pause is the time)
        if not s.has_ref or s.missed >= self.limits.missed_cycles:
            return  # (no reference to keep)
        s.pause += pause
        s.since = _now()
        s.deadline = s.since + self._next_missed

    def _expiry(self, wait_for_arm: bool) -> float:
        return math.inf if wait_for_arm else _now() + self.limits.enable_timeout

    def disable(self) -> None:
        self._leave_active()  # also undoes the freeze of an enable() that never went ACTIVE
        if self.state is Lifecycle.ACTIVE:
            self._set(Lifecycle.INACTIVE)
        self._enable_requested = False
        self._lifecycle(P.CMD_DISABLE)

    def reset(self) -> None:
        """Clear a latched FAULT (back to INACTIVE; enable again to resume)."""
        self._require(Lifecycle.FAULT)
        self._overrun_run = 0
        self._stream = _Stream()
        self._lifecycle(P.CMD_RESET)
        self._set(Lifecycle.INACTIVE)

    def shutdown(self) -> None:
        """The brake request, then FINALIZED and the link closed; a loop never
        configured sends nothing (it never read the arm: a service refused at its start,
        its control socket another's, must not brake that one's arm on a shared bus)."""
        if self.state is Lifecycle.ACTIVE:
            self._leave_active()
        if self.state is not Lifecycle.FINALIZED:
            if self.state is not Lifecycle.UNCONFIGURED:
                self._lifecycle(P.CMD_BRAKE)
            self._set(Lifecycle.FINALIZED)
            self.transport.close()

    # -- the cycle ---------------------------------------------------------------------

    def run_cycle(self) -> None:
        """Take the next valid state (waiting at most until the state watchdog counts a
        miss, or ``STOP_SLICE``) and answer it: lifecycle, monitors, controller, the
        bridge's own limits, answer."""
        if self.state in (Lifecycle.UNCONFIGURED, Lifecycle.FINALIZED):
            raise RuntimeError(f"run_cycle in state {self.state.value}")
        if self.requests is not None and not self.requests.empty():
            self._serve_requests()
        if self._lifecycle_waiting is not None:
            self._lifecycle(self._lifecycle_waiting)
        arm = self._take_state()
        if arm is not None:
            self._lifecycle_step(arm)
        if self._late:  # heartbeats that came after the state: news after it
            for beat in self._late:
                self._consume_heartbeat(beat)
            self._late.clear()
        if arm is None:
            if self._enable_requested:
                self._expire_enable()
            return
        wrench = arm.wrench if arm.status & P.STATUS_FT_VALID else None
        state = JointState(arm.q, arm.dq, arm.tau, wrench)
        if self.state is not Lifecycle.ACTIVE:
            self._answer(arm.seq, None)
            if self.state is Lifecycle.INACTIVE:
                # shadow: compute and discard, after the answer, so that the first ACTIVE
                # cycle finds the monitors' and the controller's caches warm (cold, its
                # first updates take several times the overrun budget and trip the
                # overrun watchdog at once: docs/benchmarks-log.md, 2026-12-14; a cold
                # first cycle also trips a realtime drive's watchdog); a monitor's reason
                # counts only while ACTIVE
                for monitor in self.monitors:
                    self._check(monitor, state)
                self._update(state)
                self._copy_tip()
            return
        cmd = self._control(state)
        if cmd is not None:  # (None: FAULTed, the tip cleared)
            self._copy_tip()
        tau = None if cmd is None else self._limit(arm, cmd.tau)
        self._answer(arm.seq, tau)
        if (
            tau is not None
            and cmd is not None
            and self.telemetry is not None
            and not self.telemetry.put(
                self._t, arm.seq, arm.q, tau, cmd.rho, cmd.rho_d, wrench, self._tracking
            )
        ):
            self.status.telemetry_drops += 1

    # -- the cycle's steps -------------------------------------------------------------

    def _serve_requests(self) -> None:
        assert self.requests is not None
        while not self.requests.empty():
            req = self.requests.get_nowait()
            if req.take():  # (not withdrawn by the server after its timeout)
                fresh = not self._enable_requested
                answer = self.execute(req.message)
                # an enable whose client gave up while it ran (the loop stalled, stopped,
                # between the take and here) is dropped: its operator was told it failed
                made = fresh and self._enable_requested  # (an enable's, not a repeat)
                if made and req.given_up():
                    self._drop_enable(
                        "enable request dropped: its client gave up while it ran (this "
                        "service stalled); nothing was sent, the service stays inactive"
                    )
                req.reply(answer)

    def _take_state(self) -> P.ArmState | None:
        """The state watchdog: the newest valid, new state, or None. Time counts from the
        last valid state, whatever else arrives (heartbeats are consumed on the way):
        the next is due a period after it, and each ``wait_factor`` periods past that
        without one is a miss, as is an undecodable state frame; duplicates and
        out-of-order states count towards their limits. A wait begun past the deadline,
        less than SEQ_AMBIGUOUS periods after the last valid state (the loop was away:
        its update, its caller), runs a window before it counts a miss: that time is
        the seq gap's, as for a state taken (``_overdue``), and a lockstep arm sends
        its next state only on the late answer."""
        s = self._stream
        now = _now()
        give_back = now + STOP_SLICE
        due = s.deadline
        if now >= due and now - s.since < self._ambiguous:
            due = now + self._wait
        while True:
            frame = self.transport.recv(max(min(due, give_back) - now, 0.0))
            if frame is not None:
                data = self._drain(frame, due)
                if data is not None:
                    self._overdue()
                    return self._accept(data)
            now = _now()
            if now >= due:  # (never before the arm's first state)
                self.status.timeouts += 1
                s.waits += 1
                s.deadline += self._wait
                self._miss(1, "no state frame")
                return None
            if frame is None or now >= give_back:
                return None

    def _overdue(self, update: float | None = None) -> None:
        """Past the deadline, SEQ_AMBIGUOUS periods or more after the last valid state,
        at a state taken or at an answer about to go out: the process was stopped or
        not run meanwhile, wherever (SIGSTOP, a host stall or suspend, a debugger; in
        its wait, in the controller, in its caller between two cycles), states queued.
        The windows that ran out by now are counted as misses, as the timeouts would
        have been, before the state is taken or the answer sent (a FAULT: no torque for
        either): the seq cannot say how long that was (it wraps at 256; a lockstep arm
        sends nothing more while it waits for the answer; a full receive buffer drops
        the newest datagrams, so the newest queued state may itself be that old). A
        shorter silence is the seq gap's to count, from an arm in real time, as it
        always was: a scheduling hiccup of a non-real-time host, a few windows long,
        with the arm's next state waiting, is no stall of the arm's stream. ``update``:
        at an answer, the s its update took."""
        s = self._stream
        now = _now()
        if now < s.deadline or now - s.since < self._ambiguous:
            return
        n = int((now - s.deadline) // self._wait) + 1
        self.status.timeouts += n
        s.waits += n
        s.deadline += n * self._wait
        ms = (now - s.since) * 1e3
        if update is None:
            why = f"no state for {ms:.0f} ms (the loop stalled while states queued)"
        else:
            why = (
                f"no answer for {ms:.0f} ms (the loop stalled before it; the controller's "
                f"update took {update * 1e3:.0f} ms)"
            )
        self._miss(n, why)

    def _drain(self, frame: tuple[int, bytes] | None, due: float) -> bytes | None:
        """Everything queued, in order: heartbeats consumed, the newest state frame kept
        (older ones queued behind it are stale: the answer would come too late). An arm
        babbling frames faster than the loop reads them (a drive's firmware, a gateway
        in a loop) keeps the queue full for ever, so the drain ends (_now) at ``due``
        while it has no state (the wait for one ran out: a miss, whatever else came),
        and ``STOP_SLICE`` after it began in any case (the cycle returns to its stop
        flag and its requests with the newest state read by then; a backlog of a full
        receive buffer takes milliseconds; before the arm's first state ``due`` is
        never)."""
        give_back = _now() + STOP_SLICE
        data = None
        while frame is not None:
            fid, payload = frame
            if fid == P.STATE_ID:
                if data is not None:
                    # a copy of the newer one, or of a state already answered, is a
                    # duplicate; anything else was stale (byte 0 is the seq)
                    if data == payload or data[0] == self._stream.last_seq:
                        self.status.duplicates += 1
                        self._stream.duplicates += 1
                    else:
                        self.status.stale += 1
                data = payload
            elif fid == P.HEARTBEAT_ID:
                if data is None:
                    self._consume_heartbeat(payload)
                else:
                    self._late.append(payload)
            else:  # a TorqueCommand or Lifecycle frame: the controller's, not the arm's
                self.status.foreign_frames += 1
            stop = min(due, give_back) if data is None else give_back
            frame = None if _now() >= stop else self.transport.recv(0.0)
        return data

    def _accept(self, data: bytes) -> P.ArmState | None:
        s = self._stream
        try:
            arm = P.decode_state(data)
            _no_reserved_bits(P.STATE_ID, arm.status)
        except P.ProtocolError as exc:
            self.status.bad_frames += 1
            self._refused = str(exc)
            self._warn("dropped state frame", exc)
            # it was this cycle's state: the next is due a period from now
            s.since = _now()
            s.deadline = s.since + self._next_missed
            self._miss(1, "undecodable state frame")
            return None
        now = _now()
        # past SEQ_AMBIGUOUS periods the seq cannot say how many went by: the state is
        # taken as a first one. For an arm held to real time (check_rate) counted in
        # time too: in windows of several periods (wait_factor) fewer misses than that
        # span it, and the last seq kept read the arm's states, a silence or a stall of
        # the service's later, as out of order. (The lockstep emulator's seq moves on
        # its answers, not the wall-clock: there the time says nothing of the gap.)
        ambiguous = self.check_rate and now - s.accepted_at >= self._ambiguous
        if s.missed >= SEQ_AMBIGUOUS or ambiguous:
            s.last_seq = None
        known = s.last_seq is not None
        gap = 1 if s.last_seq is None else (arm.seq - s.last_seq) % 256
        if gap == 0:
            self.status.duplicates += 1
            s.duplicates += 1
            self._run_limit(
                s.duplicates, self.limits.duplicate_cycles, "duplicate states", f"seq {arm.seq}"
            )
            return None
        if gap > 128:
            self.status.out_of_order += 1
            s.out_of_order += 1
            self._run_limit(
                s.out_of_order,
                self.limits.out_of_order_cycles,
                "out-of-order states",
                f"seq {arm.seq} after {s.last_seq}",
            )
            return None
        if self._bounds is not None and (why := self._implausible(arm, gap)) is not None:
            # refused as a frame that does not decode is, its seq not trusted either (a
            # state this wrong may be wrong there too): one missed cycle, and neither its
            # seq nor its q become the reference the next state is checked against
            self.status.bad_frames += 1
            self.status.implausible += 1
            self._refused = why
            self._warn("refused state", why)
            s.since = now
            s.deadline = s.since + self._next_missed
            s.refused += 1
            self._miss(1, why)
            return None
        if s.lossy:
            s.lossy -= 1
        s.last_seq, s.gap = arm.seq, gap
        self._refused = None
        waited, s.accepted_at = now - s.accepted_at, now
        if self.check_rate:
            self._rate(waited, gap * self.period if known else math.nan)
        s.since = now
        s.deadline = s.since + self._next_missed
        s.duplicates = s.out_of_order = 0
        dt = gap * self.period
        self.arm_time += dt
        self._t += dt
        self._heartbeat.age += dt
        if (lost := gap - 1 - s.missed) > 0:  # (timeouts, undecodable frames counted some)
            self._miss(lost, f"{gap - 1} state frames missing")
        # misses counted beyond the states the seq says were lost: the arm was silent,
        # not the link lossy (in lockstep the arm took this state's answer in time); only
        # waits can be late (past SEQ_AMBIGUOUS the gap says nothing of the bad frames)
        self.status.late += min(max(s.missed - (gap - 1), 0), s.waits)
        s.missed = s.waits = s.refused = 0
        self.status.cycles += 1
        return arm

    def _warn(self, what: str, why: object) -> None:
        """A dropped or refused state's warning: the first of a run (the FAULT line says
        how many), and at most one a second (a drive glitching every other state, within
        the loss budget, logged at the state rate; the status counts them all), for
        each kind (a refusal, which points at the drive, is not hidden by link noise)."""
        now = _now()
        if self._stream.missed == 0 and now - self._warned.get(what, -math.inf) >= WARN_EVERY_S:
            self._warned[what] = now
            log.warning("%s: %s", what, why)

    def _rate(self, waited: float, dt: float) -> None:
        """The rate check at an accepted state ``waited`` s of wall-clock and ``dt`` s of
        arm time after the last one (NaN: not known; ``check_rate``): a window's verdict
        at its end; a FAULT on a verdict against the arm while ACTIVE or an enable is
        pending (the state that would enter ACTIVE is not controlled). A silence of the
        arm's longer than a window drops the verdict: whatever is at the other end now
        is measured afresh."""
        s = self._stream
        gap = self._rate_gap
        if waited > self.rate_window:  # (the window begun too: none of it is the arm's now)
            s.off_rate = None
        # after a silence longer than a tenth of a window what comes is measured afresh:
        # the sums from before it diluted an arm back at 3 x to 1.16 x (the verdict
        # stands, a wrong-rate arm's until a window of silence)
        if waited > self._rate_restart or dt > self._rate_restart:
            s.rated, s.window_wall, s.window_arm = False, 0.0, 0.0
        fits = waited <= gap and dt <= gap  # (False for NaN: the first, a gap not known)
        if fits and not s.catch_up:
            s.window_wall += waited
            s.window_arm += dt
            if s.window_wall >= self.rate_window:
                s.off_rate = self._off_rate(s.window_arm / s.window_wall, s.window_wall)
                s.rated, s.window_wall, s.window_arm = True, 0.0, 0.0
        s.catch_up = not fits
        if s.off_rate is not None and (self.state is Lifecycle.ACTIVE or self._enable_requested):
            self._fault(s.off_rate)

    def _off_rate(self, factor: float, wall: float) -> str | None:
        """Why arm time running ``factor`` x the wall-clock over ``wall`` s is not the arm
        at ``rate_hz``, or None."""
        if 1.0 / RATE_FACTOR <= factor <= RATE_FACTOR:
            return None
        rate = 1.0 / self.period
        how = "faster" if factor > 1.0 else "slower"
        return (
            f"the arm's states come {how} than rate_hz {rate:g} Hz: {factor:.2f} x, "
            f"{factor * rate:.0f} Hz over {wall:.2f} s of wall-clock (allowed "
            f"{1 / RATE_FACTOR:g} to {RATE_FACTOR:g} x): control.rate_hz is not the arm's "
            "rate, or the link held its states back, or the arm's clock fell behind"
        )

    def _implausible(self, arm: P.ArmState, gap: int) -> str | None:
        """Why ``arm`` cannot be a state of the arm (``StateLimits``), or None (and its
        q the reference from now on). Its q is checked against the model's ranges
        always, and, while ACTIVE or an enable is pending, its step from the last
        accepted state unless there is none: the first state since the start or a
        reset, or after ``missed_cycles`` cycles without a state (silent, lost or
        undecodable: the arm may have moved meanwhile, and while ACTIVE that run FAULTed
        already), which is taken as it is. Refused states do not count: a joint stuck
        wrong stays refused (in the enable handshake the enable expires saying so). The time
        between the two is the seq gap's periods (``STEP_SLACK``'s comment), and any
        pause of the loop's own (``_paused``)."""
        s = self._stream
        bounds = self._bounds
        assert bounds is not None
        # (the step only where this state's answer may carry controller torque: outside
        # ACTIVE and the enable handshake nothing is sent from it, and a state refused
        # there would leave the tip, ``ctl touch``'s, on an older one)
        # (a run of missed cycles drops the reference, but refused states are no
        # silence: a joint stuck wrong through the enable handshake, its next copy taken
        # as a first state, was enabled and controlled; while ACTIVE the run FAULTs)
        if (
            not s.has_ref
            or s.missed - s.refused >= self.limits.missed_cycles
            or not (self.state is Lifecycle.ACTIVE or self._enable_requested)
        ):
            dt = since = -1.0
        else:
            dt = gap * self.period + s.pause
            since = s.anchor_age + dt
        code = _implausible(arm.q, arm.dq, arm.tau, bounds, dt, since)
        if code < 0:
            s.has_ref, s.pause = True, 0.0
            if 0.0 <= since < ANCHOR_S:
                s.anchor_age = since
            else:  # (none, or old enough: this state's q, now the reference, is the anchor)
                bounds[_Q_ANCHOR] = bounds[_Q_REF]
                s.anchor_age = 0.0
            return None
        return self._why(code, arm, dt, since)

    def _why(self, code: int, arm: P.ArmState, dt: float, since: float) -> str:
        """``_implausible``'s code as the refusal's reason: joint, value, limit."""
        kind, i = divmod(code, P.N_JOINTS)
        lim, bounds = self.state_limits, self._bounds
        assert lim is not None and bounds is not None
        v, q = lim.dq_max[i], arm.q[i]
        if _KINDS[kind] == "q":
            what = (
                f"q {q:.3f} rad outside the robot model's range [{lim.q_min[i]:g}, "
                f"{lim.q_max[i]:g}] rad by more than {Q_MARGIN:g} rad"
            )
        elif _KINDS[kind] in ("step", "drift"):
            step = _KINDS[kind] == "step"
            ref = bounds[_Q_REF if step else _Q_ANCHOR, i]
            t = dt if step else since
            what = (
                f"q {q:.3f} rad, {abs(q - ref):.3f} rad from {ref:.3f} rad in "
                f"{'the last' if step else 'an'} accepted state {t * 1e3:.3g} ms before: "
                f"beyond {bounds[_STEP_RATE, i] * t + STEP_SLACK:.4f} rad ({DQ_FACTOR:g} x "
                f"its velocity limit {v:g} rad/s, + {STEP_SLACK:g} rad)"
            )
        elif _KINDS[kind] == "dq":
            what = f"dq {arm.dq[i]:.3f} rad/s beyond {DQ_FACTOR:g} x its velocity limit {v:g} rad/s"
        else:
            what = (
                f"tau {arm.tau[i]:.3f} Nm measured, beyond {TAU_FACTOR:g} x its effort limit "
                f"{lim.tau_max[i]:g} Nm"
            )
        return f"implausible state (seq {arm.seq}): joint {i + 1} ({lim.names[i]}) {what}"

    def _consume_heartbeat(self, data: bytes) -> None:
        """CiA 301/402 heartbeat consumer: a fresh heartbeat (its counter moved) resets
        the age; while ACTIVE, one reporting e-stop, a drive fault, the drive watchdog or
        a fault code FAULTs at once. One with a reserved status bit is a bad heartbeat,
        no sign of life; its report of a fault still counts (refusing a frame must not
        make the service less safe than reading it)."""
        try:
            status, code, counter = P.decode_small(P.HEARTBEAT_ID, data)
        except P.ProtocolError:
            self.status.bad_heartbeats += 1
            return
        if status & P.STATUS_RESERVED:
            self.status.bad_heartbeats += 1
        else:
            hb = self._heartbeat
            if counter != hb.counter:  # (a copy is no sign of life; what it reports still
                hb.counter, hb.age = counter, 0.0  # counts: a drive's counter may be stuck)
                self.status.heartbeats += 1
        if self.state is Lifecycle.ACTIVE:
            if code:
                self._fault(f"heartbeat: drive fault code 0x{code:04x}, {_bits(status)}")
            elif status & _HEARTBEAT_FAULTS:
                self._fault(f"heartbeat: the arm reports {_bits(status)}")

    def _lifecycle_step(self, arm: P.ArmState) -> None:
        """The enable handshake, and what ends ACTIVE from the arm's side."""
        if self.state is Lifecycle.INACTIVE and self._enable_requested:
            self._await_enabled(arm.status, self._stream.gap)
        elif self.state is Lifecycle.ACTIVE:
            hb = self._heartbeat
            if not _ready(arm.status):
                self._fault(f"the arm left the enabled state: {_bits(arm.status)}")
            elif hb.counter is not None and hb.age > self.limits.heartbeat_timeout:
                self._fault(
                    f"no heartbeat from the arm for {hb.age * 1e3:.0f} ms of arm time "
                    f"(limit {self.limits.heartbeat_timeout * 1e3:g} ms)"
                )

    def _control(self, state: JointState) -> TorqueCommand | None:
        """Monitors, then the controller with its overrun and fault watchdogs; None once
        any of them FAULTed. An answer due SEQ_AMBIGUOUS periods or more after its state
        was taken (the loop stopped in the update or a monitor) counts the windows that
        ran out meanwhile as misses before it goes out (``_overdue``), so a stall the
        state watchdog FAULTs on sends no torque computed for a state that old: the
        FAULT names the update's time. Below that the next state tells the stall (an arm
        in real time moved on: its seq gap counts the misses; a lockstep arm waited for
        this answer, for the state it holds); past it neither can (the seq may have
        wrapped)."""
        for monitor in self.monitors:
            reason = self._check(monitor, state)
            if reason is not None:
                self._fault(f"{monitor.name}: {reason}")
                return None
        start = _now()
        cmd = self._update(state)
        now = _now()
        elapsed = now - start
        if elapsed > self.budget:
            self.status.overruns += 1
            self._overrun_run += 1
        else:
            self._overrun_run = 0
        self._overdue(elapsed)
        if self.state is Lifecycle.FAULT:
            return None
        if isinstance(cmd, str):
            self._fault(f"controller: {cmd}")
            return None
        if self._overrun_run >= self.limits.overrun_consecutive:
            self._fault(
                f"{self._overrun_run} consecutive compute overruns "
                f"(last {elapsed * 1e6:.0f} us > {self.budget * 1e6:.0f} us)"
            )
            return None
        if cmd.fault is not None:
            self._fault(f"controller: {cmd.fault}")
            return None
        return cmd

    def _check(self, monitor: Monitor, state: JointState) -> str | None:
        """A monitor's reason; one that raises has one too (a bug in it brakes the arm
        like its reasons, and neither the shadow nor ACTIVE ends the loop with it)."""
        try:
            return monitor.check(state, self._t)
        except Exception as exc:  # any: what a monitor's libraries raise is theirs
            return _raised(exc)

    def _update(self, state: JointState) -> TorqueCommand | str:
        """The controller's command, or why there is none: as a monitor's (``_check``),
        an update that raises (a bug in the law, or what its libraries raise on a
        sensor's garbage) FAULTs while ACTIVE and is ignored in the shadow, and so does
        one that returns anything but a command of N_JOINTS torques (the second line's
        compiled checks index the joints without bounds: 9 torques wrote past its
        arrays, and corrupted the heap)."""
        try:
            cmd = self.controller.update(state, self._t)
        except Exception as exc:  # any: what the law's libraries raise is theirs
            return _raised(exc)
        if not isinstance(cmd, TorqueCommand) or np.shape(cmd.tau) != (P.N_JOINTS,):
            what = np.shape(cmd.tau) if isinstance(cmd, TorqueCommand) else type(cmd).__name__
            return f"returned {what}, not a command of {P.N_JOINTS} torques"
        return cmd

    def _limit(self, arm: P.ArmState, tau: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The bridge's second line: its absolute clamp, then its rate check against the
        last command or, for the first ACTIVE command, the hold torque (the model's
        gravity torque, else the measured torque of this state); the torque to send,
        within both limits as the wire carries it (``_second_line``). None: FAULTed."""
        g = self._guard
        first = not g.has_prev
        if first:
            g.prev[:] = arm.tau if self.hold_torque is None else self.hold_torque(arm.q)
            g.sent[:] = g.prev
        tau = np.ascontiguousarray(tau, dtype=np.float64)
        result = _second_line(tau, g.prev, g.step, g.tau_max, g.sent)
        if result < 0:
            j = -1 - result
            since = "the hold torque" if first else "the last command"
            self._fault(
                f"torque-rate limit exceeded at joint {j + 1}: {tau[j]:.3f} Nm after "
                f"{g.prev[j]:.3f} Nm ({since}); at most {g.step[j]:.3f} Nm a cycle"
            )
            return None
        if result:
            self.status.clamped += 1
        g.has_prev = True
        return g.sent

    def snapshot(self) -> dict[str, Any]:
        """Status and counters, safe to read from another thread; ``tip``: the tool tip
        position (m, base frame) of the newest valid state, or None (no valid state, no
        such state for ``missed_cycles`` cycles, FAULT, or a controller without a law);
        ``mode``, ``mode_pending``: the controller's (None without modes)."""
        snap = asdict(self.status)
        snap["state"] = self.state.value
        snap["counters"] = asdict(self.transport.counters)
        tip = self._tip.tolist()
        snap["tip"] = tip if all(map(math.isfinite, tip)) else None
        # (a controller with modes: the active one, and one asked for that waits for a
        # switch's ramp to end)
        snap["mode"] = getattr(getattr(self.controller, "mode", None), "name", None)
        snap["mode_pending"] = getattr(self.controller, "pending", None)
        return snap

    def execute(self, msg: dict[str, Any]) -> dict[str, Any]:
        """One control request (``bridge.ctl``), in the loop thread, between cycles."""
        cmd = msg["cmd"]
        try:
            if cmd == "enable":
                self.enable()
            elif cmd == "disable":
                self.disable()
            elif cmd == "reset":
                self.reset()
            elif cmd in ("mode", "teleop") and not hasattr(self.controller, "switch"):
                raise ValueError("this controller has no modes")
            elif cmd == "mode":
                self.controller.switch(msg["name"])  # type: ignore[attr-defined]
            elif cmd == "teleop":
                self.controller.teleop(self._t, np.array(msg["v"], float))  # type: ignore[attr-defined]
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except (RuntimeError, ValueError) as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "state": self.state.value}

    # -- internals ---------------------------------------------------------------------

    def _await_enabled(self, status: int, gap: int) -> None:
        """ACTIVE once the arm reports enabled drives; until then repeat the command
        (a lost or early enable frame must not leave the arm unpowered while we think
        we control it), and FAULT after ``enable_timeout`` of arm time, or a silence
        longer than that of wall-clock (``_expire_enable``: a state that comes after it
        finds the request dropped)."""
        if self._expire_enable():  # (even if the arm reports enabled drives)
            return
        if self._enable_waited < 0 and self._unrated():
            return
        if self.check_rate and not self._stream.rated:  # (the command went out)
            self._fault(
                f"no state taken for more than {self._rate_restart:g} s during the enable "
                "handshake (the arm silent, or this service stalled): the arm's rate is "
                "measured afresh, and its drives may be enabled"
            )
            return
        if _ready(status):
            self._enable_requested = False
            self._enter_active()
            return
        # arm time stops when the arm goes silent, and so does the loop's when it is
        # stopped (SIGSTOP) with states queued: wall-clock bounds the silence between two
        # states of the handshake, no tighter than the state watchdog (a lockstep arm
        # slower than real time may take that long for each state)
        self._enable_by = _now() + self._handshake_s
        if self._enable_waited < 0:  # the first state since enable()
            self._enable_waited = 0
            self._lifecycle(P.CMD_ENABLE)
            return
        self._enable_waited += gap
        if self._enable_waited * self.period > self.limits.enable_timeout:
            self._fault(
                f"the arm did not enable within {self.limits.enable_timeout:g} s: {_bits(status)}"
            )
        elif self._enable_waited % self._enable_every < gap:
            self._lifecycle(P.CMD_ENABLE)

    def _unrated(self) -> bool:
        """The rate check has no verdict on this stream yet (``check_rate``): the enable
        waits for a window to close, so an arm at the wrong rate is never controlled, not
        even for its first window (``run --enable`` at start-up, an enable after a reset:
        a new stream). The wait ends by ``_expire_enable`` a window and ``enable_timeout``
        of wall-clock after the first state it held, however long enable() allowed for
        that state (``wait_for_arm``)."""
        if not self.check_rate or self._stream.rated:
            return False
        if not self._held:
            self._held = True
            self._enable_by = _now() + self.rate_window + self.limits.enable_timeout
            log.info("enable held: the arm's rate is measured over %g s first", self.rate_window)
        return True

    def _expire_enable(self) -> bool:
        """Drop an enable request past its wall-clock deadline; True if it expired. One
        the arm was told (the enable command went out) FAULTs: its drives may be enabled.
        One no state answered within ``enable_timeout`` s of ``enable`` is no FAULT:
        nothing went out, there is nothing to brake; the loop stays INACTIVE, the reason
        in the status."""
        if _now() <= self._enable_by:
            return False
        if self._enable_waited >= 0:
            self._fault(
                f"the arm did not enable: no state for more than {self._handshake_s:g} s of "
                "wall-clock after the enable command"
            )
            return True
        if self._held:
            silent = _now() - self._stream.accepted_at
            if self._refused is not None:
                why = f"its states refused: {self._refused}"
            elif silent > self._rate_restart:
                why = f"no state taken for {silent:.2f} s: the arm silent, or this service stalled"
            else:
                why = "no interval longer than the state watchdog's silence is measured"
            reason = (
                "enable request expired: the rate check measured no window of the arm's "
                f"states within {self.rate_window + self.limits.enable_timeout:g} s of the "
                f"first it held ({why}); nothing was sent, the service stays inactive"
            )
        else:
            came = (
                "no state from the arm"
                if self._refused is None  # (a firmware's states, all refused: say why)
                else f"every state from the arm refused ({self._refused})"
            )
            reason = (
                f"enable request expired: {came} within {self.limits.enable_timeout:g} s of "
                "it (watchdog.enable_timeout); nothing was sent, the service stays inactive"
            )
        self._drop_enable(reason)
        return True

    def _drop_enable(self, reason: str) -> None:
        """Drop an enable request no command has gone out for yet: no FAULT, nothing to
        brake; the loop stays INACTIVE, the reason in the status."""
        self._enable_requested = False
        self._leave_active()  # (undoes enable's freeze, as disable does)
        log.warning("%s", reason)
        self.status.last_fault = reason

    def _copy_tip(self) -> None:
        """The tip of this cycle's update: the law computes the pose before anything in
        it can fault, and a state off the wire has a finite q (a quantized one)."""
        if self._tip_source is not None:
            np.copyto(self._tip, self._tip_source)

    def _answer(self, seq: int, tau: NDArray[np.float64] | None) -> None:
        if tau is None:
            frame = P.TorqueFrame(seq, 0, np.zeros(P.N_JOINTS))
        else:
            frame = P.TorqueFrame(seq, P.FLAG_ENABLE, tau)
        self.transport.send(P.TORQUE_ID, P.encode_torque(frame))

    def _miss(self, n: int, why: str) -> None:
        s = self._stream
        self.status.missed += n
        s.missed += n
        if s.missed >= self.limits.missed_cycles:
            self._tip.fill(math.nan)  # (whatever the lifecycle state) not reading states
        if self.transport.failure is not None:  # the operator reads why the link is silent
            why = f"{why} (link: {self.transport.failure})"
        self._run_limit(s.missed, self.limits.missed_cycles, "cycles without a valid state", why)
        # a link that loses two states of three, an arm at a third of rate_hz, a drive
        # that lies on every other state: never a run, yet control at a fraction of its
        # rate (the drive holding each answer for periods) on what is left. A run counts
        # up to missed_cycles (longer is the run limit's: one silence while INACTIVE,
        # a host stall, filled the budget and the next close losses after enable FAULTed)
        limit = self.limits.missed_cycles
        counted = min(s.missed, limit) - min(s.missed - n, limit)
        budget = 2 * limit + LOSS_BUDGET
        s.lossy = min(s.lossy + 2 * counted, budget)
        if s.lossy >= budget and self.state is Lifecycle.ACTIVE:
            self._fault(f"{why}: more than one cycle in three without a valid state")

    def _run_limit(self, run: int, limit: int, what: str, where: str) -> None:
        """FAULT, while ACTIVE, once a run of bad cycles reaches its limit."""
        if self.state is Lifecycle.ACTIVE and run >= limit:
            self._fault(f"{where}: {run} consecutive {what} (limit {limit})")

    def _fault(self, reason: str) -> None:
        if self.state is Lifecycle.FAULT:
            return
        log.error("FAULT: %s", reason)
        self._tip.fill(math.nan)  # (the controller no longer runs)
        self.status.faults += 1
        self.status.last_fault = reason
        self._enable_requested = False  # (a reset does not resume it: enable again)
        self._leave_active()
        self._set(Lifecycle.FAULT)
        self._lifecycle(P.CMD_BRAKE)

    def _enter_active(self) -> None:
        self._guard.has_prev = False
        self._overrun_run = 0
        self.controller.restart()  # the modes anchor at this state, not a shadow one
        gc.disable()
        self._set(Lifecycle.ACTIVE)

    def _leave_active(self) -> None:
        gc.enable()
        gc.unfreeze()
        self._guard.has_prev = False

    def _lifecycle(self, command: int) -> None:
        """Send a Lifecycle command, at most one every LIFECYCLE_INTERVAL of arm time
        (the bus's: the budget counts one every 10 ms of states) or, the arm silent, of
        wall-clock: one asked for sooner waits for its slot (tried at each cycle's
        start), the newest replacing a waiting one, so that a flood of control requests
        (a disable storm: 350 Hz here before) cannot flood the bus with its
        highest-priority frame. A brake request goes out at once: a FAULT answers zero
        torque from its cycle on, and the arm must not sag meanwhile."""
        now = _now()
        slack = 1e-9  # (the float sum of 10 ms of periods)
        if (
            command != P.CMD_BRAKE
            and self.arm_time - self._lifecycle_arm < LIFECYCLE_INTERVAL - slack
            and now - self._lifecycle_sent < LIFECYCLE_INTERVAL
        ):
            self._lifecycle_waiting = command
            return
        self._lifecycle_waiting = None
        self._lifecycle_sent, self._lifecycle_arm = now, self.arm_time
        self._lifecycle_counter = (self._lifecycle_counter + 1) % 256
        self.transport.send(
            P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, command, self._lifecycle_counter, 0)
        )

    def _require(self, state: Lifecycle) -> None:
        if self.state is not state:
            raise RuntimeError(f"service is {self.state.value}, needs {state.value}")

    def _set(self, state: Lifecycle) -> None:
        log.info("lifecycle %s -> %s", self.state.value, state.value)
        self.state = state
        self.status.state = state.value


_NOT_READY = P.STATUS_BRAKED | P.STATUS_ESTOP | P.STATUS_DRIVE_FAULT | P.STATUS_WATCHDOG
# what a heartbeat may not report while ACTIVE; not "braked" or "not enabled": one sent
# just before the drives enabled may arrive after the state that says they are (on CAN
# the state's lower id wins arbitration), and the state stream watches those bits
_HEARTBEAT_FAULTS = P.STATUS_ESTOP | P.STATUS_DRIVE_FAULT | P.STATUS_WATCHDOG
_BIT_NAMES = {
    P.STATUS_ENABLED: "enabled",
    P.STATUS_BRAKED: "braked",
    P.STATUS_ESTOP: "e-stop",
    P.STATUS_DRIVE_FAULT: "drive fault",
    P.STATUS_WATCHDOG: "drive watchdog",
}


def _no_reserved_bits(frame_id: int, status: int) -> None:
    """Refuse a status byte with a bit the protocol gives no meaning (6, 7): a drive
    that sets one reports something this service cannot read. (The codec decodes any
    status, so that tools read what a drive sends.)"""
    if status & P.STATUS_RESERVED:
        raise P.ProtocolError(f"frame 0x{frame_id:03x}: reserved status bits set: 0x{status:02x}")


def _ready(status: int) -> bool:
    """The drives take torque: enabled, and no brake, e-stop, fault or watchdog."""
    return status & (_NOT_READY | P.STATUS_ENABLED) == P.STATUS_ENABLED


def _bits(status: int) -> str:
    names = [n for b, n in _BIT_NAMES.items() if status & b]
    return f"status 0x{status:02x} ({', '.join(names) or 'not enabled'})"
