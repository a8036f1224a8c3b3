"""Surface task coordinates rho = (s1, s2, d, eps1, eps2[, roll]) and their exact Jacobian.

Seed eqs. (3), (6), (7), (15), (16); the derivation, and where it departs from the
printed equations (10), (11), (13), (14), (17), (18), is in ``docs/derivations.md``.
In short, with chi the closest point, n its normal, W the shape operator
(dn(X) = W X), and A = sum_i X_i X_i^T / (1 + d k_i) the parallel-surface velocity map:

    d_dot   = n^T v                         (not c^T / |c|: that flips sign inside)
    chi_dot = A v,  n_dot = W A v,  s_dot = grad_s A v
    eps     = 2 [x_T . e, y_T . e],  e = (u x n) / sqrt(2 (1 + u . n)),  u = -z_T

eps is the vector part of the quaternion turning the probe's back axis u onto n,
doubled and written in the tool's x-y plane where it always lies: two coordinates
with a full-rank Jacobian, |eps| = 2 sin(theta / 2) ~ theta for a misalignment theta
(so K_eps is in Nm/rad), and a single minimum (u = n). The optional roll is the angle
of a reference direction, projected onto the tangent plane, in the tool's x-y plane.

The probe axis z_T points from the flange to the tip, so "aligned" means z_T = -n.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from geometry import SurfaceModel
from geometry.query import OUT_WIDTH, project_into

NAMES_BASE = ("s1", "s2", "d", "eps1", "eps2")
NAMES_ROLL = (*NAMES_BASE, "roll")


class TaskEval(NamedTuple):
    """Task coordinates at one pose.

    Attributes:
        rho: (m,) coordinates, m = 5 or 6 (with roll).
        J: (m, 6) Jacobian mapping the tip twist [v; w] (world frame) to rho_dot.
        names: the coordinate names, in order.
        face: the face holding the proxy point (pass back as a hint).
    """

    rho: NDArray[np.float64]
    J: NDArray[np.float64]
    names: tuple[str, ...]
    face: int


@numba.njit(cache=True, inline="always")
def _cross(
    a: NDArray[np.float64], b: NDArray[np.float64]
) -> NDArray[np.float64]:  # pragma: no cover
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


@numba.njit(cache=True, inline="always")
def _skew(a: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@numba.njit(cache=True)
def evaluate_into(  # pragma: no cover - compiled
    p: NDArray[np.float64],
    R: NDArray[np.float64],
    roll_axis: NDArray[np.float64],
    with_roll: bool,
    box: NDArray[np.float64],
    obb: NDArray[np.float64],
    link: NDArray[np.int64],
    tri: NDArray[np.float64],
    face_vertices: NDArray[np.int64],
    adjacency: NDArray[np.int64],
    vdata: NDArray[np.float64],
    hint: int,
    sp: NDArray[np.float64],
    rho: NDArray[np.float64],
    J: NDArray[np.float64],
) -> int:
    """Fill rho (m,) and J (m, 6) for tip position p (3,) and tool rotation R (3, 3).

    ``sp`` (OUT_WIDTH,) receives the surface point. Returns the leaf-order face index,
    or -1 for a non-finite pose.
    """
    k = project_into(p, box, obb, link, tri, face_vertices, adjacency, vdata, hint, sp)
    if k < 0:
        return -1
    n = sp[6:9].copy()
    d = sp[9]
    k1, k2 = sp[10], sp[11]
    X1 = sp[12:15].copy()
    X2 = sp[15:18].copy()
    G = sp[20:26].copy().reshape(2, 3)
    # parallel-surface maps: chi_dot = A v, n_dot = B v (see module docstring)
    a1 = 1.0 / (1.0 + d * k1)
    a2 = 1.0 / (1.0 + d * k2)
    A = np.empty((3, 3))
    B = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = a1 * X1[i] * X1[j] + a2 * X2[i] * X2[j]
            B[i, j] = k1 * a1 * X1[i] * X1[j] + k2 * a2 * X2[i] * X2[j]

    J[:, :] = 0.0
    rho[0] = sp[18]
    rho[1] = sp[19]
    GA = G @ A
    J[0:2, 0:3] = GA
    rho[2] = d
    J[2, 0:3] = n

    xT = R[:, 0].copy()
    yT = R[:, 1].copy()
    u = -R[:, 2]
    c = u[0] * n[0] + u[1] * n[1] + u[2] * n[2]
    s = math.sqrt(max(2.0 * (1.0 + c), 1e-300))
    w = _cross(u, n)
    e = w / s
    Su = _skew(u)
    Sn = _skew(n)
    # e_dot = E_v v + E_w w  (w here: angular velocity)
    nSu = n @ Su  # row: n^T [u]x
    uB = u @ B
    E_v = Su @ B / s - np.outer(w, uB) / s**3
    E_w = Sn @ Su / s + np.outer(w, nSu) / s**3
    for r, t in enumerate((xT, yT)):
        rho[3 + r] = 2.0 * (t[0] * e[0] + t[1] * e[1] + t[2] * e[2])
        J[3 + r, 0:3] = 2.0 * (t @ E_v)
        J[3 + r, 3:6] = 2.0 * (_cross(t, e) + t @ E_w)

    if with_roll:
        na = n[0] * roll_axis[0] + n[1] * roll_axis[1] + n[2] * roll_axis[2]
        q = roll_axis - na * n
        qn = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2)
        r_t = q / qn
        alpha = xT[0] * r_t[0] + xT[1] * r_t[1] + xT[2] * r_t[2]
        beta = yT[0] * r_t[0] + yT[1] * r_t[1] + yT[2] * r_t[2]
        rho[5] = math.atan2(beta, alpha)
        # r_t_dot = (I - r r^T)(-(n.a) I - n a^T) B v / |q|
        Pr = np.eye(3) - np.outer(r_t, r_t)
        Q = -(na * np.eye(3) + np.outer(n, roll_axis))
        Rv = Pr @ Q @ B / qn
        g = 1.0 / (alpha * alpha + beta * beta)
        J[5, 0:3] = g * (alpha * (yT @ Rv) - beta * (xT @ Rv))
        J[5, 3:6] = g * (alpha * _cross(yT, r_t) - beta * _cross(xT, r_t))
    return k


@numba.njit(cache=True)
def evaluate_base(  # pragma: no cover - compiled
    p: NDArray[np.float64],
    R: NDArray[np.float64],
    R_bs: NDArray[np.float64],
    p_bs: NDArray[np.float64],
    roll_axis: NDArray[np.float64],
    with_roll: bool,
    box: NDArray[np.float64],
    obb: NDArray[np.float64],
    link: NDArray[np.int64],
    tri: NDArray[np.float64],
    face_vertices: NDArray[np.int64],
    adjacency: NDArray[np.int64],
    vdata: NDArray[np.float64],
    hint: int,
    sp: NDArray[np.float64],
    rho: NDArray[np.float64],
    J: NDArray[np.float64],
) -> int:
    """``evaluate_into`` for a pose in the robot base frame; J maps base-frame twists.

    The surface frame sits at (R_bs, p_bs) in the base frame; twists in the surface
    frame are R_bs^T times those in the base frame.
    """
    p_s = R_bs.T @ (p - p_bs)
    R_s = np.ascontiguousarray(R_bs.T @ R)
    k = evaluate_into(
        p_s,
        R_s,
        roll_axis,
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
        J,
    )
    if k >= 0:
        R_sb = np.ascontiguousarray(R_bs.T)
        J[:, 0:3] = np.ascontiguousarray(J[:, 0:3]) @ R_sb
        J[:, 3:6] = np.ascontiguousarray(J[:, 3:6]) @ R_sb
    return k


class SurfaceTask:
    """Task coordinates on a surface (seed eq. 15), with an optional roll coordinate.

    Args:
        surface: the preprocessed surface; without a parametrization the s rows are
            velocities along a per-vertex tangent frame with no position meaning
            (s reads 0), usable only with zero s stiffness.
        roll_axis: direction (surface frame) whose tangent projection is roll = 0; None
            for the 5-coordinate task. Must not be parallel to a normal the probe visits.
        T_base_surface: (4, 4) pose of the mesh frame in the robot base frame; poses
            and twists given to ``evaluate`` are in the base frame.
    """

    def __init__(
        self,
        surface: SurfaceModel,
        roll_axis: NDArray[np.float64] | None = None,
        T_base_surface: NDArray[np.float64] | None = None,
    ):
        self.surface = surface
        T = np.eye(4) if T_base_surface is None else np.asarray(T_base_surface, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9):
            raise ValueError("T_base_surface must be a 4x4 rigid transform")
        self.R_bs = np.ascontiguousarray(T[:3, :3])  # surface frame in the base frame
        self.p_bs = np.ascontiguousarray(T[:3, 3])
        self.with_roll = roll_axis is not None
        axis = np.zeros(3) if roll_axis is None else np.asarray(roll_axis, dtype=np.float64)
        if self.with_roll:
            if axis.shape != (3,) or not np.isfinite(axis).all() or np.linalg.norm(axis) == 0:
                raise ValueError(f"roll_axis must be a non-zero 3-vector, got {roll_axis!r}")
            axis = axis / np.linalg.norm(axis)
        self.roll_axis = axis
        self.names = NAMES_ROLL if self.with_roll else NAMES_BASE
        self.dim = len(self.names)
        self.vdata = surface.vdata
        if surface.S is None:
            # s rows become tangent velocities along (dir1, dir2): copy the directions
            # into the gradient slots of a private vertex table
            self.vdata = surface.vdata.copy()
            self.vdata[:, 11:14], self.vdata[:, 14:17] = _tangent_frame(surface.normals)
        self._sp = np.empty(OUT_WIDTH)
        self.rho = np.empty(self.dim)  # written by evaluate_inplace
        self.J = np.empty((self.dim, 6))

    def evaluate(self, p: object, R: object, near_face: int | None = None) -> TaskEval:
        """rho and J at tip position p (3,) and tool rotation R (3, 3), base frame.

        Raises:
            ValueError: non-finite or mis-shaped pose.
        """
        pb = np.asarray(p, dtype=np.float64)
        Rb = np.asarray(R, dtype=np.float64)
        if pb.shape != (3,) or Rb.shape != (3, 3):
            raise ValueError(f"pose must be p (3,) and R (3, 3), got {pb.shape}, {Rb.shape}")
        face = self.evaluate_inplace(pb, Rb, near_face)
        if face < 0:
            raise ValueError(f"pose is not finite: p={pb.tolist()}")
        return TaskEval(self.rho.copy(), self.J.copy(), self.names, face)

    def evaluate_inplace(
        self, p: NDArray[np.float64], R: NDArray[np.float64], near_face: int | None
    ) -> int:
        """The form of ``evaluate`` without copies: fills ``self.rho`` and ``self.J``.

        Returns:
            The proxy's face id, or -1 for a non-finite pose.
        """
        t = self.surface.tree
        hint = -1 if near_face is None else self.surface.hint_of(near_face)
        k = evaluate_base(
            p,
            np.ascontiguousarray(R),
            self.R_bs,
            self.p_bs,
            self.roll_axis,
            self.with_roll,
            t.box,
            t.obb,
            t.link,
            t.tri,
            self.surface.face_vertices,
            self.surface.adjacency,
            self.vdata,
            hint,
            self._sp,
            self.rho,
            self.J,
        )
        return -1 if k < 0 else int(t.order[k])


def _tangent_frame(normals: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A smooth-enough orthonormal tangent frame per vertex (n x e, n x (n x e))."""
    e = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, e)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(normals, t1)
