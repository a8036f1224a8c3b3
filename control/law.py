"""The impedance law after kinematics, as one compiled kernel (see ``control.controller``).

Six-by-six linear algebra through numpy costs 1-7 us a call from Python; a dozen of them
per cycle would take the controller budget. Here they run in one native call.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from control.task import evaluate_base

D_INDEX = 2
ROLL_INDEX = 5


@numba.njit(cache=True)
def fade(x: float) -> float:  # pragma: no cover - compiled
    """alpha(x) = 1 - (3x^2 - 2x^3) on [0, 1], 1 below, 0 above (C1 at both ends)."""
    if x <= 0.0:
        return 1.0
    if x >= 1.0:
        return 0.0
    return 1.0 - x * x * (3.0 - 2.0 * x)


@numba.njit(cache=True)
def double_diagonalization(  # pragma: no cover - compiled
    Lambda: NDArray[np.float64], k: NDArray[np.float64], zeta: float
) -> NDArray[np.float64]:
    """D = Q diag(2 zeta sqrt(k0)) Q^T with Lambda = Q Q^T, diag(k) = Q diag(k0) Q^T.

    With L the Cholesky factor of Lambda, L^-1 K L^-T = U diag(k0) U^T and Q = L U.
    Zero stiffnesses give zero damping (the caller adds its own there).
    """
    L = np.linalg.cholesky(Lambda)
    Linv = np.linalg.inv(L)
    S = (Linv * k) @ Linv.T
    k0, U = np.linalg.eigh(0.5 * (S + S.T))
    Q = L @ U
    c = np.empty(len(k0))
    for i in range(len(k0)):
        c[i] = 2.0 * zeta * math.sqrt(max(k0[i], 0.0))
    D: NDArray[np.float64] = (Q * c) @ Q.T
    return D


@numba.njit(cache=True)
def impedance_torque(  # pragma: no cover - compiled
    J_task: NDArray[np.float64],
    J_x: NDArray[np.float64],
    M: NDArray[np.float64],
    g: NDArray[np.float64],
    q: NDArray[np.float64],
    dq: NDArray[np.float64],
    rho: NDArray[np.float64],
    rho_d: NDArray[np.float64],
    rho_dot_d: NDArray[np.float64],
    k: NDArray[np.float64],
    f_ff: NDArray[np.float64],
    zeta: float,
    free_damping: float,
    d_max: float,
    fade_width: float,
    k_null: NDArray[np.float64],
    d_null: NDArray[np.float64],
    q_null: NDArray[np.float64],
    tau: NDArray[np.float64],
) -> None:
    """tau = g + J^T F + (I - J^T Jbar^T) tau_null, written into ``tau`` (7,).

    ``f_ff`` (m,) is a feed-forward task force (the seed's mesh_ff baseline, III-B2).

    ``M`` may hold only its upper triangle (pinocchio's crba). ``rho_d[D_INDEX]`` must
    already be clamped to [-d_max, d_max].
    """
    m = rho.shape[0]
    Ms = np.triu(M) + np.triu(M, 1).T
    J = J_task @ J_x  # (m, n)
    rho_dot = J @ dq
    err = rho_d - rho
    if m > ROLL_INDEX:
        err[ROLL_INDEX] = math.atan2(math.sin(err[ROLL_INDEX]), math.cos(err[ROLL_INDEX]))
    d = rho[D_INDEX]
    alpha = fade((abs(d) - d_max) / fade_width)
    F = alpha * k * err
    d_sat = min(max(d, -d_max), d_max)
    F[D_INDEX] = k[D_INDEX] * (rho_d[D_INDEX] - d_sat)

    Minv = np.linalg.inv(Ms)
    MinvJt = Minv @ J.T  # (n, m)
    Lambda = np.linalg.inv(J @ MinvJt)
    Lambda = 0.5 * (Lambda + Lambda.T)
    D = double_diagonalization(Lambda, k, zeta)
    for i in range(m):
        if k[i] == 0.0:
            D[i, i] += free_damping
    F += D @ (rho_dot_d - rho_dot) + f_ff

    tau0 = k_null * (q_null - q) - d_null * dq
    Jbar = MinvJt @ Lambda  # (n, m), dynamically consistent inverse
    tau[:] = g + J.T @ F + tau0 - J.T @ (Jbar.T @ tau0)


@numba.njit(cache=True)
def control_step(  # pragma: no cover - compiled
    p: NDArray[np.float64],
    R: NDArray[np.float64],
    J_x: NDArray[np.float64],
    M: NDArray[np.float64],
    g: NDArray[np.float64],
    q: NDArray[np.float64],
    dq: NDArray[np.float64],
    task_frame: NDArray[np.float64],
    with_roll: bool,
    box: NDArray[np.float64],
    obb: NDArray[np.float64],
    link: NDArray[np.int64],
    tri: NDArray[np.float64],
    face_vertices: NDArray[np.int64],
    adjacency: NDArray[np.int64],
    vdata: NDArray[np.float64],
    hint: int,
    setpoint: NDArray[np.float64],
    params: NDArray[np.float64],
    null: NDArray[np.float64],
    sp: NDArray[np.float64],
    rho: NDArray[np.float64],
    J_task: NDArray[np.float64],
    tau: NDArray[np.float64],
) -> int:
    """Task evaluation and impedance law in one native call (the control loop's path).

    Inputs are packed so that the call has few arguments to convert:
    task_frame (5, 3): rows 0-2 R_bs, row 3 p_bs, row 4 the roll axis.
    setpoint (4, m): rho_d (d clamped here), rho_dot_d, k, f_ff.
    params (4,): zeta, free_damping, d_max, fade_width.
    null (3, 7): k_null, d_null, q_null.

    Returns:
        The leaf-order proxy face (next cycle's hint); -1 for a non-finite joint state
        (nothing computed), -2 for a non-finite tool pose, -3 for a non-finite torque.
        ``setpoint[0]`` is left with d clamped to [-d_max, d_max].
    """
    for i in range(q.shape[0]):
        if not (math.isfinite(q[i]) and math.isfinite(dq[i])):
            return -1
    R_bs = np.ascontiguousarray(task_frame[0:3])
    k = evaluate_base(
        p,
        R,
        R_bs,
        task_frame[3].copy(),
        task_frame[4].copy(),
        with_roll,
        box,
        obb,
        link,
        tri,
        face_vertices,
        adjacency,
        vdata,
        hint,
        sp,
        rho,
        J_task,
    )
    if k < 0:
        return -2
    setpoint[0, D_INDEX] = min(max(setpoint[0, D_INDEX], -params[2]), params[2])
    rho_d = setpoint[0].copy()
    impedance_torque(
        J_task,
        J_x,
        M,
        g,
        q,
        dq,
        rho,
        rho_d,
        setpoint[1].copy(),
        setpoint[2].copy(),
        setpoint[3].copy(),
        params[0],
        params[1],
        params[2],
        params[3],
        null[0].copy(),
        null[1].copy(),
        null[2].copy(),
        tau,
    )
    for i in range(tau.shape[0]):
        if not math.isfinite(tau[i]):
            return -3
    return k
