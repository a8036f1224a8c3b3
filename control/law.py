"""The impedance law after the rigid-body terms, as one compiled kernel (see
``control.controller``), and the seed's Cartesian baseline (eq. 24, ``cartesian_step``)
on the same operational-space factors.

Small linear algebra through numpy pays a Python call per operation, and even inside
numba each LAPACK call copies its operands and allocates; a dozen of them per cycle
would take much of the controller's budget. The law here needs one Cholesky factor of M
and one of the task-space inverse inertia, two triangular inverses and one symmetric
eigen-solve, all written out as plain loops on at most 7x7, and so are the products
(numba's @ calls BLAS). What that buys is mostly the cost of a cycle that finds its
caches cold, after the host ran something else on the core: LAPACK's and BLAS's code
has to be fetched again, a few loops do not (measurements: docs/derivations.md,
"Implementation notes"). A matrix that is not positive definite (J rank-deficient at a
singularity) gives NaN, which the step reports as a fault instead of a torque.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from meshimp.control.robot import RateTerms, RigidBodyTerms, tool_kinematics
from meshimp.control.task import TaskBuffers, TaskFrame, task_coordinates
from meshimp.geometry.bvh import Fields

D_INDEX = 2
ROLL_INDEX = 5
Float = NDArray[np.float64]
Inertia = tuple[Float, Float, Float, Float]  # task_inertia's W_M, X, D, Lambda


class LawParams(NamedTuple):
    """The gains as the law's kernel reads them (``control.controller.Gains``, built once
    by the law; passed as the plain tuple of its fields, ``geometry.bvh.Fields``).

    zeta: damping ratio of the double-diagonalization design.
    free_damping: damping on coordinates with zero stiffness.
    d_max: the distance bound (m), beyond which the distance spring is linear.
    d_setpoint_max: d_max less the margin (m): the commanded d is clamped to
        [-d_setpoint_max, d_setpoint_max] and its rate is 0 where clamped.
    fade_width: the band beyond d_max where the s and orientation springs fade (m).
    tank_max: the fade's energy tank's capacity (J): ``fade_tank``.
    dt: the control period (s), for the energy the damping takes out.
    k_null, d_null, q_null: (n,) posture stiffness, damping and target.
    f_coulomb, f_viscous: (n,) the joint friction feed-forward's Coulomb (Nm) and viscous
        (Nm s/rad) torques, zero for none (``friction_feedforward``).
    v_smooth: the speed (rad/s) over which the Coulomb feed-forward turns (tanh).
    tracking_window: the tracking feed-forward's difference step h (s), 0 for none
        (``tracking_force``).
    tracking_force_max, tracking_torque_max: its bound on the force (N) and the torque
        (Nm) it puts on the tool (``tracking_force``).
    """

    zeta: float
    free_damping: float
    d_max: float
    d_setpoint_max: float
    fade_width: float
    tank_max: float
    dt: float
    k_null: NDArray[np.float64]
    d_null: NDArray[np.float64]
    q_null: NDArray[np.float64]
    f_coulomb: NDArray[np.float64]
    f_viscous: NDArray[np.float64]
    v_smooth: float
    tracking_window: float
    tracking_force_max: float
    tracking_torque_max: float


class RateBuffers(NamedTuple):
    """What ``control_step`` writes for the tracking feed-forward (``tracking_force``).

    ahead, behind: the fields of ``control.task.TaskBuffers`` at the tool poses
    ``pose_ahead`` and ``pose_behind`` (4, 3), the arm at q + h dq and q - h dq.
    force: (m,) this cycle's feed-forward task force (zeros when the set-point rests).
    wrench: (6,) the wrench that force puts on the tool, J_task^T force (N, Nm; base
        frame), bounded and faded as it acts: for telemetry (``bridge.telemetry``).
    """

    ahead: Fields
    behind: Fields
    pose_ahead: NDArray[np.float64]
    pose_behind: NDArray[np.float64]
    force: NDArray[np.float64]
    wrench: NDArray[np.float64]


class StepBuffers(NamedTuple):
    """What ``control_step`` writes besides the torque, preallocated by the law.

    task: the fields of the task's ``control.task.TaskBuffers`` (surface point, rho, J).
    setpoint: (5, m) the cycle's set-point rows rho_d, rho_dot_d, k, f_ff, rho_ddot_d
        (d and its rates clamped: ``clamp_distance``).
    pose: (4, 3) the tool pose, rows 0-2 R, row 3 p.
    fade: (4,) the fade's state: alpha and the tank's energy (J) in use, then this
        cycle's new ones, taken by ``control_step`` when its torque is finite; alpha
        NaN: none yet (the next cycle starts with alpha(d) and a full tank).
    rates: the fields of ``RateBuffers``.
    """

    task: Fields
    setpoint: NDArray[np.float64]
    pose: NDArray[np.float64]
    fade: NDArray[np.float64]
    rates: Fields


# faults of control_step, as its negative return values
FAULTS = {
    -1: "non-finite joint state",
    -2: "task: non-finite tool pose",
    -3: "non-finite torque",
    -4: "set-point of the wrong length",
}


# compiled at import (explicit signature): the controller asks it every cycle before any
# mode runs, where numpy's `q @ q + dq @ dq` would go through BLAS (docs/derivations.md,
# "Implementation notes")
@numba.njit(numba.boolean(numba.float64[:], numba.float64[:]), cache=True)
def finite_state(  # pragma: no cover - compiled
    q: NDArray[np.float64], dq: NDArray[np.float64]
) -> bool:
    """Whether every q and dq is a finite number."""
    for i in range(q.shape[0]):
        if not math.isfinite(q[i]):
            return False
    for i in range(dq.shape[0]):
        if not math.isfinite(dq[i]):
            return False
    return True


@numba.njit(cache=True)
def fade(x: float) -> float:  # pragma: no cover - compiled
    """alpha(x) = 1 - (3x^2 - 2x^3) on [0, 1], 1 below, 0 above (C1 at both ends)."""
    if x <= 0.0:
        return 1.0
    if x >= 1.0:
        return 0.0
    return 1.0 - x * x * (3.0 - 2.0 * x)


# the share of the damping's dissipation, estimated as this cycle's rho_dot^T D rho_dot dt,
# that refills the fade's tank: the estimate can exceed what the force held over one
# period takes out, where the velocity changes within the period (with all of it, the
# energy balance test in tests/test_controller.py gained up to 1.4 mJ in a cycle)
TANK_REFILL = 0.5


@numba.njit(cache=True)
def fade_tank(  # pragma: no cover - compiled
    state: NDArray[np.float64], target: float, v_r: float, tank_max: float
) -> float:
    """The alpha this cycle's springs use, and the tank's energy, into ``state[2:4]``.

    alpha V_r is stored energy: lowering alpha (leaving d_max) puts the energy it lets
    go into the tank, raising it (coming back) takes (delta alpha) V_r out of it, and
    alpha rises only as far as the tank pays; ``TANK_REFILL`` of the damping's
    dissipation refills the tank (``impedance_torque``) up to ``tank_max``. So the fade
    adds no energy that it did not take before (docs/derivations.md, "Beyond d_max").
    """
    a, tank = float(state[0]), float(state[1])
    if not math.isfinite(a):  # the first cycle: the storage starts at alpha(d) V_r
        a, tank = target, tank_max
    if target <= a:
        tank = min(tank + (a - target) * v_r, tank_max)
        a = target
    elif (target - a) * v_r <= tank:
        tank -= (target - a) * v_r
        a = target
    else:  # (v_r > 0 here)
        a += tank / v_r
        tank = 0.0
    state[2], state[3] = a, tank
    return a


PIVOT_MIN = 1e-12  # a condition number past 1e12 is a singular matrix in doubles


@numba.njit(cache=True)
def cholesky(A: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover - compiled
    """Lower L with A = L L^T, reading only the upper triangle of the SPD ``A`` (n, n)
    (pinocchio's crba fills only that one). NaN entries if A is not positive definite,
    numerically: a pivot below ``PIVOT_MIN`` of its diagonal entry is rounding of a zero
    (two equal Jacobian rows leave one of either sign, ulps of the diagonal)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = math.sqrt(s) if s > PIVOT_MIN * A[j, j] and s > 0.0 else math.nan
        for i in range(j + 1, n):
            s = A[j, i]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return L


@numba.njit(cache=True)
def lower_inverse(L: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover
    """W = L^-1 for lower-triangular L (forward substitution on the identity)."""
    n = L.shape[0]
    W = np.zeros((n, n))
    for i in range(n):
        W[i, i] = 1.0 / L[i, i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s += L[i, k] * W[k, j]
            W[i, j] = -s * W[i, i]
    return W


@numba.njit(cache=True)
def matmul(  # pragma: no cover - compiled
    A: NDArray[np.float64], B: NDArray[np.float64]
) -> NDArray[np.float64]:
    """A @ B for small matrices (see the module docstring for why not BLAS)."""
    n, r = A.shape
    C = np.zeros((n, B.shape[1]))
    for i in range(n):
        for k in range(r):
            a = A[i, k]
            for j in range(B.shape[1]):
                C[i, j] += a * B[k, j]
    return C


@numba.njit(cache=True)
def matvec(  # pragma: no cover - compiled
    A: NDArray[np.float64], x: NDArray[np.float64]
) -> NDArray[np.float64]:
    """A @ x for a small matrix, as ``matmul``."""
    y = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        for k in range(A.shape[1]):
            y[i] += A[i, k] * x[k]
    return y


# Jacobi converges quadratically, in a handful of sweeps on the damping design's
# matrices (docs/derivations.md, "Implementation notes"); the cap only bounds a
# pathological input
JACOBI_SWEEPS = 30


@numba.njit(cache=True)
def symmetric_eigen(  # pragma: no cover - compiled
    S: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(w, U) with S = U diag(w) U^T, U orthonormal, for a small symmetric ``S``
    (cyclic Jacobi; eigenvalues unsorted). Reads the full matrix.

    Each rotation zeroes A[p, q] with the smaller of the two angles (the classical
    Jacobi method, Golub & Van Loan sec. 8.5); sweeps stop when the off-diagonal part
    is below 1e-16 of the diagonal in Frobenius norm, which leaves eigen-pairs accurate
    to round-off relative to |S|.
    """
    m = S.shape[0]
    A = S.copy()
    U = np.eye(m)
    for _ in range(JACOBI_SWEEPS):
        off = 0.0
        diag = 0.0
        for p in range(m):
            diag += A[p, p] * A[p, p]
            for q in range(p + 1, m):
                off += A[p, q] * A[p, q]
        if off <= 1e-32 * diag or off == 0.0:
            break
        for p in range(m - 1):
            for q in range(p + 1, m):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = 0.5 * (A[q, q] - A[p, p]) / apq
                if abs(theta) > 1e150:  # theta^2 would overflow: t ~ 1 / (2 theta)
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(m):  # A <- A P, U <- U P
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                    ukp, ukq = U[k, p], U[k, q]
                    U[k, p] = c * ukp - s * ukq
                    U[k, q] = s * ukp + c * ukq
                for k in range(m):  # A <- P^T A
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
    w = np.empty(m)
    for i in range(m):
        w[i] = A[i, i]
    return w, U


@numba.njit(cache=True)
def damping_design(  # pragma: no cover - compiled
    A: NDArray[np.float64], k: NDArray[np.float64], zeta: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Double diagonalization (seed ref. 19) from the inverse task inertia A = J M^-1 J^T.

    Returns (D, Lambda): Lambda = A^-1 and D = Q diag(2 zeta sqrt(k0)) Q^T, where
    Lambda = Q Q^T and diag(k) = Q diag(k0) Q^T. With A = L L^T and W = L^-1,
    L^T diag(k) L = U diag(k0) U^T gives Q = W^T U, so D = W^T (U C U^T) W and
    Lambda = W^T W: no explicit inverse of A. Zero stiffnesses give zero damping (the
    caller adds its own there). Reads only the upper triangle of A. If A is not positive
    definite, both come back NaN.
    """
    m = A.shape[0]
    L = cholesky(A)
    W = lower_inverse(L)
    if not (np.all(np.isfinite(L)) and np.all(np.isfinite(W))):
        # A is not positive definite (a singular J): NaN, not LAPACK's exception
        nan = np.full((m, m), np.nan)
        return nan, nan.copy()
    S = matmul(L.T * k, L)
    k0, U = symmetric_eigen(0.5 * (S + S.T))
    c = np.empty(m)
    for i in range(m):
        c[i] = 2.0 * zeta * math.sqrt(max(k0[i], 0.0))
    Y = matmul(U * c, U.T)
    return matmul(matmul(W.T, Y), W), matmul(W.T, W)


@numba.njit(cache=True)
def impedance_torque(  # pragma: no cover - compiled
    J_task: NDArray[np.float64],
    J_x: NDArray[np.float64],
    M: NDArray[np.float64],
    g: NDArray[np.float64],
    q: NDArray[np.float64],
    dq: NDArray[np.float64],
    rho: NDArray[np.float64],
    setpoint: NDArray[np.float64],
    params: Fields,
    fade_state: NDArray[np.float64],
    tracking: tuple[bool, Float, Float, Float, Float],
    tau: NDArray[np.float64],
) -> None:
    """tau = g + J^T F + (I - J^T Jbar^T) tau_null, written into ``tau`` (n,).

    J_task (m, 6) and rho (m,) from the task, J_x (6, n) the tool Jacobian, M (n, n)
    (only its upper triangle is read: pinocchio's crba fills no more), g (n,) gravity.
    ``setpoint`` (4, m) as ``StepBuffers.setpoint``, its d already clamped
    (``clamp_distance``); its last row is a feed-forward task force (the seed's mesh_ff
    baseline, III-B2). ``params``: the fields of ``LawParams``; ``fade_state`` as
    ``StepBuffers.fade`` (this cycle's new alpha and tank written to its last two).
    ``tracking``: (on, C, J_rate, force, wrench) for the tracking feed-forward: whether
    to add it, the Coriolis matrix C (n, n), the task Jacobian's rate along the motion
    J_rate (m, n), the (m,) array that receives the feed-forward force
    (``tracking_force``) and the (6,) one that receives its wrench on the tool.

    J = J_task J_x; the operational-space factors and the nullspace projection:
    ``task_inertia``, ``task_torque``.
    """
    rho_d, rho_dot_d, k, f_ff = setpoint[0], setpoint[1], setpoint[2], setpoint[3]
    gains = LawParams(*params)
    m = rho.shape[0]
    J = matmul(J_task, J_x)  # (m, n)
    inertia = task_inertia(J, M, k, gains.zeta)
    D = inertia[2]
    for i in range(m):
        if k[i] == 0.0:
            D[i, i] += gains.free_damping

    err = rho_d - rho
    if m > ROLL_INDEX:
        err[ROLL_INDEX] = math.atan2(math.sin(err[ROLL_INDEX]), math.cos(err[ROLL_INDEX]))
    d, d_max = rho[D_INDEX], gains.d_max
    v_r = 0.0  # the energy of the springs that fade
    for i in range(m):
        if i != D_INDEX:
            v_r += 0.5 * k[i] * err[i] * err[i]
    target = fade((abs(d) - d_max) / gains.fade_width)
    alpha = fade_tank(fade_state, target, v_r, gains.tank_max)
    F = alpha * k * err
    d_sat = min(max(d, -d_max), d_max)
    F[D_INDEX] = k[D_INDEX] * (rho_d[D_INDEX] - d_sat)
    rho_dot = matvec(J, dq)
    F += matvec(D, rho_dot_d - rho_dot) + f_ff
    track, C, J_rate, f_track, w_track = tracking
    if track:
        tracking_force(inertia, J_task, C, J_rate, rho_dot_d, setpoint[4], gains, f_track)
        for i in range(m):
            f_track[i] *= alpha  # faded with the springs beyond d_max
            F[i] += f_track[i]
        w_track[:] = matvec(J_task.T, f_track)
    dissipated = 0.0  # rho_dot^T D rho_dot, part of it into the tank
    for i in range(m):
        for j in range(m):
            dissipated += rho_dot[i] * D[i, j] * rho_dot[j]
    refill = TANK_REFILL * max(dissipated, 0.0) * gains.dt
    fade_state[3] = min(fade_state[3] + refill, gains.tank_max)
    tau0 = gains.k_null * (gains.q_null - q) - gains.d_null * dq
    task_torque(J, inertia, F, g, tau0, tau)


@numba.njit(cache=True)
def tracking_force(  # pragma: no cover - compiled
    inertia: Inertia,
    J_task: Float,
    C: Float,
    J_rate: Float,
    rho_dot_d: Float,
    rho_ddot_d: Float,
    gains: LawParams,
    out: Float,
) -> None:
    """The tracking impedance's feed-forward (Ott 2008, ch. 3) into ``out`` (m,):
    Lambda rho_ddot_d + mu rho_dot_d, mu = Lambda (J M^-1 C - Jdot) Jbar. With it the
    error e = rho_d - rho obeys Lambda e_ddot + (mu + D) e_dot + K e = -F_ext
    (docs/derivations.md, "Tracking a moving set-point with eq. (20)"). Zero when
    rho_dot_d and rho_ddot_d are.

    The bound is on the wrench it puts on the tool, J_task^T F (the task's coordinates
    are far from orthogonal where the surface curves: an s force of tens of N is mostly
    the torque that turns the tool, balanced by the orientation rows), scaled as a whole
    so that its force is at most ``tracking_force_max`` and its torque at most
    ``tracking_torque_max``: clipping a coordinate alone would leave the others'
    counterpart as a net push.

    ``inertia``: ``task_inertia``'s factors (M^-1 = W_M^T W_M, X = W_M J^T); J_task
    (m, 6) the task Jacobian; C (n, n) the Coriolis matrix at (q, dq); J_rate (m, n)
    Jdot along dq.
    """
    W_M, X, _, Lambda = inertia
    w = matvec(W_M.T, matvec(X, matvec(Lambda, rho_dot_d)))  # Jbar rho_dot_d
    a = rho_ddot_d + matvec(X.T, matvec(W_M, matvec(C, w))) - matvec(J_rate, w)
    f = matvec(Lambda, a)
    wrench = matvec(J_task.T, f)
    force = math.sqrt(wrench[0] ** 2 + wrench[1] ** 2 + wrench[2] ** 2)
    torque = math.sqrt(wrench[3] ** 2 + wrench[4] ** 2 + wrench[5] ** 2)
    scale = 1.0
    if force > gains.tracking_force_max:
        scale = gains.tracking_force_max / force
    if torque * scale > gains.tracking_torque_max:
        scale = gains.tracking_torque_max / torque
    for i in range(out.shape[0]):
        out[i] = scale * f[i]


@numba.njit(cache=True)
def task_inertia(J: Float, M: Float, k: Float, zeta: float) -> Inertia:  # pragma: no cover
    """(W_M, X, D, Lambda) for the task Jacobian J (m, n) and the inertia M (n, n), its
    upper triangle: W_M = L^-1 with M = L L^T, X = W_M J^T, so that J M^-1 J^T = X^T X,
    and ``damping_design``'s D and Lambda for the stiffness k (m,)."""
    W_M = lower_inverse(cholesky(M))
    X = matmul(W_M, J.T)  # (n, m)
    D, Lambda = damping_design(matmul(X.T, X), k, zeta)
    return W_M, X, D, Lambda


@numba.njit(cache=True)
def task_torque(  # pragma: no cover - compiled
    J: Float, inertia: Inertia, F: Float, g: Float, tau0: Float, tau: Float
) -> None:
    """tau = g + J^T F + (I - J^T Jbar^T) tau0 into ``tau`` (n,), tau0 the posture
    impedance, from ``task_inertia``'s factors (F is modified): the nullspace term
    J^T Jbar^T tau0 = J^T Lambda J M^-1 tau0 = J^T Lambda X^T (W_M tau0)."""
    W_M, X, _, Lambda = inertia
    F -= matvec(Lambda, matvec(X.T, matvec(W_M, tau0)))  # the dynamically consistent projection
    tau[:] = g + tau0 + matvec(J.T, F)


@numba.njit(cache=True)
def friction_feedforward(  # pragma: no cover - compiled
    dq: Float, c: Float, v: Float, v_smooth: float, tau: Float
) -> None:
    """tau += c tanh(dq / v_smooth) + v dq, joint by joint: the identified joint friction
    compensated (DLR's arms do, on their joint torque loop). With c and v at most the
    joint's true friction it injects no more power than the friction dissipates, so the
    loop stays passive (docs/derivations.md, "Joint friction compensation"); zero c and v
    add exact zeros (the torque unchanged to the bit)."""
    for i in range(tau.shape[0]):
        tau[i] += c[i] * math.tanh(dq[i] / v_smooth) + v[i] * dq[i]


@numba.njit(cache=True)
def clamp_distance(setpoint: NDArray[np.float64], limit: float) -> None:  # pragma: no cover
    """d_d clamped to [-limit, limit] in the set-point rows (5, m), and its rates with
    it: where the commanded d is beyond the limit the clamped set-point stands still,
    so its rates are 0 (the clamped trajectory's derivative), not the mode's rate, which
    the damping would otherwise track past d_max (docs/derivations.md, "Beyond d_max").
    A NaN d_d stays NaN (the torque is then a fault)."""
    d_d = setpoint[0, D_INDEX]
    if d_d > limit or d_d < -limit:
        setpoint[0, D_INDEX] = limit if d_d > 0.0 else -limit
        setpoint[1, D_INDEX] = 0.0
        setpoint[4, D_INDEX] = 0.0


@numba.njit(cache=True)
def control_step(  # pragma: no cover - compiled
    q: NDArray[np.float64],
    dq: NDArray[np.float64],
    rho_d: NDArray[np.float64],
    rho_dot_d: NDArray[np.float64],
    k: NDArray[np.float64],
    f_ff: NDArray[np.float64],
    rho_ddot_d: NDArray[np.float64],
    hint: int,
    track: bool,
    robot: Fields,
    rates: Fields,
    frame: Fields,
    tree: Fields,
    tables: Fields,
    params: Fields,
    out: Fields,
    tau: NDArray[np.float64],
) -> int:
    """Tool kinematics, task evaluation, impedance law, the tracking feed-forward
    (``tracking_force``) and the joint friction feed-forward (``friction_feedforward``)
    in one native call (the control loop's path), after ``RobotModel.refresh_terms``
    refreshed the rigid-body terms (and ``refresh_rates`` the rates, with ``track``).

    Args:
        q, dq: (n,) the joint state.
        rho_d, rho_dot_d, k, f_ff, rho_ddot_d: (m,) the set-point, stiffness,
            feed-forward force and the set-point's acceleration, copied into ``out``'s
            set-point rows (the caller's arrays stay untouched).
        hint: leaf-order face of last cycle's proxy, or -1.
        track: whether to add the tracking feed-forward (``rates`` refreshed).
        robot, rates, frame, tree, tables, params, out: the fields
            (``geometry.bvh.Fields``) of ``control.robot.RigidBodyTerms``,
            ``control.robot.RateTerms``, ``control.task.TaskFrame``, the surface's
            ``Tree`` and the task's ``SurfaceTables``, ``LawParams`` and ``StepBuffers``.
        tau: (n,) receives the torque.

    Returns:
        The leaf-order proxy face (next cycle's hint), or a negative key of ``FAULTS``.
        The set-point rows of ``out`` are left with d and its rate clamped
        (``clamp_distance``).
    """
    buffers = StepBuffers(*out)
    gains = LawParams(*params)
    setpoint = buffers.setpoint
    m = setpoint.shape[1]
    if not (
        rho_d.shape[0] == rho_dot_d.shape[0] == k.shape[0] == f_ff.shape[0] == m
        and rho_ddot_d.shape[0] == m
    ):
        return -4
    for i in range(m):
        setpoint[0, i] = rho_d[i]
        setpoint[1, i] = rho_dot_d[i]
        setpoint[2, i] = k[i]
        setpoint[3, i] = f_ff[i]
        setpoint[4, i] = rho_ddot_d[i]
    if not finite_state(q, dq):
        return -1
    pose = buffers.pose
    J_x = tool_kinematics(robot, pose)
    face = task_coordinates(pose[3], pose[0:3], frame, tree, tables, hint, buffers.task)
    if face < 0:
        return -2
    clamp_distance(setpoint, gains.d_setpoint_max)
    terms = RigidBodyTerms(*robot)
    task = TaskBuffers(*buffers.task)
    fade_state = buffers.fade
    out_rates = RateBuffers(*buffers.rates)
    out_rates.force[:] = 0.0
    out_rates.wrench[:] = 0.0
    J_rate = np.empty((0, q.shape[0]))  # (none without the feed-forward)
    if track:
        J_rate = task_rate(dq, rates, frame, tree, tables, face, gains.tracking_window, out_rates)
        if J_rate.shape[0] == 0:
            return -2
    tracking = (track, RateTerms(*rates).C, J_rate, out_rates.force, out_rates.wrench)
    impedance_torque(
        task.J, J_x, terms.M, terms.g, q, dq, task.rho, setpoint, params, fade_state, tracking, tau
    )
    friction_feedforward(dq, gains.f_coulomb, gains.f_viscous, gains.v_smooth, tau)
    for i in range(tau.shape[0]):
        if not math.isfinite(tau[i]):
            return -3
    fade_state[0], fade_state[1] = fade_state[2], fade_state[3]
    return face


@numba.njit(cache=True)
def task_rate(  # pragma: no cover - compiled
    dq: Float,
    rates: Fields,
    frame: Fields,
    tree: Fields,
    tables: Fields,
    hint: int,
    h: float,
    out: RateBuffers,
) -> Float:
    """Jdot along dq: (J(q + h dq) - J(q - h dq)) / (2 h), J = J_rho_x J_x (m, n), from
    ``RateTerms``' placements (``RobotModel.refresh_rates``). Within a face it is Jdot to
    O(h^2); where the proxy crosses an edge the orientation rows step (the interpolated
    normal's gradient is constant per face), and the difference spreads Jdot's impulse
    there over 2 h of motion. Returns a (0, n) array for a non-finite pose."""
    rt = RateTerms(*rates)
    ahead = tool_kinematics(rt.ahead, out.pose_ahead)
    behind = tool_kinematics(rt.behind, out.pose_behind)
    pa, pb = out.pose_ahead, out.pose_behind
    fa = task_coordinates(pa[3], pa[0:3], frame, tree, tables, hint, out.ahead)
    fb = task_coordinates(pb[3], pb[0:3], frame, tree, tables, hint, out.behind)
    if fa < 0 or fb < 0:
        return np.empty((0, dq.shape[0]))
    J_a = matmul(TaskBuffers(*out.ahead).J, ahead)
    J_b = matmul(TaskBuffers(*out.behind).J, behind)
    return (J_a - J_b) / (2.0 * h)


# below this rotation angle (rad) exp and log take their series: theta^6 terms are below
# round-off there
SMALL_ANGLE = 1e-3
# past this cosine of the angle (about 172 degrees) log reads the axis from the symmetric
# part of R: the antisymmetric part, 2 sin(theta) u, vanishes towards pi
NEAR_PI_COS = -0.99


@numba.njit(cache=True)
def rotation_log(R: Float) -> Float:  # pragma: no cover - compiled
    """w (3,), |w| <= pi, with R = exp([w]x) for a rotation matrix R (pinocchio's log3)."""
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(th) u
    s = 0.5 * math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    theta = math.atan2(s, c)
    if c > NEAR_PI_COS:
        if theta < SMALL_ANGLE:
            return (0.5 * (1.0 + theta * theta / 6.0)) * v
        return (0.5 * theta / math.sin(theta)) * v
    # (R + R^T) / 2 - c I = (1 - c) u u^T: u from its largest diagonal's column
    i = 0
    for j in range(1, 3):
        if R[j, j] > R[i, i]:
            i = j
    u = np.empty(3)
    u[i] = math.sqrt(max(R[i, i] - c, 0.0) / (1.0 - c))
    for j in range(3):
        if j != i:
            u[j] = 0.5 * (R[i, j] + R[j, i]) / ((1.0 - c) * u[i])
    if u[0] * v[0] + u[1] * v[1] + u[2] * v[2] < 0.0:
        u = -u
    return theta * u


@numba.njit(cache=True)
def rotation_exp(w: Float) -> Float:  # pragma: no cover - compiled
    """R = exp([w]x) (3, 3) (Rodrigues; pinocchio's exp3)."""
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    if th2 < SMALL_ANGLE * SMALL_ANGLE:  # sin(th) / th and (1 - cos(th)) / th^2
        a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    R = np.empty((3, 3))
    for i in range(3):  # (1 - b th^2) I + a [w]x + b w w^T
        for j in range(3):
            R[i, j] = b * w[i] * w[j]
        R[i, i] += 1.0 - b * th2
    R[0, 1] -= a * w[2]
    R[1, 0] += a * w[2]
    R[0, 2] += a * w[1]
    R[2, 0] -= a * w[1]
    R[1, 2] -= a * w[0]
    R[2, 1] += a * w[0]
    return R


@numba.njit(cache=True)
def surface_pose(  # pragma: no cover - compiled
    point: Float, normal: Float, frame: Fields, anchor: Float, a: float, out: Float
) -> None:
    """The probe's pose on the surface, into ``out`` (4, 3) (rows 0-2 R, row 3 p): at
    ``point`` with z along the inward ``normal`` (both (3,), in the surface frame of
    ``frame``, a ``TaskFrame``), x the anchor's x projected onto the tangent plane (the
    roll kept). ``anchor`` (4, 3) is the pose the mode started at, as ``out``; for a < 1
    the pose is blended from it: p0 + a (p - p0), R0 exp(a log(R0^T R)).
    """
    f = TaskFrame(*frame)
    R_bs = f.R_bs
    p = matvec(R_bs, point) + f.p_bs
    z = -matvec(R_bs, normal)
    x0 = anchor[0:3, 0]
    x = x0 - (x0[0] * z[0] + x0[1] * z[1] + x0[2] * z[2]) * z
    x /= math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
    R = np.empty((3, 3))
    R[:, 0], R[:, 1], R[:, 2] = x, y, z
    if a < 1.0:
        R0, p0 = anchor[0:3], anchor[3]
        p = p0 + a * (p - p0)
        R = matmul(R0, rotation_exp(a * rotation_log(matmul(R0.T, R))))
    out[0:3] = R
    out[3] = p


class CartesianParams(NamedTuple):
    """The constants of ``cartesian_step`` (``control.modes.CartesianFeedForward``).

    k: (6,) stiffness (N/m, Nm/rad) along the desired frame's axes, translation first.
    force: the feed-forward force (N) along the desired frame's z, into the surface.
    h: the time step (s) of the finite difference that gives the desired twist.
    anchor: (4, 3) the pose the mode started at (rows 0-2 R, row 3 p).
    desired: (2, 4, 3) receives the desired poses at t and t + h.
    """

    k: Float
    force: float
    h: float
    anchor: Float
    desired: Float


@numba.njit(cache=True)
def cartesian_step(  # pragma: no cover - compiled
    q: Float, dq: Float, targets: Float, blend: Float, hint: int, args: Fields, tau: Float
) -> int:
    """The seed's Cartesian baseline (III-B1, eq. 24) in one native call, after
    ``RobotModel.refresh_terms``: tau = g + J^T [F_d + K (x_d - x) + D (x_dot_d - x_dot)]
    + the posture impedance projected as in ``control_step``, + the joint friction
    feed-forward as there.

    K and the damping are diagonalized in the desired frame R_d (the stiffness is
    diagonal there), so the law runs on that frame's Jacobian blockdiag(R_d, R_d)^T J;
    the damping by double diagonalization (``damping_design``), none added where the
    stiffness is 0.

    Args:
        q, dq: (n,) the joint state.
        targets: (4, 3) rows: the trajectory's surface point and surface normal
            (``SurfaceModel.at_s``, surface frame) at t, then at t + h.
        blend: (2,) the approach's blend (``surface_pose``'s a) at t and t + h.
        hint: as ``control_step``'s.
        args: (robot, frame, tree, tables, params, cartesian, out): as ``control_step``'s,
            and ``cartesian`` the fields of ``CartesianParams``; ``out``'s pose and task
            buffers receive the tool pose and its rho (for telemetry).
        tau: (n,) receives the torque.

    Returns:
        The leaf-order proxy face of the tool (next cycle's hint), or a negative key of
        ``FAULTS``.
    """
    if not finite_state(q, dq):
        return -1
    robot, frame, tree, tables, params, cartesian, out = args
    buffers = StepBuffers(*out)
    rates = RateBuffers(*buffers.rates)
    rates.force[:] = 0.0  # (eq. 24 has no tracking feed-forward)
    rates.wrench[:] = 0.0
    pose = buffers.pose
    J_x = tool_kinematics(robot, pose)
    face = task_coordinates(pose[3], pose[0:3], frame, tree, tables, hint, buffers.task)
    if face < 0:
        return -2
    c = CartesianParams(*cartesian)
    desired = c.desired
    for i in range(2):
        surface_pose(targets[2 * i], targets[2 * i + 1], frame, c.anchor, blend[i], desired[i])
    R_d, p_d = desired[0, 0:3], desired[0, 3]
    R_n, p_n = desired[1, 0:3], desired[1, 3]
    err = np.empty(6)  # x_d - x and the desired twist, in the base frame
    v_d = np.empty(6)
    err[0:3] = p_d - pose[3]
    err[3:6] = rotation_log(matmul(R_d, pose[0:3].T))
    v_d[0:3] = (p_n - p_d) / c.h
    v_d[3:6] = rotation_log(matmul(R_n, R_d.T)) / c.h
    Rt = np.zeros((6, 6))  # blockdiag(R_d, R_d)^T: base frame to desired frame
    Rt[0:3, 0:3] = R_d.T
    Rt[3:6, 3:6] = R_d.T
    J = matmul(Rt, J_x)
    gains = LawParams(*params)
    terms = RigidBodyTerms(*robot)
    inertia = task_inertia(J, terms.M, c.k, gains.zeta)
    F = c.k * matvec(Rt, err) + matvec(inertia[2], matvec(Rt, v_d) - matvec(J, dq))
    F[2] += c.force
    tau0 = gains.k_null * (gains.q_null - q) - gains.d_null * dq
    task_torque(J, inertia, F, terms.g, tau0, tau)
    friction_feedforward(dq, gains.f_coulomb, gains.f_viscous, gains.v_smooth, tau)
    for i in range(tau.shape[0]):
        if not math.isfinite(tau[i]):
            return -3
    return face
