"""Red team s17, state plausibility as a faulty drive would break it (bridge/service.py,
``StateLimits``; docs/protocol.md, "State plausibility"): a glitch on every other state,
a drift just under the step bound, states at the margins, the seq's wrap, a stalled
service, a joint-order swap, a teleport with a consistent dq. In-process loop with a
scripted arm, as tests/test_redteam_s17_state.py."""

from __future__ import annotations

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge import service as svc
from meshimp.bridge.service import DQ_FACTOR, Q_MARGIN, STEP_SLACK, Lifecycle
from tests.test_redteam_s17_state import LIMITS, Q0, SLOW, _active, _step, _with
from tests.test_service import RATE

PERIOD = 1.0 / RATE


def _bound(joint: int, periods: int = 1) -> float:
    """The step bound of ``joint`` (1-based) over ``periods`` periods."""
    return DQ_FACTOR * LIMITS.dq_max[joint - 1] * periods * PERIOD + STEP_SLACK


def test_a_glitch_on_every_other_state_faults() -> None:
    """A drive whose every other state is a glitch (CRC-valid, 1 rad off): no run of
    refused states ever reaches ``missed_cycles``, so before, the loop ran ACTIVE for
    ever on half the states, torque from a source that lies half the time. A CRC-valid
    state that is no state of the arm is the drive's fault, not the link's: cycles
    without a valid state outnumbering one in three FAULT (the loss budget), naming
    the refusal."""
    loop, arm, ctl = _active()
    glitch = _with(Q0, 4, 0.7)
    for _ in range(500):  # (the loss budget's room, LOSS_BUDGET, at one cycle in two)
        _step(loop, arm)
        _step(loop, arm, glitch)
        if loop.state is Lifecycle.FAULT:
            break
    assert loop.state is Lifecycle.FAULT, loop.status
    reason = str(loop.status.last_fault)
    assert "implausible" in reason and "joint 4 " in reason, reason


def test_a_glitch_every_third_state_rides_through() -> None:
    """The counterpart: one refused state in three (a noisy encoder's rare glitch) is
    within the budget, control goes on."""
    loop, arm, _ = _active(wait_factor=SLOW)
    glitch = _with(Q0, 4, 0.7)
    for _ in range(60):
        assert _step(loop, arm) and _step(loop, arm)
        assert _step(loop, arm, glitch) == []
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible == 60, loop.status


def test_a_drift_just_under_the_step_bound_is_refused_over_the_anchor_s_time() -> None:
    """q of joint 2 walks up by 0.95 of the one-period step bound each state (30 rad/s
    at 3 kHz, each step legal: an encoder running away, the controller following a
    false q). Before, every state was taken until the range refused one past q_max +
    Q_MARGIN, 1.6 rad on; the anchor's bound over the states' time refuses the second,
    and the run FAULTs naming the drift (red team helper-85)."""
    loop, arm, _ = _active(wait_factor=SLOW)
    step, q, taken = 0.95 * _bound(2), Q0.copy(), 0
    while loop.state is Lifecycle.ACTIVE and q[1] < 3.0:
        q[1] += step
        taken += bool(_step(loop, arm, q))
    assert taken <= 1, taken
    reason = str(loop.status.last_fault)
    assert loop.state is Lifecycle.FAULT and "implausible state" in reason, reason
    assert "joint 2 " in reason, reason


@pytest.mark.parametrize(("past", "ok"), [(-1e-5, True), (2e-5, False)])
def test_q_at_the_margin(past: float, ok: bool) -> None:
    """At q_max + Q_MARGIN (within the wire's quantum, 0.48 urad) accepted, past it
    refused: no off-by-one in the range's comparison."""
    loop, arm, _ = _active(wait_factor=SLOW)
    q = Q0.copy()
    target = LIMITS.q_max[1] + Q_MARGIN + past
    while q[1] < target:
        q[1] = min(q[1] + 0.9 * (_bound(2) - STEP_SLACK), target)  # (at 0.9 x the rate)
        answered = _step(loop, arm, q)
    assert bool(answered) is ok, loop.status


def test_the_step_over_the_seq_wrap_counts_the_gap_across_it() -> None:
    """Seq 254 accepted, then 1 (255 and 0 lost: a gap of 3 periods): a move of 2.5
    periods at the step rate (+ 0.9 of the slack) is beyond one period's bound and
    within three's; then seq 3 (two periods) by 1.5 two-period bounds is refused."""
    loop, arm, _ = _active(wait_factor=SLOW, missed_cycles=5)
    while arm.seq < 255:  # (up to seq 254, every state controlled)
        assert _step(loop, arm), loop.status
    arm.seq = 257  # (seq 1)
    q = _with(Q0, 4, Q0[3] + 2.5 * (_bound(4) - STEP_SLACK) + 0.9 * STEP_SLACK)
    assert q[3] - Q0[3] > _bound(4)
    assert _step(loop, arm, q), loop.status
    arm.seq = 259 + 256  # (seq 3 after 1: two periods)
    q2 = _with(q, 4, q[3] + 1.5 * _bound(4, 2))
    assert _step(loop, arm, q2) == [] and loop.status.implausible == 1, loop.status


def test_a_stalled_service_does_not_widen_the_step_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    """The service stalls (descheduled, a GC pause) for just under SEQ_AMBIGUOUS periods
    while a lockstep arm waits: its next state is one period on (seq gap 1), and the arm
    moved one period's worth. Before, the step was checked over the wall-clock time (the
    longer of the two), so a glitch of 0.15 rad after a 40 ms stall was taken (bound
    0.186 rad) and controlled. The seq is the arm's clock: only its gap counts."""
    loop, arm, _ = _active(wait_factor=SLOW)
    assert _step(loop, arm)
    real, stall = svc._now, 0.9 * svc.SEQ_AMBIGUOUS * PERIOD
    monkeypatch.setattr(svc, "_now", lambda: real() + stall)
    jumped = _with(Q0, 4, Q0[3] + 0.15)
    assert _step(loop, arm, jumped) == [], loop.status
    assert loop.status.implausible == 1 and "joint 4 " in str(loop._refused), loop.status


def test_a_first_state_after_reset_far_from_the_last_is_taken() -> None:
    """After a FAULT and reset the arm may be anywhere in range: the first state is a
    first one (no reference), controlled after enable."""
    loop, arm, _ = _active()
    for _ in range(3):
        _step(loop, arm, _with(Q0, 1, 3.5))
    assert loop.state is Lifecycle.FAULT
    loop.reset()
    loop.enable()
    far = _with(Q0, 1, -2.5)
    for _ in range(3):
        _step(loop, arm, far)
    assert loop.state is Lifecycle.ACTIVE and _step(loop, arm, far), loop.status


def test_a_joint_swap_is_refused_by_the_step_when_the_values_differ() -> None:
    """Joints 2 and 4 swapped in the frame (both in range: 1.7 is within joint 2's
    +-2.09): the range cannot see it; the step does (1.2 rad each). Equal values are
    indistinguishable, which is harmless: the state is the same."""
    loop, arm, _ = _active()
    swapped = Q0.copy()
    swapped[[1, 3]] = Q0[[3, 1]]
    assert _step(loop, arm, swapped) == [] and loop.status.implausible == 1, loop.status


def test_a_teleport_with_a_consistent_dq_is_refused() -> None:
    """q jumps 0.5 rad while dq claims the velocity limit (consistent with a motion, not
    with this one): the step is checked on q, whatever dq says."""
    loop, arm, _ = _active()
    dq = _with(np.zeros(7), 4, LIMITS.dq_max[3])
    assert _step(loop, arm, _with(Q0, 4, Q0[3] + 0.5), dq=dq) == [], loop.status
    assert loop.status.implausible == 1, loop.status


@pytest.mark.parametrize("field", range(3), ids=["q", "dq", "tau"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_in_any_field_are_refused(field: int, value: float) -> None:
    """The wire's fixed point carries no NaN or inf (decode_state gives integers times a
    quantum), so the check is the last line for another decoder: each joint of q, dq and
    tau in turn, with and without the step, refused and not taken as the reference."""
    bounds = svc._bounds(LIMITS)
    bounds[svc._Q_REF] = bounds[svc._Q_ANCHOR] = Q0
    for j in range(7):
        for dt in (-1.0, PERIOD):
            arrays = [Q0.copy(), np.zeros(7), np.zeros(7)]
            arrays[field][j] = value
            assert svc._implausible(*arrays, bounds, dt, dt) >= 0, (field, j, dt)
            assert np.array_equal(bounds[svc._Q_REF], Q0)


def test_a_seq_gap_of_200_with_a_legal_move_faults_on_the_silence(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A real-time arm's next state 200 periods on (past SEQ_AMBIGUOUS: the 8-bit seq
    cannot tell 200 from 456), q moved as far as 200 periods allow: the silence is
    counted by the clock, ACTIVE FAULTs on it before the state is taken: its answer is
    the FAULT's (zero torque, no enable flag)."""
    loop, arm, _ = _active()
    real = svc._now
    monkeypatch.setattr(svc, "_now", lambda: real() + 200 * PERIOD)
    arm.seq += 199
    moved = _with(Q0, 4, Q0[3] + 0.9 * 200 * (_bound(4) - STEP_SLACK))
    arm.send(moved)
    loop.run_cycle()
    torques = [a for fid, a in arm.answers() if fid == P.TORQUE_ID]
    assert loop.state is Lifecycle.FAULT and "no state for" in str(loop.status.last_fault)
    assert torques and all(
        a.flags == 0 and not np.any(a.tau)  # type: ignore[attr-defined]
        for a in torques
    ), torques


# -- meshimp mesh prepare: pinched fills and the rim (geometry/prepare.py) ---------------

MM = 1e-3


def _cells(V: np.ndarray, F: np.ndarray, cells: list[tuple[int, int]], e: float) -> np.ndarray:
    """Faces of F whose centroid lies in grid cell (i, j) of edge ``e``, for each cell."""
    c = V[F].mean(axis=1)[:, :2] // e
    return np.isin(c[:, 0] * 1000 + c[:, 1], [i * 1000 + j for i, j in cells])


def test_a_hole_pinched_at_two_vertices_is_filled() -> None:
    """Three grid cells on a diagonal dropped (each touching the next at one corner): one
    outline passing two points twice, cut into three loops, filled to the intact area."""
    from meshimp.geometry.prepare import Options, prepare
    from tests.test_redteam_s17_prepare import _area, _check_disk, _pinched_at, _plane

    V, F = _plane()
    e = 0.06 / 24
    Fh = F[~_cells(V, F, [(10, 10), (11, 11), (12, 12)], e)]
    assert len(_pinched_at(Fh, len(V))) == 2
    out = prepare(V, Fh, "plane", Options(smooth_iterations=0))
    assert out.report["holes"]["left"] == [], out.report["holes"]
    _check_disk(out.V, out.F)
    assert _area(out.V, out.F) == pytest.approx(_area(V, F), rel=1e-9)


@pytest.mark.parametrize("faces", [1, 2, 4])
def test_a_tiny_mesh_is_prepared_or_refused_in_one_line(faces: int) -> None:
    """A scan of one, two or four faces (a crop that caught a corner): either a surface
    or a PrepareError, never another exception."""
    from meshimp.geometry.prepare import Options, PrepareError, prepare

    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 0.0]]) * 5 * MM
    F = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])[:faces]
    try:
        out = prepare(V, F, "tiny", Options())
    except PrepareError as exc:
        assert "\n" not in str(exc) and "tiny" in str(exc), exc
    else:
        assert len(out.F) >= 1 and np.all(np.isfinite(out.V))


def test_a_needle_corner_on_the_rim_is_kept() -> None:
    """A thin triangle off the plane's edge (its tip angle about 2.4 degrees, 60 mm
    long): the rim's corner at the tip is held through remesh, decimation and
    smoothing (a vertex within a tenth of an edge of it), and the surface a disk."""
    from meshimp.geometry.prepare import Options, PrepareError, prepare
    from tests.test_redteam_s17_prepare import _check_disk, _plane

    V, F = _plane()
    a = int(np.argmin(np.linalg.norm(V[:, :2] - [0.03, 0.0], axis=1)))
    b = int(np.argmin(np.linalg.norm(V[:, :2] - [0.0325, 0.0], axis=1)))
    tip = np.array([0.03125, -0.06, 0.0])
    V2 = np.vstack([V, tip])
    tri = np.array([[b, a, len(V)]])
    # (wound as the plane's faces at that edge)
    f = F[(F == a).any(axis=1) & (F == b).any(axis=1)][0]
    ia = list(f).index(a)
    if f[(ia + 1) % 3] == b:
        tri = tri[:, ::-1]
    F2 = np.vstack([F, tri])
    try:
        out = prepare(V2, F2, "needle", Options())
    except PrepareError as exc:
        assert "\n" not in str(exc), exc
        return
    _check_disk(out.V, out.F)
    assert np.linalg.norm(out.V - tip, axis=1).min() < 0.25 * MM


@pytest.mark.parametrize("radius", [8 * MM, 10 * MM, 15 * MM])
def test_a_rim_pinched_hole_under_a_roi_centred_at_the_pinch_is_filled(radius: float) -> None:
    """A 10 mm dropout touching the scan's rim at one vertex, the ROI centred on that
    very vertex (so the ROI's own boundary runs through the fill and along the rim):
    filled once, the ROI one disk, its area within a face or two of the intact plane's
    same ROI (2.5 mm edges: the disk is cut by faces)."""
    from meshimp.geometry.prepare import Options, prepare
    from tests.test_redteam_s17_prepare import _area, _check_disk, _lobe, _plane, _vertex

    V, F = _plane()
    v = _vertex(V, (0.0325, 0.0))
    Fh = F[~_lobe(V, F, V[v] + [0.0, 5 * MM, 0.0], 5 * MM)]
    o = Options(roi_center=tuple(V[v]), roi_radius=radius, smooth_iterations=0)
    out, intact = prepare(V, Fh, "rim", o), prepare(V, F, "rim", o)
    assert out.report["holes"]["filled"] == 1 and out.report["holes"]["left"] == []
    _check_disk(out.V, out.F)
    assert abs(_area(out.V, out.F) - _area(intact.V, intact.F)) <= 2 * 3.2 * MM**2


# -- the enable's own pause (bridge/service.py) -------------------------------------------


def _inactive_streaming(monkeypatch: pytest.MonkeyPatch, pause: float):  # type: ignore[no-untyped-def]
    """A loop INACTIVE on a stream of good states, whose enable()'s collection takes
    ``pause`` s (the clock advanced by it: a full collection of the service's heap took
    about 100 ms, docs/benchmarks-log.md)."""
    from meshimp.bridge.inproc import InprocTransport
    from meshimp.bridge.service import ServiceLoop, WatchdogLimits
    from tests.test_redteam_s17_state import Arm
    from tests.test_service import FixedTorque

    offset = [0.0]
    real = svc._now
    monkeypatch.setattr(svc, "_now", lambda: real() + offset[0])
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits(), state_limits=LIMITS)  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    for _ in range(5):
        arm.send()
        loop.run_cycle()
    arm.answers()

    def collect() -> None:
        offset[0] += pause

    monkeypatch.setattr(svc.gc, "collect", collect)
    monkeypatch.setattr(svc.gc, "freeze", lambda: None)
    return loop, arm


def test_the_enable_s_collection_does_not_void_the_step_check(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """enable() collects the heap in the loop (about 100 ms), past SEQ_AMBIGUOUS periods
    (43 ms at 3 kHz): before, the clock counted that pause as the arm's silence, so the
    first state of the handshake had no reference and was taken whatever it was (a
    joint 0.7 rad off, stuck: the arm enabled and controlled on it). The pause is the
    service's: the step is checked over it (the arm may have moved that long), so a
    jump beyond it is refused and the handshake waits for a plausible state."""
    loop, arm = _inactive_streaming(monkeypatch, 0.1)
    loop.enable()
    stuck = _with(Q0, 6, 0.2)
    assert _step(loop, arm, stuck) == [] and loop.status.implausible == 1, loop.status
    assert loop.state is Lifecycle.INACTIVE
    for _ in range(3):
        _step(loop, arm)
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible == 1, loop.status


def test_a_stuck_joint_during_the_enable_handshake_is_never_enabled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The stuck joint held for longer than ``missed_cycles`` states: the run of refused
    states dropped the reference (the rule for a long silence), the next copy of the
    same wrong value was taken as a first state and the arm enabled and controlled on
    it. A run of refused states is no silence: the handshake keeps refusing it, and no
    answer carries the enable flag."""
    loop, arm = _inactive_streaming(monkeypatch, 0.1)
    loop.enable()
    stuck = _with(Q0, 6, 0.2)
    for _ in range(4 * loop.limits.missed_cycles):
        arm.send(stuck)
        loop.run_cycle()
        for fid, answer in arm.answers():
            assert fid != P.TORQUE_ID or not answer.flags & P.FLAG_ENABLE, answer  # type: ignore[attr-defined]
    assert loop.state is not Lifecycle.ACTIVE
    assert loop.status.implausible == 4 * loop.limits.missed_cycles, loop.status
    clock = [svc._now()]  # the arm streams on at the rate: no silence, every state refused
    monkeypatch.setattr(svc, "_now", lambda: clock[0])
    for _ in range(int(1.5 * loop.limits.enable_timeout * RATE)):
        clock[0] += 1.0 / RATE
        arm.send(stuck)
        loop.run_cycle()
    assert loop.state is Lifecycle.INACTIVE and loop.status.timeouts == 0, loop.status
    assert "every state from the arm refused (implausible state" in str(loop.status.last_fault)


def test_a_move_within_the_enable_s_pause_is_accepted(monkeypatch: pytest.MonkeyPatch) -> None:
    """The counterpart: a real-time arm that moved during the 100 ms pause, 0.3 rad on
    joint 4 (bound 2 x 2.2 rad/s x 0.1 s), is taken and enabled."""
    loop, arm = _inactive_streaming(monkeypatch, 0.1)
    loop.enable()
    moved = _with(Q0, 4, Q0[3] + 0.3)
    for _ in range(3):
        _step(loop, arm, moved)
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible == 0, loop.status


def test_a_seq_skip_does_not_buy_a_jump_torque() -> None:
    """A drive that skips its seq by 100 with a jump that 100 periods would allow: the
    wider bound admits the state, but the gap is 99 missed cycles, a FAULT before the
    answer: zero torque, no enable flag, the controller not run on it."""
    loop, arm, ctl = _active()
    calls = ctl.calls
    arm.seq += 99
    jumped = _with(Q0, 4, Q0[3] + 0.9 * 100 * (_bound(4) - STEP_SLACK))
    arm.send(jumped)
    loop.run_cycle()
    torques = [a for fid, a in arm.answers() if fid == P.TORQUE_ID]
    assert loop.state is Lifecycle.FAULT and "missing" in str(loop.status.last_fault)
    assert ctl.calls == calls and all(a.flags == 0 and not np.any(a.tau) for a in torques)  # type: ignore[attr-defined]


def test_a_model_with_an_unlimited_joint_checks_the_others() -> None:
    """A robot model whose hinge has no range (pinocchio reads it as -inf..inf, a
    continuous joint): the loop was refused with a ValueError out of ``meshimp run`` (a
    traceback). The joint's range checks nothing; its step, velocity and torque, and
    every other joint's range, are checked."""
    from meshimp.bridge.inproc import InprocTransport
    from meshimp.bridge.service import ServiceLoop
    from tests.test_redteam_s17_state import Arm
    from tests.test_service import FixedTorque

    lo, hi = LIMITS.q_min.copy(), LIMITS.q_max.copy()
    lo[6], hi[6] = -np.inf, np.inf
    ours, theirs = InprocTransport.pair()
    limits = LIMITS._replace(q_min=lo, q_max=hi)
    loop = ServiceLoop(ours, FixedTorque(), RATE, state_limits=limits)  # type: ignore[arg-type]
    loop.configure()
    arm = Arm(theirs)
    assert _step(loop, arm, _with(Q0, 7, 3.9))  # beyond joint 7's old range: taken
    assert not _step(loop, arm, _with(_with(Q0, 7, 3.9), 1, 3.9))  # joint 1's still holds
    assert loop.status.implausible == 1
