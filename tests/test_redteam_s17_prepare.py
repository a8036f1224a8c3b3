"""Red team s17: ``meshimp mesh prepare`` on the dropouts a depth camera leaves, whose
outline passes a vertex twice (two holes touching at a vertex, a figure-eight, a hole
touching the scan's rim at one vertex), and on the rim of a scan it decimates.

A pinched outline was named ("passes N point(s) twice") and left open where a plain
hole of the same size is filled. Each of its loops is filled as a plain hole would be,
the pinch vertex ends with one fan, and the surface is one disk.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray

from meshimp.cli import main
from meshimp.geometry import SurfaceModel
from meshimp.geometry.io import read_mesh
from meshimp.geometry.phantom import DEFAULT_PATH, height
from meshimp.geometry.prepare import (
    Options,
    PrepareError,
    _decimate,
    fill_holes,
    keep_rim,
    prepare,
)
from tests.surfaces import grid_mesh

Float = NDArray[np.float64]
Int = NDArray[np.int64]

MM = 1e-3


def _plane(n: int = 25, size: float = 0.06) -> tuple[Float, Int]:
    """A flat square of 2.5 mm edges (the default remesh keeps it)."""
    u = np.linspace(0.0, size, n)
    return grid_mesh(lambda x, y: np.stack([x, y, 0.0 * x], axis=-1), u, u)


def _area(V: Float, F: Int) -> float:
    return float(igl.doublearea(V, F).sum() / 2)


def _vertex(V: Float, xy: tuple[float, float]) -> int:
    return int(np.argmin(np.linalg.norm(V[:, :2] - np.asarray(xy), axis=1)))


def _lobe(V: Float, F: Int, c: Float, r: float) -> NDArray[np.bool_]:
    """Faces with every vertex within ``r`` of ``c`` (a round dropout)."""
    return np.asarray((np.linalg.norm(V - c, axis=1) <= r * (1 + 1e-9))[F].all(axis=1))


def _pinched_at(F: Int, n: int) -> Int:
    """The vertices of F with more than one fan (libigl's test)."""
    ok = np.asarray(igl.is_vertex_manifold(F), dtype=bool).ravel()
    used = np.zeros(n, dtype=bool)
    used[F.ravel()] = True
    return np.flatnonzero(~ok[:n] & used)


def _figure_eight(V: Float, F: Int, v: int, r1: float, r2: float) -> Int:
    """Drop two round lobes of radii r1, r2 whose outlines meet at vertex ``v`` only: each
    grown from one of two faces of v's fan that share no edge, its centre r from v
    towards that face."""
    fan = np.flatnonzero((F == v).any(axis=1))
    shared = {(a, b): len(set(F[a]) & set(F[b])) for a in fan for b in fan if a < b}
    fa, fb = next(k for k, s in shared.items() if s == 1)
    gone = np.zeros(len(F), dtype=bool)
    for f, r in ((fa, r1), (fb, r2)):
        d = V[F[f]].mean(axis=0) - V[v]
        gone |= _lobe(V, F, V[v] + r * d / np.linalg.norm(d), r)
    Fh = F[~gone]
    assert v in _pinched_at(Fh, len(V)).tolist(), "the fixture is not a figure-eight at v"
    assert len(_pinched_at(Fh, len(V))) == len(_pinched_at(F, len(V))) + 1
    return Fh


def _around(F: Int, fan: Int) -> list[int]:
    """An interior vertex's fan in order around it: each next face shares an edge with
    the last."""
    order = [int(fan[0])]
    while len(order) < len(fan):
        last = set(F[order[-1]])
        order.append(next(int(f) for f in fan if f not in order and len(set(F[f]) & last) == 2))
    return order


def _check_disk(V: Float, F: Int) -> None:
    """One piece, one boundary loop, Euler characteristic 1, no non-manifold vertex or
    edge (libigl's tests and trimesh's)."""
    assert igl.is_edge_manifold(F)[0]
    assert np.asarray(igl.is_vertex_manifold(F)).all()
    assert len(igl.boundary_loop_all(F)) == 1
    Vn = len(np.unique(F))
    E = len(np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0))
    assert Vn - E + len(F) == 1
    assert igl.facet_components(F)[0] == 1
    m = trimesh.Trimesh(V, F, process=False)
    assert m.euler_number == 1 and m.is_winding_consistent


def _filled_once(out: object) -> None:
    rep = out.report["holes"]  # type: ignore[attr-defined]
    assert rep["filled"] == 1 and rep["left"] == [], rep


# -- 1. pinched dropouts are filled ------------------------------------------------------


def test_two_faces_touching_at_a_vertex_are_filled() -> None:
    """The smallest pinched dropout: two faces of a vertex's fan that share only that
    vertex. Named and left before ('passes 1 point(s) twice'); now filled, the vertex
    inside the surface with one fan, the area that of the intact plane. Fails before."""
    V, F = _plane()
    v = _vertex(V, (0.03, 0.03))
    fan = np.flatnonzero((F == v).any(axis=1))
    pair = next((a, b) for a in fan for b in fan if a < b and len(set(F[a]) & set(F[b])) == 1)
    Fh = np.delete(F, list(pair), axis=0)
    assert _pinched_at(Fh, len(V)).tolist() == [v]
    out = prepare(V, Fh, "plane", Options(smooth_iterations=0))
    _filled_once(out)
    _check_disk(out.V, out.F)
    assert out.report["remesh"]["action"] == "kept"
    assert _area(out.V, out.F) == pytest.approx(_area(V, F), rel=1e-9)
    # the pinch vertex is now inside: no rim edge at it
    w = _vertex(out.V, (0.03, 0.03))
    assert w not in set(np.asarray(igl.boundary_facets(out.F)[0]).ravel().tolist())


def test_a_figure_eight_dropout_on_a_plane_is_filled_to_its_area() -> None:
    """Two round dropouts of 5 and 6 mm radius whose outlines meet at one vertex: filled,
    one disk, the filled plane's area that of the intact one. Fails before."""
    V, F = _plane()
    Fh = _figure_eight(V, F, _vertex(V, (0.03, 0.03)), 5 * MM, 6 * MM)
    hole = _area(V, F) - _area(V, Fh)
    assert hole > 0.8e-4  # (0.8 cm^2: not a face or two)
    out = prepare(V, Fh, "plane", Options(smooth_iterations=0))
    _filled_once(out)
    _check_disk(out.V, out.F)
    assert _area(out.V, out.F) == pytest.approx(_area(V, F), rel=1e-9)
    assert abs(out.V[:, 2]).max() < 1e-12  # the fill lies in the plane


def test_a_figure_eight_dropout_on_the_phantom_is_filled_on_its_surface() -> None:
    """The bundled phantom with a figure-eight dropout (lobes of 8 and 10 mm radius):
    filled, one disk, the fill on the phantom's closed form and the area lost to the
    dropout given back to within 2% of the hole's. Fails before."""
    V, F = read_mesh(DEFAULT_PATH)
    v = _vertex(V, (0.03, -0.02))
    Fh = _figure_eight(V, F, v, 8 * MM, 10 * MM)
    hole = _area(V, F) - _area(V, Fh)
    opts = Options(smooth_iterations=0)
    full = prepare(V, F, "phantom", opts)
    out = prepare(V, Fh, "phantom", opts)
    _filled_once(out)
    _check_disk(out.V, out.F)
    assert abs(_area(out.V, out.F) - _area(full.V, full.F)) < 0.02 * hole
    near = np.linalg.norm(out.V - V[v], axis=1) < 20 * MM
    assert near.sum() > 30
    off = out.V[near, 2] - height(out.V[near, 0], out.V[near, 1])
    assert np.abs(off).max() < 0.3 * MM
    SurfaceModel.from_arrays(out.V, out.F, use_cache=False)


def test_four_faces_around_one_vertex_are_filled_and_it_ends_with_one_fan() -> None:
    """Every other face of a vertex's fan of eight dropped: its outline passes that
    vertex four times (four wedges). Each filled, the vertex inside with one fan of
    eight faces. Fails before."""
    V, F = _plane()
    fans = [np.flatnonzero((F == v).any(axis=1)) for v in range(len(V))]
    v = next(v for v in np.argsort(np.linalg.norm(V[:, :2] - 0.03, axis=1)) if len(fans[v]) == 8)
    Fh = np.delete(F, _around(F, fans[v])[::2], axis=0)
    assert _pinched_at(Fh, len(V)).tolist() == [v]
    out = prepare(V, Fh, "plane", Options(smooth_iterations=0))
    _filled_once(out)
    _check_disk(out.V, out.F)
    assert _area(out.V, out.F) == pytest.approx(_area(V, F), rel=1e-9)
    w = _vertex(out.V, tuple(V[v, :2]))
    assert int((out.F == w).any(axis=1).sum()) == 8


def test_loops_left_open_keep_their_vertex_apart() -> None:
    """The eight-fan's four wedges with --max-hole below their size: none is filled,
    each named as larger (not as 'passes a point twice'), and the vertex's copies stay
    one per fan (no non-manifold vertex comes out of the fill). Fails before (one hole
    named as pinched)."""
    V, F = _plane()
    fans = [np.flatnonzero((F == v).any(axis=1)) for v in range(len(V))]
    v = next(v for v in np.argsort(np.linalg.norm(V[:, :2] - 0.03, axis=1)) if len(fans[v]) == 8)
    Fh = np.delete(F, _around(F, fans[v])[::2], axis=0)
    Vf, Ff, info = fill_holes(V, Fh, 1 * MM)
    assert info["filled"] == [] and len(info["left"]) == 4, info
    assert all(e["why"] == "larger than --max-hole" for e in info["left"]), info
    assert np.asarray(igl.is_vertex_manifold(Ff)).all() and len(Ff) == len(Fh)
    assert len(Vf) == len(np.unique(Fh)) + 3  # four copies of v
    Vf, Ff, info = fill_holes(V, Fh, 30 * MM)
    assert len(info["filled"]) == 1 and info["filled"][0]["loops"] == 4, info
    _check_disk(Vf, Ff)


def test_plain_and_pinched_dropouts_in_one_scan_are_all_filled() -> None:
    """Two plain holes and three figure-eights on one 10 cm plane: all filled in one
    pass (the fills before a pinched outline add vertices its join must keep), five
    holes reported, one disk, the intact plane's area. Fails before."""
    V, F = _plane(41, 0.1)
    for xy in ((0.02, 0.02), (0.08, 0.08)):
        F = F[~_lobe(V, F, np.array([*xy, 0.0]), 5 * MM)]
    for xy in ((0.05, 0.05), (0.025, 0.075), (0.075, 0.025)):
        F = _figure_eight(V, F, _vertex(V, xy), 5 * MM, 4 * MM)
    out = prepare(V, F, "plane", Options(smooth_iterations=0))
    rep = out.report["holes"]
    assert rep["filled"] == 5 and rep["left"] == [], rep
    assert sum("pinched_at" in e for e in rep["filled_at"]) == 3
    _check_disk(out.V, out.F)
    assert _area(out.V, out.F) == pytest.approx(0.1 * 0.1, rel=1e-9)


def test_a_hole_touching_the_rim_at_one_vertex_is_filled() -> None:
    """A 10 mm dropout whose outline touches the scan's rim at one vertex. A hole, not a
    notch: the surface is missing all round it but at that point (a notch is open to
    the outside along an edge, and its outline is the rim's own), and left open the
    rim vertex has two fans and the surface is no disk (refused). Filled: the rim one
    loop again, the area that of the intact plane. Fails before."""
    V, F = _plane()
    v = _vertex(V, (0.0325, 0.0))
    Fh = F[~_lobe(V, F, V[v] + [0.0, 5 * MM, 0.0], 5 * MM)]
    assert _pinched_at(Fh, len(V)).tolist() == [v]
    out = prepare(V, Fh, "plane", Options(smooth_iterations=0))
    _filled_once(out)
    _check_disk(out.V, out.F)
    assert _area(out.V, out.F) == pytest.approx(_area(V, F), rel=1e-9)


def test_each_loop_of_a_pinched_outline_is_held_to_max_hole() -> None:
    """Lobes about 10 and 19 mm across with --max-hole 15 mm: the small lobe is filled,
    the large one named as larger than --max-hole (and no more 'passes a point twice');
    with --max-hole 30 mm both are filled. Fails before (both named, as pinched)."""
    V, F = _plane()
    Fh = _figure_eight(V, F, _vertex(V, (0.03, 0.03)), 5 * MM, 9.5 * MM)
    with pytest.raises(PrepareError) as err:
        prepare(V, Fh, "plane", Options(smooth_iterations=0, max_hole=15 * MM))
    line = str(err.value)
    assert "not a disk" in line and "twice" not in line, line
    assert line.count("mm across at") == 1 and "larger than --max-hole 15 mm" in line, line
    assert re.search(r"hole (19|20) mm across at \[0\.03", line), line
    out = prepare(V, Fh, "plane", Options(smooth_iterations=0, max_hole=30 * MM))
    _filled_once(out)
    _check_disk(out.V, out.F)


def test_a_pinched_dropout_inside_a_roi_is_filled() -> None:
    """A figure-eight dropout in the middle of a 4 cm ROI of the phantom: filled, and the
    region of interest is one disk with no hole left nearby. Fails before (the disk is
    cut around the open dropout, or refused)."""
    V, F = read_mesh(DEFAULT_PATH)
    v = _vertex(V, (0.03, -0.02))
    Fh = _figure_eight(V, F, v, 5 * MM, 6 * MM)
    out = prepare(V, Fh, "phantom", Options(roi_center=tuple(V[v]), roi_radius=0.04))
    _filled_once(out)
    assert "holes_left_nearby" not in out.report["roi"]
    _check_disk(out.V, out.F)
    # the dropout is covered: the surface is there within 1 mm of where it was
    gone = np.linalg.norm(V - V[v], axis=1) < 10 * MM
    d2, _, _ = igl.point_mesh_squared_distance(V[gone], out.V, out.F)
    assert np.sqrt(d2).max() < 1 * MM


def test_cli_reports_a_pinched_dropout_as_filled(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Through ``meshimp mesh prepare --json``: the figure-eight is one hole filled,
    where it is and that it was pinched; the file written is one disk. Fails before."""
    V, F = _plane()
    v = _vertex(V, (0.03, 0.03))
    src, dst = tmp_path / "scan.ply", tmp_path / "out.ply"
    trimesh.Trimesh(V, _figure_eight(V, F, v, 5 * MM, 6 * MM), process=False).export(src)
    assert main(["mesh", "prepare", str(src), "--out", str(dst), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["holes"]["filled"] == 1 and rep["holes"]["left"] == []
    (entry,) = rep["holes"]["filled_at"]
    assert entry["pinched_at"] == [pytest.approx(V[v].tolist())]
    assert entry["loops"] == 2
    Vo, Fo = read_mesh(dst)
    _check_disk(Vo, Fo)


# -- 2. a decimated scan keeps its rim ---------------------------------------------------


def _rim(V: Float, F: Int) -> tuple[Float, Float]:
    e = np.asarray(igl.boundary_facets(F)[0]).reshape(-1, 2)
    return V[e[:, 0]], V[e[:, 1]]


def _rim_gap(V0: Float, F0: Int, V: Float, F: Int, step: float) -> float:
    """The largest distance of a point of (V0, F0)'s rim (sampled every ``step``) from
    (V, F)'s rim: how far the rim moved in."""
    a0, b0 = _rim(V0, F0)
    n = np.maximum(1, np.ceil(np.linalg.norm(b0 - a0, axis=1) / step).astype(int))
    t = np.concatenate([np.arange(k) / k for k in n])[:, None]
    X = np.repeat(a0, n, axis=0) + t * np.repeat(b0 - a0, n, axis=0)
    a, d = _rim(V, F)
    d = d - a
    worst = 0.0
    for s in range(0, len(X), 1000):
        x = X[s : s + 1000, None]
        u = np.clip(np.einsum("knj,nj->kn", x - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
        worst = max(worst, float(np.linalg.norm(x - a - u[..., None] * d, axis=2).min(1).max()))
    return worst


def test_the_decimated_phantom_keeps_its_rim() -> None:
    """The bundled phantom (2.1 mm edges) prepared at --edge 4 mm with the defaults: the
    decimation collapsed edges from the rim inward, and the rim moved in by 1.3 mm (0.32
    of an edge; 2.0 mm unsmoothed), 0.85% of the area lost. Now its rim stays within a
    tenth of an edge of the input's, the area within 0.1%, the shape within the
    tolerance. Fails before."""
    V, F = read_mesh(DEFAULT_PATH)
    for smooth in (0, 40):
        out = prepare(V, F, "phantom", Options(edge_length=4 * MM, smooth_iterations=smooth))
        m = out.report["remesh"]
        assert m["action"] == "decimated" and m["max_mm"] <= m["tolerance_mm"]
        gap = _rim_gap(V, F, out.V, out.F, 0.2 * MM)
        assert gap < 0.1 * 4 * MM, (smooth, gap)
        assert abs(_area(out.V, out.F) / _area(V, F) - 1) < 1e-3
        SurfaceModel.from_arrays(out.V, out.F, use_cache=False)


@pytest.mark.parametrize("edge", [3 * MM, 5 * MM])
def test_a_noisy_plane_keeps_its_footprint_and_corners(edge: float) -> None:
    """A 6 cm square of 1 mm edges with 0.1 mm depth noise, prepared at 3 and 5 mm: its
    footprint (seen along the depth) lost 5-9%, the rim moved in by 0.9-1.0 of an edge
    (corners cut, by the decimation and by the smoothing along the rim). Now the rim
    stays within a tenth of an edge of the input's and the corners are vertices of the
    result. Fails before."""
    V, F = _plane(61)
    V = V + np.random.default_rng(0).normal(0.0, 0.1 * MM, V.shape) * [0.0, 0.0, 1.0]
    out = prepare(V, F, "plane", Options(edge_length=edge))
    m = out.report["remesh"]
    assert m["action"] == "decimated" and m["max_mm"] <= m["tolerance_mm"]
    flat = np.array([1.0, 1.0, 0.0])
    gap = _rim_gap(V * flat, F, out.V * flat, out.F, 0.2 * MM)
    assert gap < 0.1 * edge, gap
    assert _area(out.V * flat, out.F) / _area(V * flat, F) > 1 - 1e-3
    for corner in ([0.0, 0.0], [0.06, 0.0], [0.0, 0.06], [0.06, 0.06]):
        assert np.linalg.norm(out.V[:, :2] - corner, axis=1).min() < 1e-9
    _check_disk(out.V, out.F)


def _to_loop(X: Float, V: Float, loop: Int) -> Float:
    """Distance of the points X from the closed polyline V[loop]."""
    a = V[loop]
    d = V[np.roll(loop, -1)] - a
    u = np.clip(np.einsum("knj,nj->kn", X[:, None] - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    return np.asarray(np.linalg.norm(X[:, None] - a - u[..., None] * d, axis=2).min(axis=1))


def test_a_hole_left_near_the_rim_keeps_to_its_own_outline() -> None:
    """A 3 x 3 cm dropout (larger than --max-hole: left) 1.5 mm from the rim of a
    plane, decimated to 4 mm: each rim vertex goes back onto its own loop of the input's
    rim (the one its loop was nearest to), none across the strip onto the other (a
    vertex moved across folds the strip). Fails with the rim's vertices sent to the
    nearest point of any loop."""
    V, F = _plane(61)
    c = V[F].mean(axis=1)
    Fh = F[~((np.abs(c[:, 0] - 0.0165) < 0.015) & (np.abs(c[:, 1] - 0.03) < 0.015))]
    loops = [np.asarray(lp) for lp in igl.boundary_loop_all(Fh)]
    assert len(loops) == 2
    Vd, Fd = _decimate(V, Fh, int(_area(V, Fh) / (np.sqrt(3) / 4 * (4 * MM) ** 2)))
    Vk = keep_rim(V, Fh, Vd, Fd, 4 * MM)
    for lp in igl.boundary_loop_all(Fd):
        lp = np.asarray(lp)
        own = min(loops, key=lambda L: float(np.median(_to_loop(Vd[lp], V, L))))
        gap = _to_loop(Vk[lp], V, own).max()
        assert gap < 0.1 * MM, gap
    n = igl.per_face_normals(Vk, Fd, np.array([0.0, 0.0, 1.0]))
    assert (np.abs(n[:, 2]) > 0.99).all() and len(np.unique(np.sign(n[:, 2]))) == 1
