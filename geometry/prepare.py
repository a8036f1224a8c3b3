"""Turn a clinic's scan into a surface the controller can use (``meshimp mesh prepare``).

Steps, each reported (counts, what changed) and each with a default:

1. repair: merge duplicate vertices, collapse degenerate faces, drop duplicate faces,
   split non-manifold edges and vertices (libigl) and weld back what is manifold, keep
   one component (the one under the ROI centre, else the largest), orient consistently
   (closed: outward);
2. region of interest: the geodesic disk (exact geodesics, libigl, on a Euclidean crop
   that contains it) of radius R around the surface point nearest the given centre,
   cut along edges into one disk;
3. fill the small holes inside the region (Delaunay in the hole's plane, faired by a
   biharmonic solve), a pinched one loop by loop;
4. remesh to a target edge length (longest-edge bisection, libigl decimation, the rim
   put back onto the input's), checked against the repaired input within a tolerance;
5. denoise: Taubin's non-shrinking low-pass (trimesh), the rim smoothed along itself,
   its corners held.

Everything here works on arrays in metres; I/O and the before/after statistics are in
``prepare_file``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import igl
import numpy as np
import scipy.sparse as sp
import trimesh
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Delaunay, cKDTree

from meshimp.geometry import differential
from meshimp.geometry.errors import (
    ComponentError,
    DegenerateFaceError,
    MeshError,
    TopologyError,
    WindingError,
    shown,
)
from meshimp.geometry.io import MAX_FACES  # (the remeshed surface's faces at most)
from meshimp.geometry.surface import stopwatch
from meshimp.geometry.validate import SLIVER_RATIO, thin_faces

Float = NDArray[np.float64]
Int = NDArray[np.int64]

# vertices closer than this fraction of the bounding-box diagonal are one vertex
MERGE_TOLERANCE = 1e-6
# components with less than this fraction of the kept one's area are dropped; larger
# ones make the choice ambiguous without a ROI
MIN_COMPONENT_FRACTION = 0.05
# holes up to this diameter (perimeter / pi) are filled, m
MAX_HOLE_DIAMETER = 0.03
LARGER = "larger than --max-hole"  # why a large hole is left (the others: the fill's)
# default target edge length: the input's (``edge_scale``), at least this, m
MIN_DEFAULT_EDGE = 2e-3
# a remesh to edge h keeps a mesh whose median edge is within this factor of h
REMESH_BAND = 1.25
# needles are split along at edges longer than this times h (longest-edge bisection: a
# right isosceles face of legs h has its hypotenuse so long)
SPLIT_RATIO = float(np.sqrt(2.0))
# the most faces the split may make on its way (needles split along, then decimated)
MAX_SPLIT_FACES = 4 * MAX_FACES
# Taubin (1995) lambda|mu low-pass: pass band k_PB = 1/lambda - 1/nu = 0.11
TAUBIN_LAMBDA = 0.5
TAUBIN_NU = 0.53
SMOOTH_ITERATIONS = 40  # single steps (20 lambda|mu pairs) at the target edge length
# 25 times the default: Taubin's filter, repeated, still wears the shape down; more is
# no denoising (and 10^8 steps run for days)
MAX_SMOOTH_ITERATIONS = 1000
# the remeshed surface stays within this distance of the repaired input, m
REMESH_TOLERANCE = 0.5e-3
# each retry shortens a given --edge by REMESH_SHRINK (it stays near what was asked, or
# is refused); the default edge (ours to choose: a CAD strip mesh's is its faces' mean
# area, 29 mm for 64 strips of a half cylinder of 50 mm, where 6.5 mm meets 0.5 mm) as
# a chord's sag goes, by the square root of the tolerance over the distance found (with
# a 10% margin), at least REMESH_SHRINK and at most by half
REMESH_RETRIES = 4
REMESH_SHRINK = 0.8
# a decimated surface's rim vertices go back onto the input's rim (the collapses of
# edges at the rim moved it inward by up to half an edge); where the rim turns by more
# than this, a corner, the nearest one goes onto the corner, and the smoothing holds it
# there. The turn is taken between chords RIM_CORNER_CHORD of the rim's own edges long,
# half a chord clear of the vertex either side: a cut along a grid's edges zigzags by
# 45-90 degrees at every other vertex and by 30-45 over such chords (a circle cut from
# right or equilateral grids), a square's corner by 79-90, chamfered by the cut or not
RIM_CORNER = np.radians(60.0)
RIM_CORNER_CHORD = 3.0
# a rim vertex stays where the decimation put it if its move back would turn a face by
# more than 60 degrees or make an angle below this (and below what the face had)
RIM_MIN_ANGLE = np.radians(5.0)
# the ROI radius shrinks by this factor until the cut is a disk, at most ROI_RETRIES
ROI_SHRINK = 0.97
ROI_RETRIES = 16
# exact geodesics up to this many faces in the crop, the heat method above
GEODESIC_EXACT_MAX_FACES = 20000
# unselected pieces enclosed by the ROI are added up to this fraction of its area (a
# larger one is the far side of a surface the disk wraps around)
ISLAND_FRACTION = 0.1


class PrepareError(MeshError):
    """The scan cannot be prepared (the message names what and where)."""


class Options(NamedTuple):
    """Choices of ``prepare``; lengths in metres.

    roi_center: (3,) point near the surface, in the mesh's frame; None: whole mesh.
    roi_radius: geodesic radius of the region of interest.
    edge_length: target edge length; None: the input's (``edge_scale``), at least
        MIN_DEFAULT_EDGE.
    smooth_iterations: Taubin steps (0: no smoothing).
    max_hole: largest hole diameter (perimeter / pi) that is filled.
    tolerance: largest distance of the remeshed surface from the repaired input.
    min_component: area fraction below which other components are dropped.
    """

    roi_center: tuple[float, float, float] | None = None
    roi_radius: float | None = None
    edge_length: float | None = None
    smooth_iterations: int = SMOOTH_ITERATIONS
    max_hole: float = MAX_HOLE_DIAMETER
    tolerance: float = REMESH_TOLERANCE
    min_component: float = MIN_COMPONENT_FRACTION


class Prepared(NamedTuple):
    V: Float  # (N, 3) m
    F: Int  # (M, 3)
    reference: tuple[Float, Int]  # the repaired (cropped, holes filled) input
    report: dict[str, Any]


# -- repair ----------------------------------------------------------------------------


def repair(
    V: Float, F: Int, where: str, near: Float | None = None, min_component: float = 0.05
) -> tuple[Float, Int, dict[str, Any]]:
    """Merge, drop degenerate and duplicate faces, split non-manifold parts, keep one
    component and orient it.

    Args:
        V: (N, 3) vertices, m. F: (M, 3) vertex ids (validated shape and range).
        where: the mesh's name for messages.
        near: (3,) a point; keep the component nearest to it (else the largest).
        min_component: see ``Options``.

    Returns:
        V, F and a report of counts.

    Raises:
        ComponentError: several large components and no ``near`` to choose.
        WindingError: the kept surface is not orientable.
    """
    info: dict[str, Any] = {}
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    # and at least the validation's seam: two vertices it refuses as a seam cut open
    # (validate._unjoined_twins) are one vertex here, as its message says
    # (by distance: libigl's merge rounds to a grid of the tolerance, and a pair closer
    # than it across a cell's side stayed two, a slit in the weld)
    seam = SLIVER_RATIO * edge_scale(V, F) if len(F) else 0.0
    pairs = cKDTree(V).query_pairs(max(MERGE_TOLERANCE * diag, seam), output_type="ndarray")
    n = len(V)
    close = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    n_kept, label = connected_components(close, directed=False)
    first = np.full(n_kept, n)
    np.minimum.at(first, label, np.arange(n))
    info["merged_vertices"] = int(n - n_kept)
    V, F = np.ascontiguousarray(V[first]), np.ascontiguousarray(label[F].astype(np.int64))

    V, F, info["degenerate_faces"] = _drop_degenerate(V, F, edge_scale(V, F))
    if len(F) == 0:  # (libigl's manifold checks of no face ask for all memory there is)
        raise DegenerateFaceError(
            f"{where}: every face is degenerate (a repeated vertex or zero area): no surface"
        )

    key = np.sort(F, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    info["duplicate_faces"] = int(len(F) - len(first))
    F = F[np.sort(first)]
    V, F = _compact(V, F)

    # consistent winding before the split: split_nonmanifold also cuts along every seam
    # of inconsistent winding, and a patch wound the other way came off as a component
    oriented, _ = igl.bfs_orient(F)
    turned = (oriented != F).any(axis=1)  # against the input, through what follows
    F = np.ascontiguousarray(oriented)
    counts = _edge_face_counts(F)
    info["non_manifold_edges"] = int(np.sum(counts > 2))
    info["non_manifold_vertices"] = int(np.sum(~igl.is_vertex_manifold(F)))
    split = info["non_manifold_edges"] > 0 or info["non_manifold_vertices"] > 0
    original = np.arange(len(V))
    if split:
        SF, SVI = igl.split_nonmanifold(F)
        V, F, original = V[SVI], np.ascontiguousarray(SF), SVI

    n_comp, comp = igl.facet_components(F)
    area = igl.doublearea(V, F) / 2
    comp_area = np.bincount(comp, weights=area, minlength=n_comp)
    if near is not None:
        _, face, _ = igl.point_mesh_squared_distance(np.asarray(near, float)[None], V, F)
        keep = int(comp[face[0]])
    else:
        keep = int(np.argmax(comp_area))
        rivals = np.flatnonzero(
            (comp_area >= min_component * comp_area[keep]) & (np.arange(n_comp) != keep)
        )
        if rivals.size:
            sizes = sorted((comp_area[[keep, *rivals]] * 1e4).round(1).tolist(), reverse=True)
            shown_sizes = ", ".join(map(str, sizes[:8])) + (", ..." if len(sizes) > 8 else "")
            raise ComponentError(
                f"{where}: {rivals.size + 1} connected components of comparable size (areas "
                f"[{shown_sizes}] cm^2, after splitting non-manifold edges); give "
                f"--roi-center X Y Z --roi-radius R to choose one"
            )
    dropped = comp != keep
    info["components_dropped"] = int(n_comp - 1)
    info["faces_in_dropped_components"] = int(dropped.sum())
    F, turned = F[~dropped], turned[~dropped]
    if split:
        # weld back the split copies where that leaves the kept surface manifold: a fin
        # cut off along an edge leaves a slit in the main sheet otherwise
        welded = original[F]
        if igl.is_edge_manifold(welded)[0] and igl.is_vertex_manifold(welded).all():
            V, F = _compact(_first_copy(V, original), welded)
        else:
            V, F = _compact(V, F)
    else:
        V, F = _compact(V, F)

    FF, _ = igl.bfs_orient(F)
    if not _consistent(FF):
        raise WindingError(f"{where}: the surface is not orientable (Moebius-like); cannot repair")
    turned ^= (FF != F).any(axis=1)
    closed = len(_rim_edges(FF)) == 0
    if (_signed_volume(V, FF) < 0) if closed else (2 * int(turned.sum()) > len(F)):
        FF, turned = FF[:, ::-1], ~turned  # outward; open: the orientation most faces had
    info["reoriented_faces"] = int(turned.sum())
    info["closed"] = closed
    return V, np.ascontiguousarray(FF), info


def _first_copy(V_split: Float, original: Int) -> Float:
    """Vertex positions indexed by original id (the copies of a split vertex coincide)."""
    out = np.zeros((int(original.max()) + 1, 3))
    out[original] = V_split
    return out


def edge_scale(V: Float, F: Int) -> float:
    """A mesh's edge length: the median edge (``validate.clean``'s scale), or for needles
    the edge of equilateral faces of its mean area, where that is shorter by more than
    REMESH_BAND: a CAD export's strips are needles whose median edge is the strips'
    length (0.3 m for 0.15 mm wide strips, each face a sliver at that scale), where a
    scan's faces give 0.84-1.03 of the median."""
    median = float(np.median(igl.edge_lengths(V, F)))
    mean_area = float(igl.doublearea(V, F).sum()) / 2 / max(len(F), 1)
    equilateral = float(np.sqrt(mean_area / (np.sqrt(3) / 4)))
    return equilateral if equilateral < median / REMESH_BAND else median


def _drop_degenerate(V: Float, F: Int, scale: float) -> tuple[Float, Int, int]:
    """Drop faces with a repeated vertex; collapse the shortest edge of zero-area ones and
    of slivers at ``scale`` (``validate.thin_faces``: a cap's apex joins the nearer end
    of its long edge, which restores the faces it split)."""
    dropped = 0
    for _ in range(8):
        repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 0] == F[:, 2])
        dropped += int(repeated.sum())
        F = F[~repeated]
        tiny = np.flatnonzero(np.logical_or(*thin_faces(V, F, scale)))
        if tiny.size == 0:
            break
        # collapse each such face's shortest edge (the needle's or the cap's)
        tri = F[tiny]
        pairs = np.stack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]], axis=1)  # (k, 3, 2)
        length = np.linalg.norm(V[pairs[..., 0]] - V[pairs[..., 1]], axis=2)
        short = pairs[np.arange(len(tri)), np.argmin(length, axis=1)]
        g = sp.coo_matrix((np.ones(len(short)), (short[:, 0], short[:, 1])), shape=(len(V),) * 2)
        _, lab = connected_components(g, directed=False)
        first = np.full(int(lab.max()) + 1, len(V))
        np.minimum.at(first, lab, np.arange(len(V)))
        roots = first[lab]
        F = roots[F]
    return _compact(V, F) + (dropped,)


def _compact(V: Float, F: Int) -> tuple[Float, Int]:
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return np.ascontiguousarray(V[used]), np.ascontiguousarray(remap[F].astype(np.int64))


def _edge_face_counts(F: Int) -> Int:
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return np.asarray(counts, dtype=np.int64)


def _rim_edges(F: Int) -> Int:
    """(B, 2) boundary edges (edges with one face)."""
    return np.asarray(igl.boundary_facets(F)[0], dtype=np.int64).reshape(-1, 2)


def _consistent(F: Int) -> bool:
    """A consistent winding uses each directed edge at most once."""
    d = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, counts = np.unique(d, axis=0, return_counts=True)
    return bool(np.all(counts == 1))


def _signed_volume(V: Float, F: Int) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# -- holes -----------------------------------------------------------------------------


def fill_holes(V: Float, F: Int, max_diameter: float) -> tuple[Float, Int, dict[str, Any]]:
    """Fill every boundary loop but the longest (the rim) whose diameter (perimeter / pi)
    is at most ``max_diameter``: a Delaunay triangulation in the hole's best-fit plane at
    the surrounding edge length, interior vertices placed by a biharmonic solve
    (a minimal-curvature patch, continuous in the tangent plane with its 2-ring).

    An outline that passes a point twice (two dropouts touching at a vertex, a
    figure-eight, a hole touching the rim at one vertex: the repair split the vertex
    into one copy per fan) is split there into simple loops, each filled or left as a
    plain hole would be, the copies joined where a fill joins their fans; the rim is
    the longest of all the loops.

    Returns:
        V, F and a report: the holes filled (centre, diameter; a pinched outline's also
        where it was pinched and how many loops were filled) and those left (centre,
        diameter, why: larger than ``max_diameter``, or why it cannot be triangulated).
    """
    info: dict[str, Any] = {"filled": [], "left": []}
    if len(F) and not np.asarray(igl.is_vertex_manifold(F)).all():
        # (a crop can pinch a vertex; libigl traces loops through one fan per vertex)
        SF, SVI = igl.split_nonmanifold(F)
        V, F = _compact(V[SVI], np.asarray(SF, dtype=np.int64))
    loops = [np.asarray(lp, dtype=np.int64) for lp in igl.boundary_loop_all(F)]
    if not loops:
        return V, F, info
    # the copies of a split vertex coincide: a point's key is its position
    _, key = np.unique(V, axis=0, return_inverse=True)
    key = key.ravel()
    outlines = [_simple_loops(lp, key) for lp in loops]
    perim = [[_perimeter(V, sub) for sub in subs] for subs in outlines]
    rim = max(
        ((k, j) for k, ps in enumerate(perim) for j in range(len(ps))),
        key=lambda kj: perim[kj[0]][kj[1]],
    )
    h = float(np.median(np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1)))
    pinched = False
    for k, (lp, subs) in enumerate(zip(loops, outlines, strict=True)):
        if len(subs) == 1:
            if k == rim[0]:
                continue
            V, F, why = _fill_loop(V, F, lp, h, perim[k][0], max_diameter)
            entry = _hole_entry(V, lp, perim[k][0])
            if why:
                info["left"].append({**entry, "why": why})
            else:
                info["filled"].append(entry)
            continue
        # pinched: join the copies of each point the outline passes twice, then fill
        # each loop on its own (a loop of two points is a slit: joining closes it)
        junction = _junctions(lp, key, len(V))
        F_before, n_before = F, len(V)
        F = junction[F]
        filled: list[Int] = []
        left: list[dict[str, Any]] = []
        for j, sub in enumerate(subs):
            sub = junction[sub]
            if (k, j) == rim or len(sub) < 3:
                continue
            V, F, why = _fill_loop(V, F, sub, h, perim[k][j], max_diameter)
            if why:
                left.append({**_hole_entry(V, sub, perim[k][j]), "why": why})
            else:
                filled.append(sub)
        if not _edge_manifold_at(F, np.unique(junction[lp][junction[lp] != lp])):
            # (the copies' fans share an edge: joined, it would have three faces)
            V, F = V[:n_before], F_before
            twice = len(lp) - len(np.unique(key[lp]))
            info["left"].append(
                {
                    **_hole_entry(V, lp, sum(perim[k])),
                    "why": f"its outline passes {twice} point(s) twice (a dropout "
                    "pinched at a vertex) and its loops cannot be joined there",
                }
            )
            continue
        pinched = True
        info["left"] += left
        if filled:
            ids = np.concatenate(filled)
            points = np.unique(V[lp][np.bincount(key[lp])[key[lp]] > 1], axis=0)
            info["filled"].append(
                {
                    **_hole_entry(V, ids, sum(_perimeter(V, s) for s in filled)),
                    "pinched_at": points.tolist(),
                    "loops": len(filled),
                }
            )
    if pinched:
        # the copies whose fans no fill joined stay apart: one per fan left
        F = np.ascontiguousarray(F)
        if not np.asarray(igl.is_vertex_manifold(F)).all():
            SF, SVI = igl.split_nonmanifold(F)
            V, F = V[SVI], np.asarray(SF, dtype=np.int64)
        V, F = _compact(V, F)
    return V, np.ascontiguousarray(F), info


def _perimeter(V: Float, loop: Int) -> float:
    return float(np.linalg.norm(V[loop] - V[np.roll(loop, -1)], axis=1).sum())


def _hole_entry(V: Float, loop: Int, perimeter: float) -> dict[str, Any]:
    return {"centre": V[loop].mean(axis=0).tolist(), "diameter_mm": perimeter / np.pi * 1e3}


def _fill_loop(
    V: Float, F: Int, loop: Int, h: float, perimeter: float, max_diameter: float
) -> tuple[Float, Int, str]:
    """V, F with the simple ``loop`` filled and faired, or unchanged and why not."""
    if perimeter / np.pi > max_diameter:
        return V, F, LARGER
    patch = _triangulate_hole(V, F, loop, h)
    if isinstance(patch, str):
        return V, F, patch
    P_new, F_new = patch
    n0 = len(V)
    V = np.vstack([V, P_new])
    F = np.vstack([F, F_new])
    if len(P_new):
        V = _fair(V, F, np.arange(n0, len(V)))
    return V, F, ""


def _simple_loops(loop: Int, key: Int) -> list[Int]:
    """A closed walk cut into simple loops where it passes a point (``key``) again: each
    time the walk comes back to a point, the stretch since its last visit is a loop
    (its vertex ids as the walk has them; the first is the point's earlier copy)."""
    stack: list[int] = []
    at: dict[int, int] = {}
    out: list[Int] = []
    for v in loop.tolist():
        i = at.get(int(key[v]))
        if i is None:
            at[int(key[v])] = len(stack)
            stack.append(v)
            continue
        out.append(np.asarray(stack[i:], dtype=np.int64))
        for w in stack[i + 1 :]:
            del at[int(key[w])]
        del stack[i + 1 :]
    out.append(np.asarray(stack, dtype=np.int64))
    return out


def _junctions(loop: Int, key: Int, n: int) -> Int:
    """The ids 0..n-1 with each copy of a point ``loop`` passes more than once replaced
    by its first copy in ``loop``; other ids unchanged (``key``: the point of each id
    the loops were traced with; later ones are the fills')."""
    out = np.arange(n, dtype=np.int64)
    first: dict[int, int] = {}
    for v in loop.tolist():
        out[v] = first.setdefault(int(key[v]), v)
    return out


def _edge_manifold_at(F: Int, vertices: Int) -> bool:
    """No edge at ``vertices`` has more than two faces."""
    at = np.isin(F, vertices).any(axis=1)
    return bool(len(vertices) == 0 or np.all(_edge_face_counts(F[at]) <= 2))


def _triangulate_hole(V: Float, F: Int, loop: Int, h: float) -> tuple[Float, Int] | str:
    """New vertices (K, 3) and faces for one simple loop (``_simple_loops``), or why it
    cannot be filled (not simple in its plane)."""
    P = V[loop]
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c)
    e1, e2 = vt[0], vt[1]
    Q = np.column_stack([(P - c) @ e1, (P - c) @ e2])  # (n, 2)
    n = len(loop)
    lo, hi = Q.min(axis=0), Q.max(axis=0)
    ys = np.arange(lo[1] + h / 2, hi[1], h * np.sqrt(3) / 2)
    rows = []
    for i, y in enumerate(ys):  # hex lattice at the surrounding edge length
        x = np.arange(lo[0] + (i % 2) * h / 2, hi[0], h)
        rows.append(np.column_stack([x, np.full(len(x), y)]))
    inner = np.vstack(rows) if rows else np.zeros((0, 2))
    if len(inner):
        inner = inner[_inside(inner, Q) & (_distance_to_polygon(inner, Q) > 0.5 * h)]
    pts = np.vstack([Q, inner])
    not_simple = "its outline is not simple seen along its mean normal (a hole over a fold)"
    try:
        tri = Delaunay(pts).simplices.astype(np.int64)
    except Exception:  # qhull refuses degenerate (collinear) outlines
        return not_simple
    tri = tri[_inside(pts[tri].mean(axis=1), Q)]
    # the outline must come out as edges and the count must be that of a disk
    want = {
        (min(a, b), max(a, b)) for a, b in zip(range(n), np.roll(np.arange(n), -1), strict=True)
    }
    have = {
        (min(a, b), max(a, b)) for t in tri for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))
    }
    if not want <= have or len(tri) != n + 2 * len(inner) - 2:
        # (Delaunay's triangles need not keep a simple outline's edges where it is
        # concave: the fill is unconstrained)
        return not_simple if _crosses_itself(Q) else "its outline is too concave to fill"
    ids = np.concatenate([loop, len(V) + np.arange(len(inner))])
    F_new = ids[tri]
    # orientation: a loop edge a->b used by an old face is b->a in the new one
    a, b = int(loop[0]), int(loop[1])
    old_dir = np.any((F == a) & (np.roll(F, -1, axis=1) == b))
    new_dir = np.any((F_new == a) & (np.roll(F_new, -1, axis=1) == b))
    if old_dir == new_dir:
        F_new = F_new[:, ::-1]
    P_new = c + inner[:, :1] * e1 + inner[:, 1:] * e2
    return P_new, np.ascontiguousarray(F_new)


def _crosses_itself(poly: Float) -> bool:
    """Whether two edges of the closed polygon (n, 2) that share no corner cross."""
    a, b = poly, np.roll(poly, -1, axis=0)
    n = len(poly)

    def side(p: Float, q: Float, r: Float) -> Float:  # sign of (q - p) x (r - p)
        d1, d2 = q - p, r - p
        return np.sign(d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0])

    i, j = np.triu_indices(n, 2)
    i, j = i[(j - i) < n - 1], j[(j - i) < n - 1]  # (the last edge meets the first)
    cross = (side(a[i], b[i], a[j]) * side(a[i], b[i], b[j]) < 0) & (
        side(a[j], b[j], a[i]) * side(a[j], b[j], b[i]) < 0
    )
    return bool(cross.any())


def _inside(X: Float, poly: Float) -> NDArray[np.bool_]:
    """Even-odd point-in-polygon test of points X (K, 2) against the closed polygon (n, 2)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    x, y = X[:, :1], X[:, 1:]
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return np.asarray(np.sum(crosses & (x < xs), axis=1) % 2 == 1)


def _distance_to_polygon(X: Float, poly: Float) -> Float:
    a, d = poly, np.roll(poly, -1, axis=0) - poly
    t = np.clip(np.einsum("knj,nj->kn", X[:, None] - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    foot = a + t[..., None] * d
    return np.asarray(np.linalg.norm(X[:, None] - foot, axis=2).min(axis=1))


def _fair(V: Float, F: Int, free: Int) -> Float:
    """Biharmonic positions of the ``free`` vertices, the rest fixed (solved on the faces
    within two rings of them)."""
    mask = np.zeros(len(V), dtype=bool)
    mask[free] = True
    for _ in range(3):
        mask[F[mask[F].any(axis=1)].ravel()] = True
    sub = F[mask[F].all(axis=1)]
    Vs, Fs = _compact(V, sub)
    used = np.flatnonzero(np.bincount(sub.ravel(), minlength=len(V)) > 0)
    local = -np.ones(len(V), dtype=np.int64)
    local[used] = np.arange(len(used))
    is_free = np.zeros(len(used), dtype=bool)
    is_free[local[free]] = True
    b = np.flatnonzero(~is_free)
    X = igl.harmonic(Vs, Fs, b, np.ascontiguousarray(Vs[b]), 2)
    out = V.copy()
    out[free] = X[local[free]]
    return out


# -- region of interest ----------------------------------------------------------------


def crop_ball(V: Float, F: Int, centre: Float, radius: float) -> tuple[Float, Int]:
    """Faces with every vertex within ``radius`` of ``centre``, the component nearest it."""
    inside = np.linalg.norm(V - centre, axis=1) <= radius
    Fc = F[inside[F].all(axis=1)]
    if len(Fc) == 0:
        return V[:0], Fc
    Vc, Fc = _compact(V, Fc)
    _, comp = igl.facet_components(Fc)
    _, face, _ = igl.point_mesh_squared_distance(centre[None], Vc, Fc)
    return _compact(Vc, Fc[comp == comp[face[0]]])


def geodesic_from(V: Float, F: Int, point: Float) -> Float:
    """Geodesic distance of each vertex from the surface point ``point`` (3,): from the
    nearest vertex of its face, plus that vertex's offset. Exact (libigl, MMP) up to
    GEODESIC_EXACT_MAX_FACES faces, whose cost grows steeply; above, libigl's heat
    method (t = h^2; within about 2-4% at 8 cm, docs/geometry.md)."""
    _, face, cp = igl.point_mesh_squared_distance(point[None], V, F)
    f = F[face[0]]
    src = int(f[np.argmin(np.linalg.norm(V[f] - cp[0], axis=1))])
    if len(F) <= GEODESIC_EXACT_MAX_FACES:
        none = np.zeros(0, dtype=np.int64)
        d = igl.exact_geodesic(V, F, np.array([src]), none, np.arange(len(V)), none)
    else:
        data = igl.HeatGeodesicsData()
        igl.heat_geodesics_precompute(V, F, float(igl.avg_edge_length(V, F)) ** 2, data)
        d = igl.heat_geodesics_solve(data, np.array([src], dtype=np.int64))
    return np.asarray(d, dtype=np.float64) + float(np.linalg.norm(V[src] - cp[0]))


def disk_area(V: Float, F: Int, d: Float, radius: float) -> float:
    """Area of {d <= radius} with d linear on each face (exact for the linear field)."""
    s = np.sort(d[F], axis=1)
    a, b, c = s[:, 0], s[:, 1], s[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        low = np.where(b > a, (radius - a) ** 2 / ((b - a) * (c - a)), 1.0)
        high = np.where(c > b, 1.0 - (c - radius) ** 2 / ((c - a) * (c - b)), 1.0)
    frac = np.where(radius <= a, 0.0, np.where(radius >= c, 1.0, np.where(radius <= b, low, high)))
    return float(np.sum(np.nan_to_num(frac) * igl.doublearea(V, F) / 2))


def cut_disk(
    V: Float, F: Int, d: Float, radius: float, where: str
) -> tuple[Float, Int, dict[str, Any]]:
    """The faces within geodesic distance ``radius`` (all three vertices), cleaned along
    edges into one disk: the piece holding the centre, enclosed islands added, ears
    (faces hanging on one edge) removed and notches (faces with two edges on the disk)
    added, pinched vertices closed. If that is not a disk, the radius shrinks by
    ROI_SHRINK until it is.

    Raises:
        PrepareError: no disk down to ROI_SHRINK ** ROI_RETRIES of the radius.
    """
    # work on the faces near the disk: what lies beyond touches this piece's rim and so
    # counts as outside, as it would on the whole mesh
    near = d[F].min(axis=1) <= radius * 1.05
    F = F[near]
    TT = np.asarray(igl.triangle_triangle_adjacency(F)[0], dtype=np.int64)
    seed = int(np.argmin(d[F].max(axis=1)))
    area = np.asarray(igl.doublearea(V, F), dtype=np.float64) / 2
    r = radius
    why = ""
    for attempt in range(ROI_RETRIES + 1):
        sel = _clean_selection(F, TT, np.asarray((d[F] <= r).all(axis=1)), seed, area)
        Fs = F[sel]
        local = -np.ones(len(F), dtype=np.int64)
        local[sel] = np.arange(int(sel.sum()))
        TTs = np.where(TT >= 0, local[np.maximum(TT, 0)], -1)[sel]
        why = _disk_defect(Fs, len(V), TTs)
        if not why:
            Vd, Fd = _compact(V, Fs)
            return Vd, Fd, {"radius_used_mm": r * 1e3, "shrunk": attempt}
        r *= ROI_SHRINK
    raise PrepareError(
        f"{where}: the region of interest is not a disk even at radius {r / ROI_SHRINK * 1e3:.1f}"
        f" mm ({why}); move the centre or choose a smaller radius"
    )


def _clean_selection(
    F: Int, TT: Int, sel: NDArray[np.bool_], seed: int, area: Float
) -> NDArray[np.bool_]:
    sel = sel.copy()
    if not sel[seed]:
        return sel & False
    for _ in range(20):
        before = sel.copy()
        sel = _component_of(F, TT, sel, seed)
        sel = _add_islands(F, TT, sel, area)
        for _ in range(10):  # notches in, then ears out, until nothing changes
            nb = np.where(TT >= 0, sel[np.maximum(TT, 0)], False).sum(axis=1)
            grow = ~sel & (nb >= 2)
            sel |= grow
            nb = np.where(TT >= 0, sel[np.maximum(TT, 0)], False).sum(axis=1)
            ears = sel & (nb <= 1)
            ears[seed] = False
            sel &= ~ears
            if not grow.any() and not ears.any():
                break
        pinched = _pinched(F, TT, sel)
        if pinched.size:  # close them: add their faces
            sel |= np.isin(F, pinched).any(axis=1)
        if np.array_equal(sel, before):
            break
    return _component_of(F, TT, sel, seed)


def _component_of(F: Int, TT: Int, sel: NDArray[np.bool_], seed: int) -> NDArray[np.bool_]:
    A = _face_graph(TT, sel)
    _, lab = connected_components(A, directed=False)
    return np.asarray(sel & (lab == lab[seed]), dtype=np.bool_)


def _add_islands(F: Int, TT: Int, sel: NDArray[np.bool_], area: Float) -> NDArray[np.bool_]:
    """Add the small unselected pieces the selection encloses: not the largest, none
    touching the rim, none above ISLAND_FRACTION of the selection's area."""
    out = ~sel
    if not out.any():
        return sel
    _, lab = connected_components(_face_graph(TT, out), directed=False)
    sizes = np.bincount(lab[out], weights=area[out], minlength=int(lab.max()) + 1)
    # the outside is the largest unselected piece; on an open mesh also any touching the rim
    outside = np.zeros(len(sizes), dtype=bool)
    outside[int(np.argmax(sizes))] = True
    rim = out & (TT < 0).any(axis=1)
    outside[np.unique(lab[rim])] = True
    outside |= sizes > ISLAND_FRACTION * float(area[sel].sum())
    return np.asarray(sel | (out & ~outside[lab]), dtype=np.bool_)


def _face_graph(TT: Int, mask: NDArray[np.bool_]) -> sp.csr_matrix:
    m = len(TT)
    i = np.repeat(np.arange(m), 3)
    j = TT.ravel()
    ok = (j >= 0) & mask[i] & mask[np.maximum(j, 0)]
    return sp.csr_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(m, m))


def _rim_of(F: Int, TT: Int, sel: NDArray[np.bool_]) -> Int:
    """(B, 2) edges of the selected faces whose other side is not selected."""
    open_side = sel[:, None] & ((TT < 0) | ~sel[np.maximum(TT, 0)])
    f, k = np.nonzero(open_side)
    return np.column_stack([F[f, k], F[f, (k + 1) % 3]])


def _pinched(F: Int, TT: Int, sel: NDArray[np.bool_]) -> Int:
    """Vertices where the selection's faces form several fans (on an edge-manifold mesh:
    more than two rim edges meet there)."""
    rim = _rim_of(F, TT, sel)
    count = np.bincount(rim.ravel(), minlength=int(F.max()) + 1) if len(rim) else np.zeros(1)
    return np.flatnonzero(count > 2)


def _disk_defect(F: Int, n_vertices: int, TT: Int | None = None) -> str:
    """'' for a disk (one piece, one boundary loop, Euler characteristic 1), else why not.
    ``TT``: the faces' adjacency, if known (faster)."""
    if len(F) == 0:
        return "no face within the radius"
    if TT is None:
        TT = np.asarray(igl.triangle_triangle_adjacency(F)[0], dtype=np.int64)
    every = np.ones(len(F), dtype=bool)
    if _pinched(F, TT, every).size:
        return "pinched vertices"
    n_comp, _ = igl.facet_components(F)
    loops = len(igl.boundary_loop_all(F))
    Vn = len(np.unique(F))
    E = (3 * len(F) + len(_rim_of(F, TT, every))) // 2
    euler = Vn - E + len(F)
    if n_comp != 1 or loops != 1 or euler != 1:
        return f"{n_comp} pieces, {loops} boundary loops, Euler characteristic {euler}"
    return ""


# -- remesh and denoise ----------------------------------------------------------------


def remesh(V: Float, F: Int, h: float, where: str) -> tuple[Float, Int, str]:
    """Bring the median edge to about ``h``: libigl's shortest-edge decimation (midpoint
    collapses, topology kept) to the count of equilateral faces of edge h where the
    mesh is finer by more than REMESH_BAND, trimesh's midpoint subdivision where it is
    coarser. Needles (``edge_scale`` below the median edge: a CAD export's strips), which
    that subdivision keeps as needles, are decimated to 2 area / (h median) faces first,
    which widens them to about h, their edges above SPLIT_RATIO h split at their
    midpoints (``split_long_edges``: a needle's split along also halves its width at
    each diagonal it bisects, 8 times h's count of faces for strips h wide) and the
    result decimated to h's count.

    Returns:
        V, F and what was done ("subdivided", "decimated", both or "kept").

    Raises:
        PrepareError: the split would make more than MAX_SPLIT_FACES faces.
    """
    area = float(igl.doublearea(V, F).sum() / 2)
    median = float(np.median(igl.edge_lengths(V, F)))
    target = max(4, int(area / (np.sqrt(3) / 4 * h * h)))
    if median > REMESH_BAND * h and edge_scale(V, F) < median:  # needles
        Vd, Fd = _decimate(V, F, int(2 * area / (h * median)))
        Vd, Fd = split_long_edges(Vd, Fd, SPLIT_RATIO * h, where)
        Vd, Fd = _decimate(Vd, Fd, target)
        return keep_rim(V, F, Vd, Fd, h), Fd, "subdivided and decimated"
    if median < h / REMESH_BAND:
        Vd, Fd = _decimate(V, F, target)
        return keep_rim(V, F, Vd, Fd, h), Fd, "decimated"
    if median > REMESH_BAND * h:
        Vs, Fs = trimesh.remesh.subdivide_to_size(V, F, max_edge=REMESH_BAND * h)  # type: ignore[no-untyped-call]
        return _compact(np.asarray(Vs, float), np.asarray(Fs, np.int64)) + ("subdivided",)
    return V, F, "kept"


def _decimate(V: Float, F: Int, faces: int) -> tuple[Float, Int]:
    """libigl's shortest-edge decimation to ``faces`` (at least 4), if fewer."""
    if len(F) <= max(4, faces):
        return V, F
    Vd, Fd, _, _ = igl.decimate(np.asfortranarray(V), np.asfortranarray(F, np.int32), max(4, faces))
    return np.ascontiguousarray(Vd), np.ascontiguousarray(Fd, dtype=np.int64)


def keep_rim(V0: Float, F0: Int, V: Float, F: Int, h: float) -> Float:
    """The decimated (V, F)'s rim vertices moved back onto the rim of (V0, F0): libigl's
    decimation collapses an edge to its midpoint, and an edge from the rim inward moves
    the rim in by up to half an edge (the phantom at 4 mm: 2 mm, 0.9% of its area). Each
    goes to the nearest point of the input's rim, within ``h``; at a corner of the input's
    rim (``rim_corners``) the nearest rim vertex goes onto the corner. A vertex whose move
    would turn a face by more than 60 degrees or make a face angle below RIM_MIN_ANGLE
    (and below the face's own) stays where it was.

    Returns:
        V with its rim vertices moved.
    """
    e0, e = _rim_edges(F0), _rim_edges(F)
    if len(e0) == 0 or len(e) == 0:
        return V
    rim = np.unique(e.ravel())
    rim0 = np.unique(e0.ravel())
    # the nearest point on the input's rim: on a segment at one of the nearest rim vertices
    seg = np.full((len(V0), 2), -1, dtype=np.int64)
    seg[e0[:, 0], 0] = np.arange(len(e0))
    seg[e0[:, 1], 1] = np.arange(len(e0))
    _, near = cKDTree(V0[rim0]).query(V[rim], k=min(8, len(rim0)))
    cand = seg[rim0[near.reshape(len(rim), -1)]].reshape(len(rim), -1)
    cand = np.where(cand >= 0, cand, np.max(cand, axis=1, keepdims=True))
    a, d = V0[e0[cand, 0]], V0[e0[cand, 1]] - V0[e0[cand, 0]]
    X = V[rim][:, None]
    dd = np.maximum(np.einsum("kmj,kmj->km", d, d), np.finfo(float).tiny)
    t = np.clip(np.einsum("kmj,kmj->km", X - a, d) / dd, 0, 1)
    foot = a + t[..., None] * d
    dist = np.linalg.norm(X - foot, axis=2)
    # each loop of the rim onto the input's loop most of its vertices are nearest to (a
    # hole left near the outer rim keeps to its own outline)
    loop0 = _rim_loop_ids(e0, len(V0))
    _, loop = np.unique(_rim_loop_ids(e, len(V))[rim], return_inverse=True)
    seg_loop = loop0[e0[cand, 0]]
    nearest = seg_loop[np.arange(len(rim)), np.argmin(dist, axis=1)]
    ids, nearest = np.unique(nearest, return_inverse=True)  # (dense votes: loops only)
    votes = np.zeros((int(loop.max()) + 1, len(ids)))
    np.add.at(votes, (loop, nearest), 1.0)
    mine = ids[np.argmax(votes, axis=1)][loop]
    dist = np.where(seg_loop == mine[:, None], dist, np.inf)
    best = np.argmin(dist, axis=1)
    target = foot[np.arange(len(rim)), best]
    corners = rim_corners(V0, F0, h)
    if corners.size:
        gap, j = cKDTree(V[rim]).query(V0[corners])
        for i in np.argsort(-gap):  # (two corners at one vertex: the nearer wins)
            if mine[j[i]] == loop0[corners[i]]:
                target[j[i]] = V0[corners[i]]
    move = np.isfinite(dist[np.arange(len(rim)), best])
    move &= np.linalg.norm(target - V[rim], axis=1) <= h
    out = V.copy()
    n0 = igl.per_face_normals(V, F, np.array([0.0, 0.0, 1.0]))
    a0 = np.asarray(igl.internal_angles(V, F)).min(axis=1)
    for _ in range(8):
        out[rim] = np.where(move[:, None], target, V[rim])
        turned = np.einsum("ij,ij->i", n0, igl.per_face_normals(out, F, n0[0])) < 0.5
        a1 = np.asarray(igl.internal_angles(out, F)).min(axis=1)
        bad = turned | ((a1 < RIM_MIN_ANGLE) & (a1 < a0))
        stay = np.isin(rim, F[bad]) & move
        if not stay.any():
            break
        move &= ~stay
    out[rim] = np.where(move[:, None], target, V[rim])
    return out


def _rim_loop_ids(e: Int, n: int) -> Int:
    """Each vertex's loop of the rim edges ``e`` (a label; vertices off the rim: their own)."""
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return np.asarray(connected_components(g, directed=False)[1], dtype=np.int64)


def rim_corners(V: Float, F: Int, h: float, chamfer: float | None = None) -> Int:
    """Rim vertices at a corner: where the rim's chords of length L (RIM_CORNER_CHORD of
    its median edge, at least ``h``, at most a 16th of its loop) that end L/2 before it
    and start L/2 after it turn by more than RIM_CORNER; of such a corner's vertices
    (within L of each other) the one where the chords to the rim points h before and
    after it turn most, and given ``chamfer``, those within ``chamfer`` median edges as
    near to where the corner's sides meet as the nearest (a corner the cut chamfered
    has two of about the same turn: the smoothing holding one cuts the other off by a
    third of an edge)."""
    out = []
    for lp in igl.boundary_loop_all(F):
        lp = np.asarray(lp, dtype=np.int64)
        P = V[lp]
        step = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
        total = float(step.sum())
        if total <= 4 * h:
            continue
        edge = float(np.median(step))
        # (at most a 16th of the loop: a circle's chords so far apart turn by 45 degrees,
        # a circle of 34 edges turns by 61 over chords of 3 edges)
        L = min(max(h, RIM_CORNER_CHORD * edge), total / 16)
        s = np.concatenate([[0.0], np.cumsum(step)[:-1]])
        S, Q = np.concatenate([s - total, s, s + total]), np.vstack([P, P, P])
        a0, a1 = _along(S, Q, s - 1.5 * L), _along(S, Q, s - 0.5 * L)
        b0, b1 = _along(S, Q, s + 0.5 * L), _along(S, Q, s + 1.5 * L)
        corner = np.flatnonzero(_turn(a1 - a0, b1 - b0) > RIM_CORNER)
        window = np.searchsorted(S, np.column_stack([s - L, s + L]), side="left")[corner]
        off = np.full(len(P), np.inf)
        ahead = np.linspace(0.5 * L, 2.0 * L, 16)
        for i in corner if chamfer is not None else ():
            # the corner's sides seen from this vertex: lines fitted to the rim from L/2
            # to 2L before and after it (a chord's two points are a zigzag's, not a side's)
            X = _meet(*_line(_along(S, Q, s[i] - ahead)), *_line(_along(S, Q, s[i] + ahead)))
            off[i] = np.linalg.norm(P[i] - X[0])
        sharp = np.full(len(P), -1.0)
        sharp[corner] = _turn(P - _along(S, Q, s - h), _along(S, Q, s + h) - P)[corner]
        off3, sharp3 = np.concatenate([off, off, off]), np.concatenate([sharp, sharp, sharp])
        for i, (lo, hi) in zip(corner, window, strict=True):
            if sharp[i] >= sharp3[lo : hi + 1].max() or (
                chamfer is not None and off[i] <= off3[lo : hi + 1].min() + chamfer * edge
            ):
                out.append(int(lp[i]))
    return np.asarray(out, dtype=np.int64)


def _line(X: Float) -> tuple[Float, Float]:
    """Two points (1, 3) of the least-squares line through the points X (K, 3)."""
    c = X.mean(axis=0)
    d = np.linalg.svd(X - c)[2][0]
    return c[None], (c + d)[None]


def _meet(a0: Float, a1: Float, b0: Float, b1: Float) -> Float:
    """Where the lines through a0, a1 and through b0, b1 (rows, (K, 3)) meet: the
    midpoint of their closest points (they are not parallel)."""
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    a, b, c = (np.einsum("ij,ij->i", x, y) for x, y in ((d1, d1), (d1, d2), (d2, d2)))
    d, e = np.einsum("ij,ij->i", d1, r), np.einsum("ij,ij->i", d2, r)
    den = np.maximum(a * c - b * b, np.finfo(float).tiny)
    t, u = (b * e - c * d) / den, (a * e - b * d) / den
    return np.asarray(0.5 * (a0 + t[:, None] * d1 + b0 + u[:, None] * d2))


def _along(S: Float, Q: Float, t: Float) -> Float:
    """The points (K, 3) at arc lengths t of the polyline Q whose vertices are at S."""
    return np.column_stack([np.interp(t, S, Q[:, k]) for k in range(3)])


def _turn(u: Float, w: Float) -> Float:
    """The angle between the rows of u and w (K, 3), rad."""
    cos = np.einsum("ij,ij->i", u, w) / (
        np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1) + 1e-300
    )
    return np.asarray(np.arccos(np.clip(cos, -1.0, 1.0)))


def split_long_edges(V: Float, F: Int, max_edge: float, where: str) -> tuple[Float, Int]:
    """Longest-edge bisection (Rivara) until no edge is longer than ``max_edge``: each
    round splits the longest edge of each face above it at its midpoint, and the longest
    edge of every face that then has a split edge (so each face is cut from its longest
    edge: into 2, 3 or 4, never a hanging vertex). A needle's long edges are halved, its
    short one kept, where trimesh's 1-to-4 subdivision halves both and keeps needles;
    the angles stay at least half the input's (Rivara's bound).

    Raises:
        PrepareError: more than MAX_SPLIT_FACES faces.
    """
    while True:
        directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        pairs, eid = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True)
        eid = eid.reshape(-1, 3)  # face f's edge k joins its corners k and k + 1
        length = np.linalg.norm(V[pairs[:, 0]] - V[pairs[:, 1]], axis=1)
        rows = np.arange(len(F))
        longest = np.argmax(length[eid], axis=1)
        split = np.zeros(len(pairs), dtype=bool)
        split[eid[rows, longest][length[eid[rows, longest]] > max_edge]] = True
        if not split.any():
            return V, F
        while True:  # a face with a split edge has its longest split too
            more = split[eid].any(axis=1) & ~split[eid[rows, longest]]
            if not more.any():
                break
            split[eid[more, longest[more]]] = True
        mid = np.full(len(pairs), -1, dtype=np.int64)
        mid[split] = len(V) + np.arange(int(split.sum()))
        V = np.vstack([V, 0.5 * (V[pairs[split, 0]] + V[pairs[split, 1]])])
        turn = (longest[:, None] + np.arange(3)) % 3  # corners a, b, c: a-b the longest
        a, b, c = (F[rows, turn[:, k]] for k in range(3))
        m, n, p = (mid[eid[rows, turn[:, k]]] for k in range(3))  # on a-b, b-c, c-a
        cut = m >= 0
        keep = F[~cut]
        a, b, c, m, n, p = (x[cut] for x in (a, b, c, m, n, p))
        # (a, m, c) and (m, b, c), each cut again where its other edge is split
        right = np.where(
            (n >= 0)[:, None],
            np.column_stack([m, b, n, m, n, c]),
            np.column_stack([m, b, c, m, b, c]),
        ).reshape(-1, 2, 3)
        left = np.where(
            (p >= 0)[:, None],
            np.column_stack([a, m, p, p, m, c]),
            np.column_stack([a, m, c, a, m, c]),
        ).reshape(-1, 2, 3)
        halves = np.concatenate([left[:, 0], right[:, 0], left[p >= 0, 1], right[n >= 0, 1]])
        F = np.ascontiguousarray(np.vstack([keep, halves]))
        if len(F) > MAX_SPLIT_FACES:
            raise PrepareError(
                f"{where}: splitting its edges to {max_edge / SPLIT_RATIO * 1e3:.3g} mm makes "
                f"more than {MAX_SPLIT_FACES} faces on the way: give a longer --edge"
            )


def smooth(V: Float, F: Int, iterations: int) -> Float:
    """Taubin lambda|mu smoothing (trimesh) with uniform weights; rim vertices average
    their two rim neighbours only, so an open surface does not shrink from its rim, and
    its corners (``rim_corners`` at the median edge, each with the vertices of its
    chamfer) stay."""
    if iterations <= 0:
        return V
    n = len(V)
    e = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    bnd = _rim_edges(F)
    on_rim = np.zeros(n, dtype=bool)
    if len(bnd):
        on_rim[bnd.ravel()] = True
        be = np.sort(bnd, axis=1)
        e = np.vstack([e[~on_rim[e].any(axis=1) | ~on_rim[e].all(axis=1)], be])
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    keep = ~on_rim[i] | on_rim[j]  # a rim vertex listens to rim neighbours only
    # and a corner of the rim to itself: averaged along the rim it cuts the corner off
    # (a square's by 0.6 of an edge in 40 steps)
    held = np.zeros(n, dtype=bool)
    if len(bnd):
        held[rim_corners(V, F, float(np.median(igl.edge_lengths(V, F))), chamfer=1.0)] = True
    keep &= ~held[i]
    i = np.concatenate([i[keep], np.flatnonzero(held)])
    j = np.concatenate([j[keep], np.flatnonzero(held)])
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    L = sp.diags(1.0 / np.maximum(deg, 1)) @ A
    mesh = trimesh.Trimesh(V, F, process=False)
    trimesh.smoothing.filter_taubin(  # type: ignore[no-untyped-call]
        mesh, lamb=TAUBIN_LAMBDA, nu=TAUBIN_NU, iterations=iterations, laplacian_operator=L
    )
    return np.ascontiguousarray(mesh.vertices, dtype=np.float64)


def surface_distance(P: Float, V: Float, F: Int) -> Float:
    """Unsigned distance of points P (K, 3) from the mesh (V, F)."""
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(P), V, F)
    return np.sqrt(np.asarray(d2, dtype=np.float64))


def _samples(V: Float, F: Int) -> Float:
    """Vertices and face centroids: where a surface's distance to another is measured."""
    return np.vstack([V, V[F].mean(axis=1)])


def _interior(V: Float, F: Int, margin: float) -> NDArray[np.bool_]:
    """Sample points (``_samples`` order) farther than ``margin`` from the rim."""
    S = _samples(V, F)
    bnd = _rim_edges(F)
    if len(bnd) == 0:
        return np.ones(len(S), dtype=bool)
    rim = np.unique(bnd.ravel())
    dist, _ = cKDTree(V[rim]).query(S)
    return np.asarray(dist > margin)


# -- the pipeline ----------------------------------------------------------------------


def prepare(V: Float, F: Int, where: str, options: Options | None = None) -> Prepared:
    """Repair, cut the region of interest, fill holes, remesh and denoise.

    Args:
        V: (N, 3) vertices in metres. F: (M, 3) vertex ids.
        where: the mesh's name for messages.
        options: see ``Options``.

    Raises:
        MeshError: what cannot be repaired, named (``PrepareError``, ``TopologyError``,
            ``ComponentError``, ``WindingError``).
    """
    o = options if options is not None else Options()
    _check(o, where)
    report: dict[str, Any] = {"input": {"vertices": len(V), "faces": len(F)}}
    timings: dict[str, float] = {}
    lap = stopwatch(timings)
    roi = o.roi_center is not None
    centre = np.asarray(o.roi_center, dtype=np.float64) if o.roi_center is not None else None

    V, F, rep = repair(V, F, where, centre, o.min_component)
    report["repair"] = rep
    lap("repair")
    if rep["closed"] and not roi:
        raise TopologyError(
            f"{where}: closed surface (no boundary); the controller's parametrization needs a "
            f"disk: give a region of interest (--roi-center X Y Z --roi-radius R)"
        )
    h_in = edge_scale(V, F)
    h = o.edge_length if o.edge_length is not None else max(h_in, MIN_DEFAULT_EDGE)

    point: Float | None = None
    if centre is not None and o.roi_radius is not None:
        d2, _, cp = igl.point_mesh_squared_distance(centre[None], V, F)
        point = np.asarray(cp[0], dtype=np.float64)
        gap = float(np.sqrt(d2[0]))
        if gap > o.roi_radius:
            raise PrepareError(
                f"{where}: the ROI centre {centre.tolist()} is {gap * 1e3:.1f} mm from the "
                f"surface, more than the radius {o.roi_radius * 1e3:.1f} mm (units?)"
            )
        # the geodesic disk lies in the Euclidean ball; the margin keeps the rim's
        # smoothing and remeshing away from it
        V, F = crop_ball(V, F, point, 1.15 * o.roi_radius + 4 * max(h, h_in))
        report["roi"] = {"centre_on_surface": point.tolist(), "centre_gap_mm": gap * 1e3}
    V, F, holes = fill_holes(V, F, o.max_hole)
    report["holes"] = {"filled": len(holes["filled"]), "left": holes["left"]}
    report["holes"]["filled_at"] = holes["filled"]
    reference = (V, F)  # the repaired input, its small holes filled: what shape is kept
    lap("holes")

    h_used = h
    for attempt in range(REMESH_RETRIES + 1):
        faces = float(igl.doublearea(V, F).sum() / 2) / (np.sqrt(3) / 4 * h_used**2)
        if faces > MAX_FACES:
            raise PrepareError(
                f"{where}: remeshing to {h_used * 1e3:.3g} mm edges (--edge, shortened to "
                f"meet --tolerance) makes about {faces:.3g} faces, more than {MAX_FACES}: "
                "give a longer --edge or a larger --tolerance"
            )
        Vr, Fr, action = remesh(V, F, h_used, where)
        # off the rim, where decimation moves the outline itself; all samples if that
        # leaves too few (a target edge of the order of the surface's size)
        inner = _interior(Vr, Fr, 2 * max(h_in, min(h_used, 2 * h_in)))
        if inner.sum() < 0.25 * len(inner):
            inner[:] = True
        dev = surface_distance(_samples(Vr, Fr)[inner], *reference)
        dev_max = float(dev.max()) if dev.size else 0.0
        if dev_max <= o.tolerance or action == "kept":
            break
        if attempt < REMESH_RETRIES:
            h_used *= REMESH_SHRINK if o.edge_length is not None else _shrink(dev_max, o.tolerance)
    else:  # pragma: no cover - the last attempt always breaks out or keeps
        pass
    if dev_max > o.tolerance:
        raise PrepareError(
            f"{where}: remeshing to {h_used * 1e3:.2f} mm edges moves the surface up to "
            f"{dev_max * 1e3:.3f} mm, more than the tolerance {o.tolerance * 1e3:.3f} mm; "
            f"give a shorter --edge (about {h_used * _shrink(dev_max, o.tolerance) * 1e3:.2g} "
            "mm) or a larger --tolerance"
        )
    report["remesh"] = {
        "action": action,
        "edge_in_mm": h_in * 1e3,
        "edge_target_mm": h_used * 1e3,
        "edge_out_mm": float(np.median(igl.edge_lengths(Vr, Fr))) * 1e3,
        "rms_mm": float(np.sqrt(np.mean(dev**2))) * 1e3 if dev.size else 0.0,
        "max_mm": dev_max * 1e3,
        "tolerance_mm": o.tolerance * 1e3,
    }
    V, F = Vr, Fr
    lap("remesh")

    Vs = smooth(V, F, o.smooth_iterations)
    moved = np.linalg.norm(Vs - V, axis=1)
    # the smoothing thins faces too (a strip's corners pulled along the rim): collapse
    # them as the repair does, or the validation refuses the result as slivers
    # (at the validation's scale, the median edge)
    V, F, _ = _drop_degenerate(Vs, F, float(np.median(igl.edge_lengths(Vs, F))))
    report["denoise"] = {
        "method": "taubin",
        "iterations": o.smooth_iterations,
        "lambda": TAUBIN_LAMBDA,
        "nu": TAUBIN_NU,
        "moved_rms_mm": float(np.sqrt(np.mean(moved**2))) * 1e3,
        "moved_max_mm": float(moved.max()) * 1e3,
        "sliver_faces_removed": len(Fr) - len(F),
    }
    lap("denoise")

    if point is not None and o.roi_radius is not None:
        d = geodesic_from(V, F, point)
        full = disk_area(V, F, d, o.roi_radius)
        try:
            V, F, cut = cut_disk(V, F, d, o.roi_radius, where)
        except PrepareError as exc:  # (a hole left within it: named, and why)
            raise PrepareError(f"{exc}{_left(holes, o)}" if holes["left"] else str(exc)) from exc
        area = float(igl.doublearea(V, F).sum() / 2)
        report["roi"].update(
            cut,
            radius_mm=o.roi_radius * 1e3,
            geodesic_disk_area_cm2=full * 1e4,
            area_cm2=area * 1e4,
            area_fraction=area / full if full > 0 else 0.0,
        )
        lap("roi")
    else:
        why = _disk_defect(F, len(V))
        if why:
            raise PrepareError(f"{where}: the surface is not a disk ({why}){_left(holes, o)}")
    if holes["left"] and point is not None and o.roi_radius is not None:
        report["roi"]["holes_left_nearby"] = len(holes["left"])

    out_dist = surface_distance(_samples(V, F), *reference)
    report["distance_to_input_mm"] = {
        "rms": float(np.sqrt(np.mean(out_dist**2))) * 1e3,
        "max": float(out_dist.max()) * 1e3,
    }
    report["timings_s"] = timings
    return Prepared(V, F, reference, report)


def _shrink(deviation: float, tolerance: float) -> float:
    """The factor of the next remesh's target edge (see REMESH_RETRIES)."""
    return float(np.clip(0.9 * np.sqrt(tolerance / deviation), 0.5, REMESH_SHRINK))


def _left(holes: dict[str, Any], o: Options) -> str:
    """The holes left, each with why, and what to do about them, for a refusal."""
    left = holes["left"]
    named = "; ".join(
        f"hole {e['diameter_mm']:.0f} mm across at {np.round(e['centre'], 4).tolist()} "
        + (
            f"({LARGER} {o.max_hole * 1e3:.0f} mm)"
            if e["why"] == LARGER
            else f"cannot be filled: {e['why']}"
        )
        for e in left
    )
    todo = ["give a region of interest that avoids it"]
    if any(e["why"] == LARGER for e in left) or not left:
        todo.append("a larger --max-hole")
    if any(e["why"] != LARGER for e in left):
        todo.append("fill it in the scanner's software")
    return (f": {named}" if named else "") + "; " + ", or ".join(todo)


ROI_CENTRE_MAX_M = 1e6


def _check(o: Options, where: str) -> None:
    """Refuse options out of their range by the flag that gives them (``mesh prepare``)."""
    if (o.roi_center is None) != (o.roi_radius is None):
        raise PrepareError(f"{where}: a region of interest needs both a centre and a radius")
    # (beyond the bound the nearest-face search squares past the float range and names
    # no face; a far centre within it gets its distance from the surface named)
    if o.roi_center is not None and not (np.abs(o.roi_center) <= ROI_CENTRE_MAX_M).all():
        raise PrepareError(
            f"{where}: --roi-center {list(o.roi_center)} is not 3 finite numbers of at most "
            f"{ROI_CENTRE_MAX_M:g} m"
        )
    # (the flag, its value, whether 0 is allowed, its unit: mm, but m for the radius)
    limits = (
        ("--roi-radius", o.roi_radius, False, "m"),
        ("--edge", o.edge_length, False, "mm"),
        ("--tolerance", o.tolerance, False, "mm"),
        ("--max-hole", o.max_hole, True, "mm"),
    )
    for flag, value, zero, unit in limits:
        if value is not None and not (0.0 <= value < np.inf and (zero or value > 0)):
            given = value * 1e3 if unit == "mm" else value
            raise PrepareError(
                f"{where}: {flag} {given:g} {unit} is not a finite number {'>=' if zero else '>'} 0"
            )
    if not 0 <= o.smooth_iterations <= MAX_SMOOTH_ITERATIONS:
        raise PrepareError(
            f"{where}: --smooth {o.smooth_iterations} steps; allowed: 0 to {MAX_SMOOTH_ITERATIONS}"
        )


def surface_stats(V: Float, F: Int, where: str) -> dict[str, Any]:
    """Vertices, faces, area and the curvature bound of a mesh (no topology needed).

    Raises:
        PrepareError: a piece of the mesh where no vertex has the neighbours the
            curvature's fit needs (one triangle), named by ``where``.
    """
    from meshimp.geometry.surface import recommended_d_max

    try:
        shape, _ = differential.shape_operator(V, F)
        curv = differential.robust_curvature(shape, V, F)
    except ValueError as exc:  # (differential.fill_from_neighbours: nothing to spread from)
        raise PrepareError(
            f"{where}: too small for a surface model: {len(F)} faces, and in a piece of "
            "them no vertex the curvature fit can start from (it needs 5 neighbours)"
        ) from exc
    kappa_max = curv.kappa_max
    r_min = 1.0 / kappa_max if kappa_max > 0 else float("inf")
    return {
        "vertices": len(V),
        "faces": len(F),
        "area_cm2": float(igl.doublearea(V, F).sum() / 2) * 1e4,
        "kappa_max_per_m": kappa_max,
        "kappa_raw_max_per_m": curv.raw_max,
        "curvature_outliers": int(curv.outliers.size),
        "curvature_outliers_at": V[curv.outliers[:10]].tolist(),
        "r_min_mm": r_min * 1e3,
        "d_max_mm": recommended_d_max(r_min) * 1e3,
    }


def prepare_file(
    path: str | Path, out: str | Path, units: str = "m", options: Options | None = None
) -> dict[str, Any]:
    """Read ``path`` (STL/OBJ/PLY in ``units``), prepare it, check that the controller
    accepts it (``SurfaceModel`` with the ARAP parametrization) and write ``out`` in
    the same units.

    Returns:
        The report: every step, ``before`` (the repaired input) and ``after``, the
        distance to the input and the ARAP distortion.

    Raises:
        MeshError: unreadable, or what cannot be repaired (named).
    """
    from meshimp.geometry.io import UNITS, create, read_mesh, to_metres
    from meshimp.geometry.surface import SurfaceModel
    from meshimp.geometry.validate import as_arrays

    p = Path(path)
    name, out_name = shown(p), shown(out)
    V, F = as_arrays(*read_mesh(p), name)
    V = to_metres(V, units, name)
    o = Path(out)
    if o.suffix.lower() not in (".stl", ".obj", ".ply"):
        raise PrepareError(
            f"{out_name}: output format {o.suffix or '(none)'!r}; use .stl, .obj or .ply"
        )
    result = prepare(V, F, name, options)
    report = {"path": str(p), "out": str(o), "units": units, **result.report}
    report["before"] = surface_stats(*result.reference, name)
    try:
        model = SurfaceModel.from_arrays(result.V, result.F, use_cache=False, name=out_name)
    except MeshError as exc:  # pragma: no cover - prepare returns disks; named if not
        raise PrepareError(f"{name}: the prepared surface is refused: {exc}") from exc
    after = surface_stats(model.V, model.F, out_name)
    after.update(
        kappa_max_per_m=model.kappa_max, r_min_mm=model.r_min * 1e3, d_max_mm=model.d_max * 1e3
    )
    report["after"] = after
    report["distortion"] = model.distortion._asdict() if model.distortion else None
    if model.distortion is not None and model.distortion.flipped_faces:
        raise PrepareError(
            f"{name}: the parametrization of the prepared surface flips "
            f"{model.distortion.flipped_faces} faces; choose a smaller region of interest"
        )
    try:
        o.parent.mkdir(parents=True, exist_ok=True)
        with create(o, "wb") as fh:
            mesh = trimesh.Trimesh(model.V / UNITS[units], model.F, process=False)
            mesh.export(fh, file_type=o.suffix[1:].lower())
    except OSError as exc:
        raise PrepareError(f"{out_name}: cannot write: {exc.strerror}") from exc
    return report
