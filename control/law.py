"""The impedance law after kinematics, as one compiled kernel (see ``control.controller``).

Six-by-six linear algebra through numpy costs 1-7 us a call from Python; a dozen of them
per cycle would take the controller budget. Here they run in one native call.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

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
