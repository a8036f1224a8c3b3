"""Axis-aligned bounding-box tree over triangles, built and queried in compiled code.

libigl's ``AABB`` (the seed's tree, Sec. II-C, eq. 21) is only reachable from Python
one call at a time, and everything the controller needs afterwards (interpolation of
normals, curvature, parametrization, eq. 22) would cost another Python round trip
(docs/geometry.md, "Our own tree"). This module holds the same tree as flat arrays so
that one numba kernel (``geometry.query``) can find the closest triangle and
interpolate in a single call. The tests check it against brute force over all faces and
the benchmark against ``igl.AABB.squared_distance``.

Layout: node ``i`` has its box in ``box[i] = (min, max)``; an inner node has
``link[i] = (left, right)``, a leaf ``link[i] = (first, -count)`` into the leaf-ordered
triangle array (median splits on the widest centroid axis, at most ``LEAF_SIZE``
triangles a leaf). Triangles are stored leaf-ordered as ``tri[k] = (a, b, c, n, n.a)``
(corners, unit plane normal and offset: the plane distance rejects most candidates
cheaply); ``build`` returns beside the tree the leaf order, ``order[k]`` the original id
of leaf-order face k.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

LEAF_SIZE = 4
STACK_DEPTH = 64  # > the depth of any tree built here (median splits: log2(M) + 1)
_NO_MARK = np.empty(0, dtype=np.int64)  # closest_triangle's marks: none


class Tree(NamedTuple):
    """Flat tree, what the search reads. Shapes: box (n, 6), obb (n, 15), link (n, 2),
    tri (M, 13)."""

    box: NDArray[np.float64]
    obb: NDArray[np.float64]
    link: NDArray[np.int64]
    tri: NDArray[np.float64]


# How a group of kernel arguments (``Tree``, ``geometry.query.SurfaceTables`` and the
# groups of ``control``) is passed: as the plain tuple of its fields, ``tuple(tree)``,
# made once by its owner, and the kernel names the fields again (``Tree(*tree)``, free
# in compiled code). numba types a NamedTuple argument from Python by its class and
# field names on every call, which costs more than the kernel's work on a query; a
# plain tuple is typed by the types of its fields (docs/geometry.md, "Kernel
# arguments"). Kernels hand the same plain tuples on to the kernels they call, so each
# kernel compiles once.
Fields = tuple[Any, ...]


@numba.njit(cache=True)
def _build(  # pragma: no cover - compiled
    centroid: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    m = centroid.shape[0]
    order = np.arange(m)
    n_max = 2 * m  # a binary tree with at most m leaves
    box = np.empty((n_max, 6))
    link = np.zeros((n_max, 2), dtype=np.int64)
    span = np.zeros((n_max, 2), dtype=np.int64)  # each node's triangles are contiguous
    stack = np.empty((STACK_DEPTH, 3), dtype=np.int64)  # (node, first, count)
    top = 0
    stack[0, 0] = 0
    stack[0, 1] = 0
    stack[0, 2] = m
    n_nodes = 1
    while top >= 0:
        node = stack[top, 0]
        first = stack[top, 1]
        count = stack[top, 2]
        top -= 1
        idx = order[first : first + count]
        span[node, 0] = first
        span[node, 1] = count
        for k in range(3):
            box[node, k] = lo[idx, k].min()
            box[node, 3 + k] = hi[idx, k].max()
        if count <= LEAF_SIZE:
            link[node, 0] = first
            link[node, 1] = -count
            continue
        spread = np.empty(3)
        for k in range(3):
            spread[k] = centroid[idx, k].max() - centroid[idx, k].min()
        axis = int(np.argmax(spread))
        order[first : first + count] = idx[np.argsort(centroid[idx, axis], kind="mergesort")]
        half = count // 2
        link[node, 0] = n_nodes
        link[node, 1] = n_nodes + 1
        stack[top + 1, 0] = n_nodes
        stack[top + 1, 1] = first
        stack[top + 1, 2] = half
        stack[top + 2, 0] = n_nodes + 1
        stack[top + 2, 1] = first + half
        stack[top + 2, 2] = count - half
        top += 2
        n_nodes += 2
    return box[:n_nodes].copy(), link[:n_nodes].copy(), span[:n_nodes].copy(), order


@numba.njit(cache=True)
def _oriented_boxes(  # pragma: no cover - compiled
    tri: NDArray[np.float64], span: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Per node: a box aligned with the area-weighted mean normal of its triangles.

    Far from a finely meshed surface, axis-aligned boxes of sloped patches are much
    thicker than the patch, so their distance bound prunes little, the more so the finer
    the mesh (docs/geometry.md). A box in the patch's own frame is as thin as the
    patch's curvature allows. Layout: centre (3), axes t1, t2, n as rows (9),
    half-extents (3).
    """
    n_nodes = span.shape[0]
    obb = np.empty((n_nodes, 15))
    for node in range(n_nodes):
        first, count = span[node, 0], span[node, 1]
        nx = ny = nz = 0.0
        for k in range(first, first + count):
            ax, ay, az = tri[k, 3] - tri[k, 0], tri[k, 4] - tri[k, 1], tri[k, 5] - tri[k, 2]
            bx, by, bz = tri[k, 6] - tri[k, 0], tri[k, 7] - tri[k, 1], tri[k, 8] - tri[k, 2]
            nx += ay * bz - az * by
            ny += az * bx - ax * bz
            nz += ax * by - ay * bx
        norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        if norm > 0.0:
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        else:
            nx, ny, nz = 0.0, 0.0, 1.0
        if abs(nx) < 0.9:
            t1x, t1y, t1z = 0.0, nz, -ny
        else:
            t1x, t1y, t1z = -nz, 0.0, nx
        norm = np.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
        t1x, t1y, t1z = t1x / norm, t1y / norm, t1z / norm
        t2x, t2y, t2z = ny * t1z - nz * t1y, nz * t1x - nx * t1z, nx * t1y - ny * t1x
        axes = np.array([t1x, t1y, t1z, t2x, t2y, t2z, nx, ny, nz])
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for k in range(first, first + count):
            for c in range(3):
                px, py, pz = tri[k, 3 * c], tri[k, 3 * c + 1], tri[k, 3 * c + 2]
                for a in range(3):
                    q = axes[3 * a] * px + axes[3 * a + 1] * py + axes[3 * a + 2] * pz
                    lo[a] = min(lo[a], q)
                    hi[a] = max(hi[a], q)
        for a in range(3):
            mid = 0.5 * (lo[a] + hi[a])
            obb[node, a] = mid  # centre in box coordinates, converted below
            obb[node, 12 + a] = 0.5 * (hi[a] - lo[a]) * (1.0 + 1e-12) + 1e-15
        cx = obb[node, 0] * t1x + obb[node, 1] * t2x + obb[node, 2] * nx
        cy = obb[node, 0] * t1y + obb[node, 1] * t2y + obb[node, 2] * ny
        cz = obb[node, 0] * t1z + obb[node, 1] * t2z + obb[node, 2] * nz
        obb[node, 0], obb[node, 1], obb[node, 2] = cx, cy, cz
        for j in range(9):
            obb[node, 3 + j] = axes[j]
    return obb


def build(V: NDArray[np.float64], F: NDArray[np.int64]) -> tuple[Tree, NDArray[np.int64]]:
    """Build the tree over triangles ``V[F]``.

    Args:
        V: (N, 3) vertex positions.
        F: (M, 3) vertex ids per face.

    Returns:
        The flat tree with triangles in leaf order, and that order: (M,) the face id of
        each leaf-order triangle.
    """
    T = V[F]  # (M, 3, 3)
    box, link, span, order = _build(T.mean(axis=1), T.min(axis=1), T.max(axis=1))
    T = T[order]
    n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    offset = np.sum(n * T[:, 0], axis=1)
    tri = np.ascontiguousarray(np.column_stack([T.reshape(-1, 9), n, offset]))
    return Tree(box, _oriented_boxes(tri, span), link, tri), order


@numba.njit(cache=True, inline="always")
def closest_on_triangle(  # pragma: no cover - compiled
    px: float, py: float, pz: float, tri: NDArray[np.float64], k: int
) -> tuple[float, float, float]:
    """Barycentric coordinates (u, v, w) of the point of triangle ``tri[k]`` closest to p.

    Ericson, Real-Time Collision Detection, Sec. 5.1.5: Voronoi regions of the
    vertices, then edges, then the face.
    """
    ax, ay, az = tri[k, 0], tri[k, 1], tri[k, 2]
    bx, by, bz = tri[k, 3], tri[k, 4], tri[k, 5]
    cx, cy, cz = tri[k, 6], tri[k, 7], tri[k, 8]
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return 1.0, 0.0, 0.0
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return 1.0 - v, v, 0.0
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return 1.0 - w, 0.0, w
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - w, w
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return 1.0 - v - w, v, w


@numba.njit(cache=True, inline="always")
def _dist2_to_triangle(  # pragma: no cover - compiled
    px: float, py: float, pz: float, tri: NDArray[np.float64], k: int
) -> tuple[float, float, float, float]:
    u, v, w = closest_on_triangle(px, py, pz, tri, k)
    qx = u * tri[k, 0] + v * tri[k, 3] + w * tri[k, 6] - px
    qy = u * tri[k, 1] + v * tri[k, 4] + w * tri[k, 7] - py
    qz = u * tri[k, 2] + v * tri[k, 5] + w * tri[k, 8] - pz
    return qx * qx + qy * qy + qz * qz, u, v, w


@numba.njit(cache=True, inline="always")
def _dist2_to_box(  # pragma: no cover - compiled
    px: float, py: float, pz: float, box: NDArray[np.float64], i: int
) -> float:
    dx = max(box[i, 0] - px, 0.0, px - box[i, 3])
    dy = max(box[i, 1] - py, 0.0, py - box[i, 4])
    dz = max(box[i, 2] - pz, 0.0, pz - box[i, 5])
    return float(dx * dx + dy * dy + dz * dz)


@numba.njit(cache=True, inline="always")
def _dist2_to_node(  # pragma: no cover - compiled
    px: float, py: float, pz: float, box: NDArray[np.float64], obb: NDArray[np.float64], i: int
) -> float:
    """Lower bound on the squared distance to node ``i``: the larger of its two boxes'."""
    d2 = _dist2_to_box(px, py, pz, box, i)
    dx, dy, dz = px - obb[i, 0], py - obb[i, 1], pz - obb[i, 2]
    acc = 0.0
    for a in range(3):
        q = abs(obb[i, 3 + 3 * a] * dx + obb[i, 4 + 3 * a] * dy + obb[i, 5 + 3 * a] * dz)
        q -= obb[i, 12 + a]
        if q > 0.0:
            acc += q * q
    return max(d2, acc)


@numba.njit(cache=True)
def closest_triangle(  # pragma: no cover - compiled
    px: float, py: float, pz: float, tree: Fields, hint: int
) -> tuple[int, float, float, float, float]:
    """Closest triangle to p: (leaf-order index, squared distance, u, v, w).

    ``tree`` holds the fields of a ``Tree`` (see ``Fields``). ``hint`` is a leaf-order
    index (e.g. last cycle's answer) or -1; its distance seeds the pruning bound, so a
    probe that moves little visits few nodes.
    """
    t = Tree(*tree)
    best = np.inf
    best_k = -1
    bu = bv = bw = 0.0
    if hint >= 0:
        best, bu, bv, bw = _dist2_to_triangle(px, py, pz, t.tri, hint)
        best_k = hint
    stack = (np.empty(STACK_DEPTH, dtype=np.int64), np.empty(STACK_DEPTH))
    return _descend(px, py, pz, t, best, best_k, bu, bv, bw, _NO_MARK, -1, 0, stack)


@numba.njit(cache=True)
def closest_within(  # pragma: no cover - compiled
    px: float,
    py: float,
    pz: float,
    tree: Fields,
    radius: float,
    mark: NDArray[np.int64],
    stamp: int,
    parent: NDArray[np.int64],
    start: int,
) -> tuple[int, float, float, float, float]:
    """As ``closest_triangle`` among the triangles nearer than ``radius`` whose
    ``mark`` (M,), by leaf-order index, is not ``stamp``; index -1 if there is none.

    The search starts at node ``start`` (``parent`` from ``parents``) and climbs, each
    time searching the sibling, until a node's box holds the whole ball: a small ball
    near the surface starts at a leaf beside it (``differential.reach``: at a vertex's
    own triangle) and visits a few nodes, where the descent from the root visits every
    node on the way to the surface. The radius prunes from the first node: a point at
    the centre of a sphere's cap, which every face is about as far from, visits few
    nodes for a radius below that distance where ``closest_triangle`` visits them all.
    The marks leave a set out without hiding what lies behind it (a vertex's own sheet).
    """
    t = Tree(*tree)
    # one stack for every descent of the climb: each allocation costs about as much as
    # a small ball's whole search
    stack = (np.empty(STACK_DEPTH, dtype=np.int64), np.empty(STACK_DEPTH))
    r2 = radius * radius
    found = _descend(px, py, pz, t, r2, -1, 0.0, 0.0, 0.0, mark, stamp, start, stack)
    node = start
    while node != 0 and not (
        t.box[node, 0] <= px - radius
        and t.box[node, 1] <= py - radius
        and t.box[node, 2] <= pz - radius
        and px + radius <= t.box[node, 3]
        and py + radius <= t.box[node, 4]
        and pz + radius <= t.box[node, 5]
    ):
        up = parent[node]
        sibling = t.link[up, 0] + t.link[up, 1] - node  # an inner node's two children
        k, best, u, v, w = found
        found = _descend(px, py, pz, t, best, k, u, v, w, mark, stamp, sibling, stack)
        node = up
    return found


@numba.njit(cache=True)
def parents(  # pragma: no cover - compiled
    tree: Fields,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Each node's parent (the root's -1) and each leaf-order triangle's leaf node."""
    link = tree[2]  # Tree.link
    parent = np.full(link.shape[0], -1, dtype=np.int64)
    leaf = np.empty(tree[3].shape[0], dtype=np.int64)
    for node in range(link.shape[0]):
        if link[node, 1] < 0:
            leaf[link[node, 0] : link[node, 0] - link[node, 1]] = node
        else:
            parent[link[node, 0]] = node
            parent[link[node, 1]] = node
    return parent, leaf


@numba.njit(cache=True, inline="always")
def _descend(  # pragma: no cover - compiled
    px: float,
    py: float,
    pz: float,
    t: Tree,
    best: float,
    best_k: int,
    bu: float,
    bv: float,
    bw: float,
    mark: NDArray[np.int64],
    stamp: int,
    root: int,
    stack: tuple[NDArray[np.int64], NDArray[np.float64]],
) -> tuple[int, float, float, float, float]:
    """The search below node ``root`` for a triangle nearer than sqrt(best), leaving out
    those with ``mark[k] == stamp`` (none for a negative stamp: ``closest_triangle``
    passes a constant -1, so the check compiles away on the controller's path);
    ``stack``: (STACK_DEPTH,) node and bound buffers."""
    stack_node, stack_d2 = stack
    top = 0
    stack_node[0] = root
    stack_d2[0] = _dist2_to_node(px, py, pz, t.box, t.obb, root)
    while top >= 0:
        node = stack_node[top]
        nd2 = stack_d2[top]
        top -= 1
        if nd2 >= best:
            continue
        if t.link[node, 1] < 0:
            first = t.link[node, 0]
            for k in range(first, first - t.link[node, 1]):
                if stamp >= 0 and mark[k] == stamp:
                    continue
                # the distance to the plane bounds the distance to the triangle
                h = t.tri[k, 9] * px + t.tri[k, 10] * py + t.tri[k, 11] * pz - t.tri[k, 12]
                if h * h >= best:
                    continue
                d2, u, v, w = _dist2_to_triangle(px, py, pz, t.tri, k)
                if d2 < best:
                    best, best_k, bu, bv, bw = d2, k, u, v, w
            continue
        left = t.link[node, 0]
        right = t.link[node, 1]
        dl = _dist2_to_node(px, py, pz, t.box, t.obb, left)
        dr = _dist2_to_node(px, py, pz, t.box, t.obb, right)
        # push the farther child first so the nearer one is searched first
        if dl <= dr:
            if dr < best:
                top += 1
                stack_node[top] = right
                stack_d2[top] = dr
            if dl < best:
                top += 1
                stack_node[top] = left
                stack_d2[top] = dl
        else:
            if dl < best:
                top += 1
                stack_node[top] = left
                stack_d2[top] = dl
            if dr < best:
                top += 1
                stack_node[top] = right
                stack_d2[top] = dr
    return best_k, best, bu, bv, bw
