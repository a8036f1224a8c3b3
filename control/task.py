"""Surface task coordinates rho = (s1, s2, d, eps1, eps2[, roll]) and their exact Jacobian.

Seed eqs. (3), (6), (7), (15), (16); the derivation, and where it departs from the
printed equations (10), (11), (13), (14), (17), (18), is in ``docs/derivations.md``.
Every row is the derivative of what this kernel computes from the mesh (the foot of the
interpolated normal field, its interpolated normal and s): the query writes the exact
rates d s / dx, d d / dx and B = d n / dx of its proxy (``geometry.query``), and

    d_dot = (d d / dx) v,  s_dot = (d s / dx) v,  n_dot = B v
    eps   = 2 [x_T . e, y_T . e],  e = (u x n) / sqrt(2 (1 + u . n)),  u = -z_T

(for a smooth surface B = W A, A = sum_i X_i X_i^T / (1 + d k_i), and d d / dx = n^T;
on a mesh these differ by a few percent per face, "The exact Jacobian on a mesh").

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

from meshimp.geometry import SurfaceModel
from meshimp.geometry.bvh import Fields
from meshimp.geometry.query import (
    OUT_WIDTH,
    V3,
    V_GRAD1,
    V_GRAD2,
    axpy3,
    cross3,
    dot3,
    project_into,
    scale3,
)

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


class TaskFrame(NamedTuple):
    """Where the surface sits and the roll's reference, as the task kernel reads them.

    R_bs (3, 3), p_bs (3,): the surface (mesh) frame in the robot base frame.
    roll_axis (3,): the direction, in the surface frame, whose tangent projection is
        roll = 0 (zeros without the roll).
    with_roll: whether rho has the sixth coordinate.
    with_s: whether the surface has a parametrization (else the s rows are tangent
        velocities, ``SurfaceTask``).
    """

    R_bs: NDArray[np.float64]
    p_bs: NDArray[np.float64]
    roll_axis: NDArray[np.float64]
    with_roll: bool
    with_s: bool


class TaskBuffers(NamedTuple):
    """What the task kernel writes: surface_point (OUT_WIDTH,) the proxy's query result
    in the surface frame (``geometry.query``'s layout), rho (m,), J (m, 6)."""

    surface_point: NDArray[np.float64]
    rho: NDArray[np.float64]
    J: NDArray[np.float64]


@numba.njit(cache=True, inline="always")
def _rotate(R: NDArray[np.float64], v: V3) -> V3:  # pragma: no cover - compiled
    """R v"""
    return (
        R[0, 0] * v[0] + R[0, 1] * v[1] + R[0, 2] * v[2],
        R[1, 0] * v[0] + R[1, 1] * v[1] + R[1, 2] * v[2],
        R[2, 0] * v[0] + R[2, 1] * v[1] + R[2, 2] * v[2],
    )


@numba.njit(cache=True, inline="always")
def _rotate_t(R: NDArray[np.float64], v: V3) -> V3:  # pragma: no cover - compiled
    """R^T v"""
    return _rotate(R.T, v)


@numba.njit(cache=True, inline="always")
def _rate_t(sp: NDArray[np.float64], at: int, y: V3) -> V3:  # pragma: no cover - compiled
    """M^T y for the row-major 3x3 rate M = sp[at : at + 9] (``geometry.query``)."""
    return (
        sp[at] * y[0] + sp[at + 3] * y[1] + sp[at + 6] * y[2],
        sp[at + 1] * y[0] + sp[at + 4] * y[1] + sp[at + 7] * y[2],
        sp[at + 2] * y[0] + sp[at + 5] * y[1] + sp[at + 8] * y[2],
    )


@numba.njit(cache=True, inline="always")
def _normal_rate_t(  # pragma: no cover - compiled
    R_bs: NDArray[np.float64], sp: NDArray[np.float64], y: V3
) -> V3:
    """B^T y with B = dn / dp in the base frame: R_bs B_s^T R_bs^T y, B_s the query's
    normal rate in the surface frame."""
    return _rotate(R_bs, _rate_t(sp, 35, _rotate_t(R_bs, y)))


@numba.njit(cache=True, inline="always")
def _row(J: NDArray[np.float64], r: int, c: int, v: V3) -> None:  # pragma: no cover
    J[r, c], J[r, c + 1], J[r, c + 2] = v[0], v[1], v[2]


@numba.njit(cache=True)
def task_coordinates(  # pragma: no cover - compiled
    p: NDArray[np.float64],
    R: NDArray[np.float64],
    frame: Fields,
    tree: Fields,
    tables: Fields,
    hint: int,
    out: Fields,
) -> int:
    """Fill rho (m,) and J (m, 6) for tip position p (3,) and tool rotation R (3, 3) in
    the robot base frame; J maps base-frame twists.

    Groups as plain tuples (``geometry.bvh.Fields``): ``frame`` a ``TaskFrame``,
    ``tree`` and ``tables`` the surface's (``geometry.query``), ``out`` the
    ``TaskBuffers`` written. The query runs in the surface frame; its vectors are
    rotated to the base frame, where every row is formed. Scalar code on 3-tuples: small
    numpy arrays here would allocate dozens of times per call. Returns the leaf-order
    face index, or -1 for a non-finite pose.
    """
    f = TaskFrame(*frame)
    R_bs, p_bs = f.R_bs, f.p_bs
    buffers = TaskBuffers(*out)
    sp, rho, J = buffers.surface_point, buffers.rho, buffers.J
    x = np.empty(3)
    for i in range(3):  # R_bs^T (p - p_bs)
        x[i] = (
            R_bs[0, i] * (p[0] - p_bs[0])
            + R_bs[1, i] * (p[1] - p_bs[1])
            + R_bs[2, i] * (p[2] - p_bs[2])
        )
    k = project_into(x, tree, tables, hint, sp)
    if k < 0:
        return -1
    n = _rotate(R_bs, (sp[6], sp[7], sp[8]))
    d = sp[9]

    J[:, :] = 0.0
    rho[0], rho[1], rho[2] = sp[18], sp[19], d
    for r in range(2):
        if f.with_s:  # the derivative of the interpolated s
            g_s = (sp[47 + 3 * r], sp[48 + 3 * r], sp[49 + 3 * r])
        else:  # the velocity of the proxy along the tangent frame: grad_s^T d chi / dx
            g_s = _rate_t(sp, 26, (sp[20 + 3 * r], sp[21 + 3 * r], sp[22 + 3 * r]))
        _row(J, r, 0, _rotate(R_bs, g_s))
    _row(J, 2, 0, _rotate(R_bs, (sp[44], sp[45], sp[46])))

    xT = (R[0, 0], R[1, 0], R[2, 0])
    yT = (R[0, 1], R[1, 1], R[2, 1])
    u = (-R[0, 2], -R[1, 2], -R[2, 2])
    s = math.sqrt(max(2.0 * (1.0 + dot3(u, n)), 1e-300))
    w = cross3(u, n)
    e = (w[0] / s, w[1] / s, w[2] / s)
    s3 = s * s * s
    for r in range(2):
        t = xT if r == 0 else yT
        tw = dot3(t, w)
        rho[3 + r] = 2.0 * dot3(t, e)
        # t^T E_v = B^T ((t x u) / s - (t . w) u / s^3)
        tu = cross3(t, u)
        g_v = _normal_rate_t(R_bs, sp, axpy3(-tw / s3, u, scale3(1.0 / s, tu)))
        _row(J, 3 + r, 0, scale3(2.0, g_v))
        # t x e + t^T E_w = t x e + ((t x n) x u) / s - (t . w) w / s^3
        g_w = axpy3(-tw / s3, w, axpy3(1.0 / s, cross3(cross3(t, n), u), cross3(t, e)))
        _row(J, 3 + r, 3, scale3(2.0, g_w))

    if f.with_roll:
        a = _rotate(R_bs, (f.roll_axis[0], f.roll_axis[1], f.roll_axis[2]))
        na = dot3(n, a)
        q = axpy3(-na, n, a)
        qn = math.sqrt(dot3(q, q))
        r_t = (q[0] / qn, q[1] / qn, q[2] / qn)
        alpha, beta = dot3(xT, r_t), dot3(yT, r_t)
        rho[5] = math.atan2(beta, alpha)
        g = 1.0 / (alpha * alpha + beta * beta)
        m = axpy3(alpha, yT, scale3(-beta, xT))
        # r_t_dot = (I - r r^T)(-(n.a) I - n a^T) B v / |q|, and m . r = alpha beta -
        # beta alpha = 0, so the v row is g / |q| B^T m2 with m2 = -((n.a) m + (m . n) a)
        m2 = axpy3(-dot3(m, n), a, scale3(-na, m))
        _row(J, 5, 0, scale3(g / qn, _normal_rate_t(R_bs, sp, m2)))
        _row(J, 5, 3, scale3(g, cross3(m, r_t)))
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
        if (
            T.shape != (4, 4)
            or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
            or np.linalg.det(T[:3, :3]) < 0  # a reflection flips every cross product
        ):
            raise ValueError("T_base_surface must be a 4x4 rigid transform (a rotation)")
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
        self.frame = TaskFrame(
            self.R_bs, self.p_bs, self.roll_axis, self.with_roll, surface.S is not None
        )
        self.tables = surface.tables
        if surface.S is None:
            # s rows become tangent velocities along (dir1, dir2): copy the directions
            # into the gradient slots of a private vertex table
            vdata = surface.tables.vdata.copy()
            vdata[:, V_GRAD1 : V_GRAD1 + 3], vdata[:, V_GRAD2 : V_GRAD2 + 3] = _tangent_frame(
                surface.normals
            )
            self.tables = surface.tables._replace(vdata=vdata)
        self.rho = np.empty(self.dim)  # written by evaluate_inplace
        self.J = np.empty((self.dim, 6))
        self.buffers = TaskBuffers(np.empty(OUT_WIDTH), self.rho, self.J)
        # the kernel's arguments (geometry.bvh.Fields)
        self._frame, self._tree = tuple(self.frame), tuple(surface.tree)
        self._tables, self._buffers = tuple(self.tables), tuple(self.buffers)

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
        hint = -1 if near_face is None else self.surface.leaf_index(near_face)
        k = task_coordinates(
            p, np.ascontiguousarray(R), self._frame, self._tree, self._tables, hint, self._buffers
        )
        return -1 if k < 0 else int(self.surface.leaf_order[k])


def _tangent_frame(normals: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A smooth-enough orthonormal tangent frame per vertex (n x e, n x (n x e))."""
    e = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(normals, e)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(normals, t1)
