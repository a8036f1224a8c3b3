"""The per-query kernel: closest point (eq. 21), then every interpolated quantity (eq. 22).

One compiled call does the tree search and the interpolation, so a query costs one
Python-to-native transition (see ``geometry.bvh`` for why). The control path calls
``project_into`` from its own compiled code (``control.task``); ``SurfaceModel.query``
and ``SurfaceModel.project`` wrap the two kernels for everyone else.

Beside each quantity the kernels write its exact derivative with respect to x for the
proxy's map on its face (``write_rates``; docs/derivations.md, "The exact Jacobian on a
mesh"): the control task's Jacobian is built from these.

Per-vertex data are packed row-wise in ``vdata`` (N, VDATA_WIDTH):
normal (3) | shape operator W = k1 d1 d1^T + k2 d2 d2^T as xx, xy, xz, yy, yz, zz (6) |
s (2) | grad s1 (3) | grad s2 (3).

Curvature is interpolated as the shape operator, not as (k, dir) pairs: principal
directions have no sign and swap at umbilics, so averaging them cancels or jumps;
the tensor is sign-free and linear. It is projected onto the tangent plane of the
interpolated normal and diagonalized there, which makes dir1, dir2 orthonormal and
tangent by construction.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from meshimp.geometry.bvh import Fields, Tree, closest_triangle

VDATA_WIDTH = 17
V_NORMAL, V_SHAPE, V_S, V_GRAD1, V_GRAD2 = 0, 3, 9, 11, 14

# layout of the output buffer
OUT_POINT = slice(0, 3)
OUT_BARY = slice(3, 6)
OUT_NORMAL = slice(6, 9)
OUT_DISTANCE = 9
OUT_K1 = 10
OUT_K2 = 11
OUT_DIR1 = slice(12, 15)
OUT_DIR2 = slice(15, 18)
OUT_S = slice(18, 20)
OUT_GRAD_S = slice(20, 26)  # row-major (2, 3)
# the derivatives of what the query returns with respect to x, row-major (rows: the
# quantity's components): d chi / dx (3, 3), d n / dx (3, 3), d d / dx (3,), d s / dx
# (2, 3); exact for the proxy's map on its face (``proxy_rates``, docs/derivations.md)
OUT_POINT_RATE = slice(26, 35)
OUT_NORMAL_RATE = slice(35, 44)
OUT_DISTANCE_RATE = slice(44, 47)
OUT_S_RATE = slice(47, 53)
OUT_WIDTH = 53


class SurfaceTables(NamedTuple):
    """What a query interpolates from, beside the tree (``geometry.bvh.Tree``), faces in
    the tree's leaf order. Passed to kernels as the plain tuple of its fields
    (``geometry.bvh.Fields``).

    face_vertices: (M, 3) vertex ids of each face.
    adjacency: (M, 3) the face across the edge from corner i to corner i + 1, -1 on the
        rim.
    vdata: (N, VDATA_WIDTH) per-vertex data (module docstring).
    """

    face_vertices: NDArray[np.int64]
    adjacency: NDArray[np.int64]
    vdata: NDArray[np.float64]


@numba.njit(cache=True, inline="always")
def _lerp(  # pragma: no cover - compiled
    vdata: NDArray[np.float64], i0: int, i1: int, i2: int, u: float, v: float, w: float, j: int
) -> float:
    """Barycentric interpolation of column ``j`` (eq. 22)."""
    return float(u * vdata[i0, j] + v * vdata[i1, j] + w * vdata[i2, j])


@numba.njit(cache=True)
def query_into(  # pragma: no cover - compiled
    x: NDArray[np.float64],
    tree: Fields,
    tables: Fields,
    hint: int,
    out: NDArray[np.float64],
) -> int:
    """Fill ``out`` (OUT_WIDTH,) for the closest point of the mesh to ``x`` (3,).

    Args:
        x: query point, world frame, metres.
        tree: the fields of the mesh's ``geometry.bvh.Tree``.
        tables: the fields of its ``SurfaceTables``.
        hint: leaf-order face index from the previous query, or -1.
        out: output buffer, written in place.

    Returns:
        The leaf-order index of the closest face (pass it back as ``hint``), or -1
        if ``x`` is not finite (``out`` is then untouched).
    """
    px, py, pz = x[0], x[1], x[2]
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        return -1
    k, _, u, v, w = closest_triangle(px, py, pz, tree, hint)
    interpolate(px, py, pz, k, u, v, w, tree, tables, out)
    r1, r2, rd = _closest_rates(px, py, pz, k, tree, out)
    write_rates(k, r1, r2, rd, tree, tables, out)
    return k


@numba.njit(cache=True)
def interpolate(  # pragma: no cover - compiled
    px: float,
    py: float,
    pz: float,
    k: int,
    u: float,
    v: float,
    w: float,
    tree: Fields,
    tables: Fields,
    out: NDArray[np.float64],
) -> None:
    """Everything at the proxy with barycentrics (u, v, w) on leaf-order face k (eq. 22).

    The distance is sign(n . c) |c| with c = x - chi (eq. 6), for any proxy chi.
    """
    tri = Tree(*tree).tri
    tb = SurfaceTables(*tables)
    face_vertices, vdata = tb.face_vertices, tb.vdata
    i0, i1, i2 = face_vertices[k, 0], face_vertices[k, 1], face_vertices[k, 2]

    cx = u * tri[k, 0] + v * tri[k, 3] + w * tri[k, 6]
    cy = u * tri[k, 1] + v * tri[k, 4] + w * tri[k, 7]
    cz = u * tri[k, 2] + v * tri[k, 5] + w * tri[k, 8]
    out[0], out[1], out[2] = cx, cy, cz
    out[3], out[4], out[5] = u, v, w

    nx = _lerp(vdata, i0, i1, i2, u, v, w, 0)
    ny = _lerp(vdata, i0, i1, i2, u, v, w, 1)
    nz = _lerp(vdata, i0, i1, i2, u, v, w, 2)
    inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
    nx *= inv
    ny *= inv
    nz *= inv
    out[6], out[7], out[8] = nx, ny, nz

    # eq. (6): d = sign(n . c) |c|, c = x - chi
    ex, ey, ez = px - cx, py - cy, pz - cz
    dist = math.sqrt(ex * ex + ey * ey + ez * ez)
    out[9] = dist if nx * ex + ny * ey + nz * ez >= 0.0 else -dist

    sxx = _lerp(vdata, i0, i1, i2, u, v, w, 3)
    sxy = _lerp(vdata, i0, i1, i2, u, v, w, 4)
    sxz = _lerp(vdata, i0, i1, i2, u, v, w, 5)
    syy = _lerp(vdata, i0, i1, i2, u, v, w, 6)
    syz = _lerp(vdata, i0, i1, i2, u, v, w, 7)
    szz = _lerp(vdata, i0, i1, i2, u, v, w, 8)
    # tangent basis (t1, t2) of the interpolated normal
    if abs(nx) < 0.9:
        t1x, t1y, t1z = 0.0, nz, -ny  # n x e_x
    else:
        t1x, t1y, t1z = -nz, 0.0, nx  # e_y x n
    inv = 1.0 / math.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
    t1x *= inv
    t1y *= inv
    t1z *= inv
    t2x = ny * t1z - nz * t1y
    t2y = nz * t1x - nx * t1z
    t2z = nx * t1y - ny * t1x
    # W t for t = t1, t2 (W symmetric: xx xy xz yy yz zz)
    w1x = sxx * t1x + sxy * t1y + sxz * t1z
    w1y = sxy * t1x + syy * t1y + syz * t1z
    w1z = sxz * t1x + syz * t1y + szz * t1z
    w2x = sxx * t2x + sxy * t2y + sxz * t2z
    w2y = sxy * t2x + syy * t2y + syz * t2z
    w2z = sxz * t2x + syz * t2y + szz * t2z
    m11 = t1x * w1x + t1y * w1y + t1z * w1z
    m12 = 0.5 * (t1x * w2x + t1y * w2y + t1z * w2z + t2x * w1x + t2y * w1y + t2z * w1z)
    m22 = t2x * w2x + t2y * w2y + t2z * w2z
    mean = 0.5 * (m11 + m22)
    half = 0.5 * (m11 - m22)
    rad = math.sqrt(half * half + m12 * m12)
    out[10] = mean + rad
    out[11] = mean - rad
    theta = 0.5 * math.atan2(2.0 * m12, m11 - m22)
    c, s = math.cos(theta), math.sin(theta)
    out[12] = c * t1x + s * t2x
    out[13] = c * t1y + s * t2y
    out[14] = c * t1z + s * t2z
    out[15] = -s * t1x + c * t2x
    out[16] = -s * t1y + c * t2y
    out[17] = -s * t1z + c * t2z

    out[18] = _lerp(vdata, i0, i1, i2, u, v, w, V_S)
    out[19] = _lerp(vdata, i0, i1, i2, u, v, w, V_S + 1)
    for r in range(2):
        base = V_GRAD1 + 3 * r
        gx = _lerp(vdata, i0, i1, i2, u, v, w, base)
        gy = _lerp(vdata, i0, i1, i2, u, v, w, base + 1)
        gz = _lerp(vdata, i0, i1, i2, u, v, w, base + 2)
        gn = gx * nx + gy * ny + gz * nz  # keep the tangent part
        out[20 + 3 * r] = gx - gn * nx
        out[21 + 3 * r] = gy - gn * ny
        out[22 + 3 * r] = gz - gn * nz


PROJECTION_MAX_STEPS = 32


# 3-vectors as tuples in compiled code: numba keeps them in registers, where each small
# array would be an allocation (the normal-field projection below would make dozens a
# query), and
# numba's @ on arrays calls BLAS (a function call and its code to fetch, for three
# products)
V3 = tuple[float, float, float]


@numba.njit(cache=True, inline="always")
def dot3(a: V3 | NDArray[np.float64], b: V3 | NDArray[np.float64]) -> float:  # pragma: no cover
    """a . b (tuples or arrays)"""
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


@numba.njit(cache=True, inline="always")
def cross3(a: V3, b: V3) -> V3:  # pragma: no cover - compiled
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@numba.njit(cache=True, inline="always")
def axpy3(a: float, x: V3, y: V3) -> V3:  # pragma: no cover - compiled
    """a x + y"""
    return (a * x[0] + y[0], a * x[1] + y[1], a * x[2] + y[2])


@numba.njit(cache=True, inline="always")
def scale3(a: float, x: V3) -> V3:  # pragma: no cover - compiled
    return (a * x[0], a * x[1], a * x[2])


@numba.njit(cache=True, inline="always")
def _edges(tri: NDArray[np.float64], k: int) -> tuple[V3, V3]:  # pragma: no cover - compiled
    """e1 = v1 - v0, e2 = v2 - v0 of leaf-order face k."""
    return (
        (tri[k, 3] - tri[k, 0], tri[k, 4] - tri[k, 1], tri[k, 5] - tri[k, 2]),
        (tri[k, 6] - tri[k, 0], tri[k, 7] - tri[k, 1], tri[k, 8] - tri[k, 2]),
    )


@numba.njit(cache=True, inline="always")
def _normal_differences(tables: Fields, k: int) -> tuple[V3, V3, V3]:  # pragma: no cover
    """n0 and m_i = n_i - n0 of the vertex normals of leaf-order face k."""
    tb = SurfaceTables(*tables)
    vdata = tb.vdata
    i0, i1, i2 = tb.face_vertices[k, 0], tb.face_vertices[k, 1], tb.face_vertices[k, 2]
    n0 = (vdata[i0, 0], vdata[i0, 1], vdata[i0, 2])
    m1 = (vdata[i1, 0] - n0[0], vdata[i1, 1] - n0[1], vdata[i1, 2] - n0[2])
    m2 = (vdata[i2, 0] - n0[0], vdata[i2, 1] - n0[1], vdata[i2, 2] - n0[2])
    return n0, m1, m2


@numba.njit(cache=True)
def _prism_coordinates(  # pragma: no cover - compiled
    px: float,
    py: float,
    pz: float,
    k: int,
    tree: Fields,
    tables: Fields,
) -> tuple[bool, float, float, float, float]:
    """Solve x = sum_i b_i (v_i + t n_i), sum_i b_i = 1, on face k: (ok, b0, b1, b2, t).

    The swept prism of a face along its vertex normals; with w = x - v0 - t n0,
    u = e1 + t m1, z = e2 + t m2 (e_i = v_i - v0, m_i = n_i - n0), t is the root of the
    cubic det(w, u, z) = 0 nearest the plane distance, then (b1, b2) solve b1 u + b2 z = w.
    """
    tri = Tree(*tree).tri
    v0 = (tri[k, 0], tri[k, 1], tri[k, 2])
    e1, e2 = _edges(tri, k)
    n0, m1, m2 = _normal_differences(tables, k)
    a = (px - v0[0], py - v0[1], pz - v0[2])
    c = (-n0[0], -n0[1], -n0[2])
    A = cross3(e1, e2)
    B = axpy3(1.0, cross3(e1, m2), cross3(m1, e2))
    C = cross3(m1, m2)
    c0 = dot3(a, A)
    c1 = dot3(a, B) + dot3(c, A)
    c2 = dot3(a, C) + dot3(c, B)
    c3 = dot3(c, C)
    # start from the distance to the face's plane along n0 (exact for equal normals)
    n0A = dot3(n0, A)
    t = c0 / n0A if abs(n0A) > 0.0 else 0.0
    for _ in range(30):
        f = ((c3 * t + c2) * t + c1) * t + c0
        df = (3.0 * c3 * t + 2.0 * c2) * t + c1
        if df == 0.0:
            return False, 0.0, 0.0, 0.0, 0.0
        step = f / df
        t -= step
        if abs(step) <= 1e-15 * (1.0 + abs(t)):
            break
    w = axpy3(t, c, a)
    u = axpy3(t, m1, e1)
    z = axpy3(t, m2, e2)
    uz = cross3(u, z)
    den = dot3(uz, uz)
    if den <= 0.0:
        return False, 0.0, 0.0, 0.0, 0.0
    b1 = dot3(cross3(w, z), uz) / den
    b2 = dot3(cross3(u, w), uz) / den
    return True, 1.0 - b1 - b2, b1, b2, t


@numba.njit(cache=True)
def project_into(  # pragma: no cover - compiled
    x: NDArray[np.float64],
    tree: Fields,
    tables: Fields,
    hint: int,
    out: NDArray[np.float64],
) -> int:
    """Like ``query_into``, but the proxy is the foot of x along the interpolated normal
    field: x = chi + t n(chi) with n the barycentric blend of vertex normals.

    The closest point of a mesh is piecewise: over a convex vertex or edge it does not
    move while x moves (its Voronoi cone), and jumps elsewhere, so s and the normal at
    the closest point stick and jump while the tool moves smoothly. The normal-field
    foot is continuous across faces (neighbouring prisms share the ruled surface over
    their edge) and moves with x, as the closest point of the smooth surface does;
    for a smooth surface both coincide. Search: start on the closest face, walk across
    the edge with the most negative barycentric until all are >= 0. Past the rim the
    last face's prism is continued (barycentrics < 0: chi, n and s extrapolated): the
    map stays continuous and its rates full rank, where the closest point of a rim
    edge or vertex would freeze s. If the prism has no solution or the walk does not
    settle, fall back to the closest point. Arguments as ``query_into``.
    """
    px, py, pz = x[0], x[1], x[2]
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        return -1
    adjacency = SurfaceTables(*tables).adjacency
    k0, _, u0, v0, w0 = closest_triangle(px, py, pz, tree, hint)
    k, previous = k0, -1
    for _ in range(PROJECTION_MAX_STEPS):
        ok, b0, b1, b2, t = _prism_coordinates(px, py, pz, k, tree, tables)
        if not ok:
            break
        j = 0
        bmin = b0
        if b1 < bmin:
            j, bmin = 1, b1
        if b2 < bmin:
            j, bmin = 2, b2
        nb = adjacency[k, (j + 1) % 3]
        if bmin >= -1e-12 or nb < 0 or nb == previous:
            if bmin >= -1e-12:
                b0, b1, b2 = max(b0, 0.0), max(b1, 0.0), max(b2, 0.0)
            # else past a rim edge (or turning back, beyond a rim corner): face k's
            # prism continued outside the face, continuous across the rim prism's side
            interpolate(px, py, pz, k, b0, b1, b2, tree, tables, out)
            r1, r2, rd = _foot_rates(k, t, tree, tables, out)
            write_rates(k, r1, r2, rd, tree, tables, out)
            return k
        previous, k = k, nb
    interpolate(px, py, pz, k0, u0, v0, w0, tree, tables, out)
    r1, r2, rd = _closest_rates(px, py, pz, k0, tree, out)
    write_rates(k0, r1, r2, rd, tree, tables, out)
    return k0


@numba.njit(cache=True)
def _foot_rates(  # pragma: no cover - compiled
    k: int, t: float, tree: Fields, tables: Fields, out: NDArray[np.float64]
) -> tuple[V3, V3, V3]:
    """d b1 / dx, d b2 / dx and d d / dx of the normal-field foot on face k, whose
    barycentrics ``interpolate`` wrote to ``out``, at prism height t.

    x = chi(b) + t n~(b) with n~ = sum_i b_i n_i, so dx = a1 db1 + a2 db2 + n~ dt with
    a_i = e_i + t m_i: the rates are the rows of [a1 a2 n~]^-1, and d = t |n~| gives
    d d = |n~| dt + t n . dn~ (docs/derivations.md, "The exact Jacobian on a mesh").
    """
    e1, e2 = _edges(Tree(*tree).tri, k)
    n0, m1, m2 = _normal_differences(tables, k)
    a1, a2 = axpy3(t, m1, e1), axpy3(t, m2, e2)
    nt = axpy3(out[4], m1, axpy3(out[5], m2, n0))
    c1 = cross3(a2, nt)
    inv = 1.0 / dot3(a1, c1)
    r1 = scale3(inv, c1)
    r2 = scale3(inv, cross3(nt, a1))
    rt = scale3(inv, cross3(a1, a2))
    norm = math.sqrt(dot3(nt, nt))
    n = scale3(1.0 / norm, nt)
    rd = axpy3(norm, rt, axpy3(t * dot3(m1, n), r1, scale3(t * dot3(m2, n), r2)))
    return r1, r2, rd


@numba.njit(cache=True)
def _closest_rates(  # pragma: no cover - compiled
    px: float, py: float, pz: float, k: int, tree: Fields, out: NDArray[np.float64]
) -> tuple[V3, V3, V3]:
    """d b1 / dx, d b2 / dx and d d / dx of the closest point of face k to x, whose
    barycentrics ``interpolate`` wrote to ``out``, by its Voronoi region: inside the
    face chi moves with the tangent part of x (the rows of [e1 e2 nf]^-1), on an edge
    along the edge, at a vertex not at all; c = x - chi is orthogonal to the region,
    so d d = sign(d) c^T dx / |c| in each (docs/derivations.md).
    """
    tri = Tree(*tree).tri
    u, v, w = out[3], out[4], out[5]
    e1, e2 = _edges(tri, k)
    zero = (0.0, 0.0, 0.0)
    r1, r2 = zero, zero
    if u > 0.0 and v > 0.0 and w > 0.0:
        nf = cross3(e1, e2)
        inv = 1.0 / dot3(nf, nf)
        r1, r2 = scale3(inv, cross3(e2, nf)), scale3(inv, cross3(nf, e1))
    elif u > 0.0 and v > 0.0:  # edge v0 v1 (b2 = 0)
        r1 = scale3(1.0 / dot3(e1, e1), e1)
    elif u > 0.0 and w > 0.0:  # edge v0 v2 (b1 = 0)
        r2 = scale3(1.0 / dot3(e2, e2), e2)
    elif v > 0.0 and w > 0.0:  # edge v1 v2 (b0 = 0): b2 = lambda, b1 = 1 - lambda
        E = axpy3(-1.0, e1, e2)
        r2 = scale3(1.0 / dot3(E, E), E)
        r1 = scale3(-1.0, r2)
    c = (px - out[0], py - out[1], pz - out[2])
    sign = 1.0 if out[9] >= 0.0 else -1.0
    norm = math.sqrt(dot3(c, c))
    if norm > 0.0:
        rd = scale3(sign / norm, c)
    else:  # on the face: the side the normal chooses
        nf = (tri[k, 9], tri[k, 10], tri[k, 11])
        rd = nf if nf[0] * out[6] + nf[1] * out[7] + nf[2] * out[8] >= 0.0 else scale3(-1.0, nf)
    return r1, r2, rd


@numba.njit(cache=True)
def write_rates(  # pragma: no cover - compiled
    k: int, r1: V3, r2: V3, rd: V3, tree: Fields, tables: Fields, out: NDArray[np.float64]
) -> None:
    """The x-derivatives of chi, n and s (eq. 22 differentiated) from those of the
    barycentrics on face k, r1 = d b1 / dx and r2 = d b2 / dx (b0 = 1 - b1 - b2), and
    of d, rd, into ``out`` (OUT_POINT_RATE ... OUT_S_RATE): chi, n~ and s are linear in
    b on the face, and dn = (I - n n^T) dn~ / |n~|.
    """
    e1, e2 = _edges(Tree(*tree).tri, k)
    n0, m1, m2 = _normal_differences(tables, k)
    nt = axpy3(out[4], m1, axpy3(out[5], m2, n0))
    inv = 1.0 / math.sqrt(dot3(nt, nt))
    n = scale3(inv, nt)
    p1 = scale3(inv, axpy3(-dot3(n, m1), n, m1))  # (I - n n^T) m_i / |n~|
    p2 = scale3(inv, axpy3(-dot3(n, m2), n, m2))
    for i in range(3):
        for j in range(3):
            out[26 + 3 * i + j] = e1[i] * r1[j] + e2[i] * r2[j]
            out[35 + 3 * i + j] = p1[i] * r1[j] + p2[i] * r2[j]
        out[44 + i] = rd[i]
    tb = SurfaceTables(*tables)
    vdata = tb.vdata
    i0, i1, i2 = tb.face_vertices[k, 0], tb.face_vertices[k, 1], tb.face_vertices[k, 2]
    for r in range(2):
        ds1 = vdata[i1, V_S + r] - vdata[i0, V_S + r]
        ds2 = vdata[i2, V_S + r] - vdata[i0, V_S + r]
        for j in range(3):
            out[47 + 3 * r + j] = ds1 * r1[j] + ds2 * r2[j]
