"""Per-vertex differential quantities (seed Sec. II-C): normals, shape operator, gradients."""

from __future__ import annotations

from typing import Any, NamedTuple

import igl
import numba
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from meshimp.geometry import bvh

# neighbourhood of the quadric fit by default: this many rings; with a radius (m), the
# vertices within it (libigl's sphere search): a bias-variance choice (docs/geometry.md)
CURVATURE_RADIUS = 5
# kappa_max is capped at OUTLIER_FACTOR x this area-weighted percentile of the vertices'
# largest |k|; vertices above the cap are outliers (reported, their tensors clipped)
KAPPA_PERCENTILE = 99.9
OUTLIER_FACTOR = 1.25
# reach: the ball around v + t n must keep this fraction of t clear of every sheet but
# v's own, the mesh connected to v within REACH_EXCLUSION median edges of it; the
# bisection's steps (the reach to 2^-16 of the search radius)
REACH_CLEARANCE = 0.9
REACH_EXCLUSION = 4.0
REACH_BISECTIONS = 16
# the balls along the normal go down in decades until a tenth of the smallest is below
# this fraction of the median edge; a search around the vertex covers the rest
REACH_NEAR = 0.7


class Curvature(NamedTuple):
    """Robust curvature summary (``robust_curvature``).

    shape: (N, 6) shape operators, outliers' eigenvalues clipped to +-kappa_max.
    kappa_max: largest |principal curvature| of ``shape``, 1/m.
    raw_max: the same before clipping.
    percentile: the KAPPA_PERCENTILE-th area-weighted percentile of |k|, 1/m.
    outliers: ids of the clipped vertices, largest raw |k| first.
    outlier_kappa: (K,) their raw largest |k|, 1/m.
    """

    shape: NDArray[np.float64]
    kappa_max: float
    raw_max: float
    percentile: float
    outliers: NDArray[np.int64]
    outlier_kappa: NDArray[np.float64]


def vertex_normals(V: NDArray[np.float64], F: NDArray[np.int64]) -> NDArray[np.float64]:
    """Unit, angle-weighted vertex normals (N, 3), on the side the winding defines."""
    N = igl.per_vertex_normals(
        V, F, igl.PerVertexNormalsWeightingType.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE
    )
    return np.ascontiguousarray(N / np.linalg.norm(N, axis=1, keepdims=True))


def shape_operator(
    V: NDArray[np.float64], F: NDArray[np.int64], radius: float | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Per-vertex shape operator W = k1 d1 d1^T + k2 d2 d2^T by quadric fitting.

    Uses libigl's ``principal_curvature`` (Panozzo et al. 2010, the seed's ref. 27) over
    the CURVATURE_RADIUS-ring of each vertex, or the vertices within ``radius`` (m).
    Sign: dn(X) = W X for the normal the winding defines, so a sphere with outward
    normals has +1/R (``../shared/design.md``); libigl uses the same sign (tested).
    Vertices the estimator marks bad get the mean tensor of their good neighbours,
    spreading inward until every vertex has one.

    Returns:
        W (N, 6) as xx, xy, xz, yy, yz, zz, and the ids the estimator marked bad.
    """
    if radius is None:
        d1, d2, k1, k2, bad_list = igl.principal_curvature(V, F, CURVATURE_RADIUS, True)
    else:  # libigl's sphere radius: a whole number of average edge lengths
        r = max(round(float(radius) / float(igl.avg_edge_length(V, F))), 1)
        d1, d2, k1, k2, bad_list = igl.principal_curvature(V, F, r, False)
    W = (
        k1[:, None, None] * d1[:, :, None] * d1[:, None, :]
        + k2[:, None, None] * d2[:, :, None] * d2[:, None, :]
    )
    W6 = np.ascontiguousarray(W[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
    bad = np.asarray(bad_list, dtype=np.int64)
    good = np.isfinite(W6).all(axis=1)
    good[bad] = False
    return fill_from_neighbours(W6, good, F), np.flatnonzero(~good)


def robust_curvature(
    shape: NDArray[np.float64],
    V: NDArray[np.float64],
    F: NDArray[np.int64],
    percentile: float = KAPPA_PERCENTILE,
    factor: float = OUTLIER_FACTOR,
) -> Curvature:
    """kappa_max from a high percentile, not from the single worst vertex.

    The cap is ``factor`` x the area-weighted ``percentile`` of the vertices' largest
    |k|. A vertex above it (a noise spike, a flying pixel) is an outlier: its tensor's
    eigenvalues are clipped to +-cap, directions kept, so the interpolated field the
    controller sees never exceeds kappa_max (the spectral norm is convex) and d_max
    holds everywhere. A genuine feature smaller than (100 - percentile)% of the area and
    sharper than the cap is clipped too: it is reported, with where.

    Args:
        shape: (N, 6) shape operators (xx, xy, xz, yy, yz, zz).
        V, F: the mesh (vertex areas weight the percentile).
        percentile: in (0, 100]; 100 with factor 1 keeps the plain maximum.
        factor: >= 1.
    """
    W = shape[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)
    lam, vec = np.linalg.eigh(W)
    k = np.abs(lam).max(axis=1)
    p = _area_percentile(k, V, F, percentile)
    raw = float(k.max())
    cap = min(raw, factor * p)
    out = np.flatnonzero(k > cap)
    out = out[np.argsort(-k[out])]
    clipped = shape.copy()
    if out.size:
        lc = np.clip(lam[out], -cap, cap)
        Wc = np.einsum("kij,kj,klj->kil", vec[out], lc, vec[out])
        clipped[out] = Wc[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    return Curvature(clipped, cap, raw, p, out.astype(np.int64), k[out])


def _area_percentile(
    values: NDArray[np.float64], V: NDArray[np.float64], F: NDArray[np.int64], percentile: float
) -> float:
    """The per-vertex ``values``' percentile, each vertex weighted by its area."""
    area = np.zeros(len(V))
    np.add.at(area, F.ravel(), np.repeat(igl.doublearea(V, F) / 6.0, 3))
    order = np.argsort(values)
    cum = np.cumsum(area[order])
    at = int(np.searchsorted(cum, percentile / 100.0 * cum[-1]))
    return float(values[order[min(at, len(values) - 1)]])


class Reach(NamedTuple):
    """How far the surface's own sheet stays closest along its normals (``reach``).

    radius: the area-weighted (100 - KAPPA_PERCENTILE)th percentile of ``per_vertex``, m
        (inf where no other sheet comes within the search radius).
    per_vertex: (N,) each vertex's reach, the smaller of its two sides, at most the
        search radius.
    """

    radius: float
    per_vertex: NDArray[np.float64]


def reach(
    V: NDArray[np.float64],
    F: NDArray[np.int64],
    normals: NDArray[np.float64],
    tree: bvh.Tree,
    limit: float,
) -> Reach:
    """The distance along each vertex normal at which another sheet of the surface (a
    fold, a limb, the next turn of a scroll, the overlapping flaps of a tube cut open)
    comes close: the largest t <= ``limit`` at which the ball of radius REACH_CLEARANCE t
    around v + t n (either side) holds no point of another sheet. For parallel sheets a
    gap g apart that is g / 1.9, 5% beyond the medial surface at g / 2 (d_max = 0.8 of
    it stays below g / 2). The balls are not nested: such a sheet meets them from
    t = g / 1.9 to 10 g, and a gap below ``limit`` / 10 lies wholly below the ball at
    ``limit``. So the balls go down in decades from ``limit`` while a tenth of the last
    one is above REACH_NEAR median edges (one more ball on a fine mesh), and a search
    around the vertex finds the nearest face but its own triangles, ``gap`` away: every
    ball below gap / 1.9 is clear, and where gap is smaller the decades go on down to
    10 gap. Where a ball meets another sheet, the balls are tried upwards from
    gap / 1.9 (at least 2^-16 of ``limit``) to the first that meets one, then bisected
    below it (docs/geometry.md).

    The vertex's own sheet, which does not count, is the mesh connected to v within
    REACH_EXCLUSION median edges of it: the faces touching a vertex that a path along
    edges from v reaches without leaving that ball. Its faces tilt from the vertex
    normal on a rough scan (by more than the clearance's 26 degrees at 1 mm noise on
    2 mm edges) and its chords lie up to kappa h^2 / 8 inside a curved surface
    (curvature itself is kappa_max's business). A face as near whose path to v leaves
    the ball (across a slit, a fold pressed together) is another sheet, however close;
    the tree leaves the own faces out of the search (marks, ``bvh.closest_within``), so
    one of them nearer to the ball's centre hides nothing behind it. The sheet is walked
    the first time a ball meets anything (the vertex's own triangles are marked before
    any). The clearance lets the tree prune where every face is about t away (the
    centre of a sphere's cap: all of a 1M-face cap in a few seconds). Robust as
    kappa_max is: a noise spike poking
    into a few balls is outvoted by the area. The balls go along the normals averaged
    over REACH_EXCLUSION rings, the sheet's direction at the exclusion's scale: a
    scan's noise tilts a vertex's own normal past the clearance's 26 degrees (0.5 mm on
    2 mm edges: 0.2% of the phantom's vertices), and its ball met the vertex's own sheet
    just beyond the exclusion (test_redteam_s15_geometry). ``tree``: the tree of (V, F);
    no two vertices at one position (the validation refuses them).
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    tri = np.ascontiguousarray(tree.tri)
    corners = _leaf_corners(V.view(np.int64), tri.view(np.int64))
    tri_start, tris = _incidence(corners, len(V))
    adj_start, adj = _neighbours(corners, tri_start, tris)
    exclusion = REACH_EXCLUSION * float(np.median(_edge_lengths(tri)))
    sheet = np.asarray(normals, dtype=np.float64)
    for _ in range(int(REACH_EXCLUSION)):
        sheet = _ring_sum(sheet, adj_start, adj)
    length = np.linalg.norm(sheet, axis=1, keepdims=True)
    # (the two sides of a knife edge can cancel: its own normal then)
    sheet = np.where(length > 1e-9, sheet / np.maximum(length, 1e-300), normals)
    per_vertex = _reach(
        V,
        np.ascontiguousarray(sheet),
        tuple(tree),
        float(limit),
        exclusion,
        adj_start,
        adj,
        tri_start,
        tris,
    )
    radius = _area_percentile(per_vertex, V, F, 100.0 - KAPPA_PERCENTILE)
    return Reach(radius if radius < limit else float("inf"), per_vertex)


@numba.njit(cache=True)
def _slot(bits: NDArray[np.int64], at: int, mask: int) -> np.int64:  # pragma: no cover
    """A hash table slot for the point whose coordinates' bits are ``bits[at:at + 3]``."""
    h = np.uint64(bits[at]) * np.uint64(0x9E3779B97F4A7C15)
    h ^= np.uint64(bits[at + 1]) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= np.uint64(bits[at + 2]) * np.uint64(0x165667B19E3779F9)
    return np.int64((h ^ (h >> np.uint64(29))) & np.uint64(mask))


@numba.njit(cache=True)
def _leaf_corners(  # pragma: no cover - compiled
    V_bits: NDArray[np.int64], tri_bits: NDArray[np.int64]
) -> NDArray[np.int64]:
    """(M, 3) the vertex ids of each leaf-order triangle's corners, found by their exact
    coordinates (the tree copies them from V) in a hash table: ``reach`` gets the tree
    without its leaf order."""
    n = V_bits.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    mask = size - 1
    flat = V_bits.ravel()
    table = np.full(size, -1, dtype=np.int64)
    for j in range(n):
        s = _slot(flat, 3 * j, mask)
        while table[s] >= 0:
            s = (s + 1) & mask
        table[s] = j
    out = np.empty((tri_bits.shape[0], 3), dtype=np.int64)
    for k in range(tri_bits.shape[0]):
        row = tri_bits[k]
        for c in range(3):
            s = _slot(row, 3 * c, mask)
            j = table[s]
            while j >= 0 and not (
                flat[3 * j] == row[3 * c]
                and flat[3 * j + 1] == row[3 * c + 1]
                and flat[3 * j + 2] == row[3 * c + 2]
            ):
                s = (s + 1) & mask
                j = table[s]
            out[k, c] = j
    return out


@numba.njit(cache=True)
def _incidence(  # pragma: no cover - compiled
    corners: NDArray[np.int64], n: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Each vertex's triangles: ``tris[start[j]:start[j + 1]]`` (leaf order)."""
    start = np.zeros(n + 1, dtype=np.int64)
    for j in corners.ravel():
        start[j + 1] += 1
    start = np.cumsum(start)
    fill = start[:-1].copy()
    tris = np.empty(corners.size, dtype=np.int64)
    for k in range(corners.shape[0]):
        for c in range(3):
            j = corners[k, c]
            tris[fill[j]] = k
            fill[j] += 1
    return start, tris


@numba.njit(cache=True)
def _neighbours(  # pragma: no cover - compiled
    corners: NDArray[np.int64], tri_start: NDArray[np.int64], tris: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Each vertex's neighbours along edges: ``adj[start[j]:start[j + 1]]``, as libigl's
    ``adjacency_matrix``, from the incidence in one pass (a third of its time)."""
    n = tri_start.shape[0] - 1
    seen = np.full(n, -1, dtype=np.int64)
    start = np.zeros(n + 1, dtype=np.int64)
    adj = np.empty(2 * tris.shape[0], dtype=np.int64)  # at most two per incidence
    top = 0
    for j in range(n):
        seen[j] = j
        for a in range(tri_start[j], tri_start[j + 1]):
            for c in range(3):
                u = corners[tris[a], c]
                if seen[u] != j:
                    seen[u] = j
                    adj[top] = u
                    top += 1
        start[j + 1] = top
    return start, adj[:top].copy()


@numba.njit(cache=True)
def _ring_sum(  # pragma: no cover - compiled
    X: NDArray[np.float64], start: NDArray[np.int64], adj: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Each row plus its neighbours' rows: (A + I) X for the 0/1 adjacency A."""
    out = X.copy()
    for j in range(X.shape[0]):
        for a in range(start[j], start[j + 1]):
            out[j] += X[adj[a]]
    return out


@numba.njit(cache=True)
def _edge_lengths(tri: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover
    """(3M,) the triangles' edge lengths, each face's three (libigl's ``edge_lengths``)."""
    out = np.empty(3 * tri.shape[0])
    for k in range(tri.shape[0]):
        for c in range(3):
            a, b = 3 * c, 3 * ((c + 1) % 3)
            dx, dy, dz = (
                tri[k, b] - tri[k, a],
                tri[k, b + 1] - tri[k, a + 1],
                tri[k, b + 2] - tri[k, a + 2],
            )
            out[3 * k + c] = np.sqrt(dx * dx + dy * dy + dz * dz)
    return out


@numba.njit(cache=True)
def _reach(  # pragma: no cover - compiled
    V: NDArray[np.float64],
    N: NDArray[np.float64],
    tree: bvh.Fields,
    limit: float,
    exclusion: float,
    adj_start: NDArray[np.int64],
    adj: NDArray[np.int64],
    tri_start: NDArray[np.int64],
    tris: NDArray[np.int64],
) -> NDArray[np.float64]:
    n = V.shape[0]
    out = np.full(n, limit)
    mark = np.full(tree[3].shape[0], -1, dtype=np.int64)  # mark[k] == i: on vertex i's sheet
    seen = np.full(n, -1, dtype=np.int64)  # seen[j] == i: j on vertex i's sheet
    queue = np.empty(n, dtype=np.int64)
    parent, leaf = bvh.parents(tree)
    lowest = limit * 0.5**REACH_BISECTIONS
    # the balls every vertex gets, down to one that sees a sheet within a third of an
    # edge: what lies nearer is found by the search around the vertex, small enough to
    # hold only the vertex's own triangles on a fair mesh (cheap: nothing walked)
    shortest = limit
    while 0.1 * shortest > REACH_NEAR * exclusion / REACH_EXCLUSION and shortest > lowest:
        shortest *= 0.1
    for i in range(n):
        for a in range(tri_start[i], tri_start[i + 1]):
            mark[tris[a]] = i  # its own faces, before the walk finds the rest of its sheet
        # a ball within the exclusion is searched for from beside the vertex (bvh)
        near = leaf[tris[tri_start[i]]] if tri_start[i + 1] > tri_start[i] else 0
        sheet = (i, V, exclusion, adj_start, adj, tri_start, tris, seen, queue, mark, parent, near)
        # nothing but the vertex's own triangles lies nearer than `gap`, so every ball
        # below gap / 1.9 is clear; the ball at t meets a plane that crosses the normal
        # between 0.1 t and 1.9 t (tilted or not), so balls a decade apart from the
        # search radius down to 10 gap see every other sheet the normal crosses. Most
        # vertices need one or two: on a smooth sheet the nearest face not the vertex's
        # own is about an edge away, and no ball meets anything (nothing walked).
        gap = _nearest(i, 0.1 * shortest, tree, sheet)
        clear = max(gap / 1.9, lowest)
        for side in (1.0, -1.0):
            t = limit
            met = _meets(i, side, t, N, tree, sheet)
            while not met and 0.1 * t > gap and t > lowest:
                t *= 0.1
                met = _meets(i, side, t, N, tree, sheet)
            if not met:
                continue
            # the balls are not nested (another sheet g away meets them from g / 1.9 to
            # 10 g): the first met upwards from the clear one, then the bisection below it
            t, lo = clear, (0.0 if clear == lowest else clear)
            hit = _meets(i, side, t, N, tree, sheet)
            while not hit and t < limit:
                lo, t = t, min(2.0 * t, limit)
                hit = _meets(i, side, t, N, tree, sheet)
            if not hit:
                continue
            hi = t
            for _ in range(REACH_BISECTIONS):
                mid = 0.5 * (lo + hi)
                if _meets(i, side, mid, N, tree, sheet):
                    hi = mid
                else:
                    lo = mid
            out[i] = min(out[i], lo)
    return out


@numba.njit(cache=True)
def _nearest(  # pragma: no cover - compiled
    i: int, radius: float, tree: bvh.Fields, sheet: tuple[Any, ...]
) -> float:
    """The distance from vertex i to the nearest face not marked its own (before the
    walk: not one of its triangles), ``radius`` if none is nearer."""
    V = sheet[1]
    # from the root: a ball at the surface climbing from its leaf searches every level's
    # sibling (a box thin along the normal holds the ball only near the root)
    found = bvh.closest_within(V[i, 0], V[i, 1], V[i, 2], tree, radius, sheet[9], i, sheet[10], 0)
    return np.sqrt(found[1]) if found[0] >= 0 else radius


@numba.njit(cache=True)
def _meets(  # pragma: no cover - compiled
    i: int, side: float, t: float, N: NDArray[np.float64], tree: bvh.Fields, sheet: tuple[Any, ...]
) -> bool:
    """Whether a sheet other than vertex i's comes within REACH_CLEARANCE t of
    V[i] + side t N[i]; the vertex's whole sheet is marked the first time anything does
    (``_own_sheet``)."""
    V, seen, parent = sheet[1], sheet[7], sheet[10]
    radius = REACH_CLEARANCE * t
    x, y, z = (
        V[i, 0] + side * t * N[i, 0],
        V[i, 1] + side * t * N[i, 1],
        V[i, 2] + side * t * N[i, 2],
    )
    start = sheet[11] if radius < 0.5 * sheet[2] else 0
    k = bvh.closest_within(x, y, z, tree, radius, sheet[9], i, parent, start)[0]
    if k >= 0 and seen[i] != i:
        _own_sheet(sheet)
        k = bvh.closest_within(x, y, z, tree, radius, sheet[9], i, parent, start)[0]
    return k >= 0


@numba.njit(cache=True)
def _own_sheet(sheet: tuple[Any, ...]) -> None:  # pragma: no cover - compiled
    """Stamp ``i`` on the vertices that edges from vertex i reach within ``exclusion`` of
    it (``seen``) and on the triangles touching them (``mark``): a breadth-first walk.
    ``sheet``: (i, V, exclusion, adj_start, adj, tri_start, tris, seen, queue, mark, ...)
    as ``_reach`` makes it."""
    i, V, exclusion, adj_start, adj, tri_start, tris, seen, queue, mark = sheet[:10]
    seen[i] = i
    queue[0] = i
    head, tail = 0, 1
    x, y, z, r2 = V[i, 0], V[i, 1], V[i, 2], exclusion * exclusion
    while head < tail:
        j = queue[head]
        head += 1
        for a in range(tri_start[j], tri_start[j + 1]):
            mark[tris[a]] = i
        for a in range(adj_start[j], adj_start[j + 1]):
            u = adj[a]
            if seen[u] == i:
                continue
            # scalars: an array expression here allocates, at every vertex's walk
            dx, dy, dz = V[u, 0] - x, V[u, 1] - y, V[u, 2] - z
            if dx * dx + dy * dy + dz * dz <= r2:
                seen[u] = i
                queue[tail] = u
                tail += 1


def outlier_note(curv: Curvature, V: NDArray[np.float64], limit: int = 3) -> str:
    """One line: how many outliers, how far above the cap, where the worst are (m)."""
    where = "; ".join(
        f"vertex {int(i)} at {np.round(V[i], 4).tolist()} ({k:.0f} 1/m)"
        for i, k in zip(curv.outliers[:limit], curv.outlier_kappa[:limit], strict=False)
    )
    return (
        f"curvature clipped to kappa_max {curv.kappa_max:.4g} 1/m ({OUTLIER_FACTOR} x the "
        f"{KAPPA_PERCENTILE}th percentile) at {curv.outliers.size} outlier vertices, raw up to "
        f"{curv.raw_max:.4g} 1/m: {where}"
    )


def fill_from_neighbours(
    values: NDArray[np.float64], good: NDArray[np.bool_], F: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Replace rows where ``good`` is False by the mean over good 1-ring neighbours.

    Rows filled in one sweep count as good for the next, so isolated clusters of bad
    vertices are filled from their rim inward.

    Raises:
        ValueError: no good vertex in a connected piece.
    """
    out = values.copy()
    if good.all():
        return out
    n = len(values)
    i = F[:, [0, 1, 1, 2, 2, 0]].ravel()
    j = F[:, [1, 0, 2, 1, 0, 2]].ravel()
    A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    A.data[:] = 1.0
    ok = good.copy()
    while not ok.all():
        weight = A @ ok.astype(np.float64)
        fill = ~ok & (weight > 0)
        if not fill.any():
            raise ValueError("vertices without any well-estimated neighbour")
        summed = A @ np.where(ok[:, None], out, 0.0)
        out[fill] = summed[fill] / weight[fill, None]
        ok |= fill
    return out


def face_gradients(
    V: NDArray[np.float64], F: NDArray[np.int64], S: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Per-face gradients (M, k, 3) of the piecewise-linear functions S (N, k)."""
    G = igl.grad(V, F)  # (3M, N), rows grouped x-block, y-block, z-block
    g = np.asarray(G @ S)  # (3M, k)
    m = len(F)
    return np.ascontiguousarray(np.stack([g[:m], g[m : 2 * m], g[2 * m :]], axis=-1))


def average_to_vertices(
    V: NDArray[np.float64], F: NDArray[np.int64], per_face: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Area-weighted average of per-face values (M, ...) over each vertex's faces."""
    area = igl.doublearea(V, F)
    flat = per_face.reshape(len(F), -1) * area[:, None]
    n = len(V)
    rows = F.ravel()
    cols = np.repeat(np.arange(len(F)), 3)
    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, len(F)))
    total = A @ flat
    weight = A @ area
    return np.ascontiguousarray((total / weight[:, None]).reshape((n,) + per_face.shape[1:]))
