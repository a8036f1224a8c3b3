"""Checks that a triangle mesh can carry the controller's coordinates, and safe repairs.

Every refusal is a ``MeshError`` subclass naming the defect and the ids involved.
Repairs that do not change the surface (dropping unreferenced vertices, making the
winding consistent) are applied and reported as notes.
"""

from __future__ import annotations

from typing import NamedTuple

import igl
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from meshimp.geometry.errors import (
    ComponentError,
    DegenerateFaceError,
    EmptyMeshError,
    FaceIndexError,
    NonFiniteVertexError,
    NonManifoldError,
    TopologyError,
    WindingError,
    preview,
)

# a face whose area is below this fraction of (median edge length)^2 is degenerate
DEGENERATE_AREA_RATIO = 1e-10
# a face whose altitude (2 area / longest edge) is below this fraction of the median edge
# is a sliver: its normal is set by the last digits of its coordinates (a 0.3 m scan in a
# float32 STL is rounded to 0.04 um: 1 degree of a 2 um altitude on 2 mm edges) or, on a
# curved surface, by which way its three nearly collinear points bend; that normal goes
# into its vertices' angle-weighted normals (its obtuse corner weighs about pi) and
# turned d's sign and the curvature's at a rim sliver of a sphere cap (test_redteam_s15)
SLIVER_RATIO = 1e-3
MIN_FIT_NEIGHBOURS = 5  # libigl's quadric fit of 5 coefficients: 5 points beside the vertex


class CleanMesh(NamedTuple):
    V: NDArray[np.float64]  # (N, 3)
    F: NDArray[np.int64]  # (M, 3)
    notes: tuple[str, ...]
    boundary_loops: int


def as_arrays(V: object, F: object, where: str) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Coerce to (N, 3) float64 and (M, 3) int64 arrays, or refuse."""
    try:
        Va = np.asarray(V, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise NonFiniteVertexError(f"{where}: vertices are not numeric: {exc}") from exc
    Fa = np.asarray(F)
    if Va.size == 0 or Fa.size == 0:
        raise EmptyMeshError(f"{where}: empty mesh ({Va.size // 3} vertices, {Fa.size // 3} faces)")
    if Va.ndim != 2 or Va.shape[1] != 3:
        raise NonFiniteVertexError(f"{where}: vertices must have shape (N, 3), got {Va.shape}")
    if Fa.ndim != 2 or Fa.shape[1] != 3:
        raise FaceIndexError(f"{where}: faces must have shape (M, 3), got {Fa.shape}")
    if not np.issubdtype(Fa.dtype, np.integer):
        if not (np.issubdtype(Fa.dtype, np.floating) and np.all(np.mod(Fa, 1) == 0)):
            raise FaceIndexError(f"{where}: face indices must be integers, got {Fa.dtype}")
    Fa = Fa.astype(np.int64)
    _ids_in_range(Fa, len(Va), where)
    return Va, Fa


def _ids_in_range(F: NDArray[np.int64], n_vertices: int, where: str) -> None:
    """Refuse a face naming a vertex that is not there: numpy would wrap a negative id
    and libigl read past the array (a crash)."""
    outside = np.flatnonzero(((F < 0) | (F >= n_vertices)).any(axis=1))
    if outside.size:
        raise FaceIndexError(
            f"{where}: faces with vertex ids outside [0, {n_vertices - 1}]: {preview(outside)}"
        )


def clean(
    V: NDArray[np.float64],
    F: NDArray[np.int64],
    where: str,
    *,
    repair_winding: bool = True,
    require_disk: bool = True,
) -> CleanMesh:
    """Validate a mesh and apply the safe repairs.

    Args:
        V: (N, 3) vertices in metres.
        F: (M, 3) vertex ids.
        where: the mesh's name for messages (a path or "arrays").
        repair_winding: make inconsistent windings consistent (else refuse).
        require_disk: refuse anything but a single boundary loop without handles
            (needed by the ARAP parametrization).

    Raises:
        MeshError: one subclass per defect, see ``geometry.errors``.
    """
    notes: list[str] = []
    bad = np.flatnonzero(~np.isfinite(V).all(axis=1))
    if bad.size:
        raise NonFiniteVertexError(f"{where}: vertices with NaN/Inf coordinates: {preview(bad)}")
    _ids_in_range(F, len(V), where)
    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
    h = float(np.median(igl.edge_lengths(V, F)))
    tiny, thin = thin_faces(V, F, h)
    degenerate = np.flatnonzero(repeated | tiny)
    if degenerate.size:
        raise DegenerateFaceError(
            f"{where}: degenerate faces (repeated vertex or zero area): {preview(degenerate)}"
        )
    slivers = np.flatnonzero(thin)
    if slivers.size:
        raise DegenerateFaceError(
            f"{where}: sliver faces (altitude below {SLIVER_RATIO:g} of the median edge: "
            f"their normals are not the surface's): {preview(slivers)}; "
            f"meshimp mesh prepare collapses them"
        )

    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    _unjoined_twins(V, F, used, SLIVER_RATIO * h, where)
    if not used.all():
        unused = np.flatnonzero(~used)
        notes.append(f"dropped {unused.size} unreferenced vertices {preview(unused)}")
        remap = np.cumsum(used) - 1
        V, F = V[used], remap[F]

    # undirected edges and how many faces use each
    directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = len(V)
    lo, hi = directed.min(axis=1), directed.max(axis=1)
    keys, edge_of, count = np.unique(lo * n + hi, return_inverse=True, return_counts=True)
    edges = np.column_stack([keys // n, keys % n])
    over = np.flatnonzero(count > 2)
    if over.size:
        faces = np.unique(np.flatnonzero(np.isin(edge_of, over)) // 3)
        raise NonManifoldError(
            f"{where}: {over.size} edges shared by more than two faces, e.g. vertex pairs "
            f"{edges[over[:4]].tolist()}; faces involved: {preview(faces)}"
        )
    vertex_ok = igl.is_vertex_manifold(F)
    if not vertex_ok.all():
        raise NonManifoldError(
            f"{where}: non-manifold vertices (their faces form several fans): "
            f"{preview(np.flatnonzero(~vertex_ok))}"
        )

    # the curvature's quadric fit needs a vertex and MIN_FIT_NEIGHBOURS around it
    # somewhere to start from (its estimate spreads from there); a triangle has none
    degree = np.bincount(edges.ravel(), minlength=n)
    if degree.max() < MIN_FIT_NEIGHBOURS:
        raise EmptyMeshError(
            f"{where}: too small for a surface model: {len(F)} faces and no vertex with "
            f"{MIN_FIT_NEIGHBOURS} neighbours, which the curvature fit needs"
        )

    n_comp, comp = connected_components(_face_adjacency(edge_of, len(F)), directed=False)
    if n_comp > 1:
        sizes = np.bincount(comp)
        raise ComponentError(
            f"{where}: {n_comp} connected components with {sorted(sizes.tolist(), reverse=True)} "
            f"faces; keep one surface per mesh"
        )

    if not _consistent(directed, n):
        if not repair_winding:
            raise WindingError(f"{where}: inconsistent face winding (repair_winding is off)")
        FF, _ = igl.bfs_orient(F)
        if not _consistent(FF[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), n):
            raise WindingError(f"{where}: the surface is not orientable (Moebius-like)")
        flipped = np.flatnonzero((FF != F).any(axis=1))
        if 2 * flipped.size > len(F):  # keep the orientation most faces had
            FF = FF[:, ::-1].copy()
            flipped = np.flatnonzero((FF != F).any(axis=1))
        notes.append(f"re-oriented {flipped.size} faces to a consistent winding {preview(flipped)}")
        F = np.ascontiguousarray(FF)

    boundary = edges[count == 1]
    loops = _count_loops(boundary, len(V))
    if require_disk:
        n_e, n_v, n_f = len(edges), len(V), len(F)
        euler = n_v - n_e + n_f
        if loops == 0:
            raise TopologyError(
                f"{where}: closed surface (no boundary); the ARAP parametrization s needs a "
                f"disk: cut the mesh open or set parametrize: false (d and orientation only)"
            )
        if loops > 1 or euler != 1:
            raise TopologyError(
                f"{where}: not a disk ({loops} boundary loops, Euler characteristic {euler}; "
                f"a disk has 1 and 1): fill the holes or set parametrize: false "
                f"(d and orientation only)"
            )
    return CleanMesh(np.ascontiguousarray(V), np.ascontiguousarray(F), tuple(notes), loops)


def _unjoined_twins(
    V: NDArray[np.float64], F: NDArray[np.int64], used: NDArray[np.bool_], r: float, where: str
) -> None:
    """Refuse two used vertices within ``r`` of each other that no edge joins: a seam cut
    open (a tube's two copies of one line, an exporter's UV seam) or a surface folded
    onto itself. Topology calls a slit a disk, but s jumps by the width of the mesh
    across it, and the closest point flips between its sides. (Joined vertices that
    close make a sliver or zero-area face, refused before.)"""
    ids = np.flatnonzero(used)
    pairs = cKDTree(V[ids]).query_pairs(r, output_type="ndarray")
    if not len(pairs):
        return
    pairs = ids[pairs]
    edges = {tuple(e) for e in np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).tolist()}
    apart = [p for p in np.sort(pairs, axis=1).tolist() if tuple(p) not in edges]
    if apart:
        i, j = apart[0]
        raise TopologyError(
            f"{where}: vertices {i} and {j} are {np.linalg.norm(V[i] - V[j]):.3g} m apart and "
            f"not joined by an edge ({len(apart)} such pairs, below {SLIVER_RATIO:g} of the "
            f"median edge): a seam cut open or a surface folded onto itself (s would jump "
            f"across it); weld them (meshimp mesh prepare merges close vertices)"
        )


def thin_faces(
    V: NDArray[np.float64], F: NDArray[np.int64], scale: float
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(zero area, sliver) masks of the faces, ``scale`` the median edge length: area at
    most DEGENERATE_AREA_RATIO scale^2, altitude (2 area / longest edge) below
    SLIVER_RATIO scale (and not zero area)."""
    double_area = igl.doublearea(V, F)
    longest = np.asarray(igl.edge_lengths(V, F)).max(axis=1)
    tiny = 0.5 * double_area <= DEGENERATE_AREA_RATIO * scale**2
    thin = ~tiny & (double_area < SLIVER_RATIO * scale * longest)
    return tiny, thin


def _consistent(directed: NDArray[np.int64], n_vertices: int) -> bool:
    """A consistent winding uses each directed edge at most once."""
    keys = np.sort(directed[:, 0] * n_vertices + directed[:, 1])
    return not bool(np.any(keys[1:] == keys[:-1]))


def _face_adjacency(edge_of: NDArray[np.int64], n_faces: int) -> sp.csr_matrix:
    face = np.arange(3 * n_faces) // 3
    incidence = sp.csr_matrix((np.ones_like(face), (face, edge_of)))
    return (incidence @ incidence.T).tocsr()


def _count_loops(boundary: NDArray[np.int64], n_vertices: int) -> int:
    if len(boundary) == 0:
        return 0
    g = sp.csr_matrix(
        (np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n_vertices, n_vertices)
    )
    _, label = connected_components(g, directed=False)
    return len(np.unique(label[np.unique(boundary)]))
