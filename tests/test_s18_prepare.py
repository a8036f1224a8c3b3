"""``meshimp mesh prepare`` on a region of interest cut along a triangle grid's edges (a
1 mm grid cut to a disk or to a tilted square, as an ROI cut of a scan leaves it): the
rim zigzags and turns by 45-90 degrees at every other vertex. The rim smoothing held
every vertex turning by more than RIM_CORNER over one edge as a corner (48 of 135 on the
equilateral grid's disk) and so left the zigzag as cut; a corner is now a turn that
persists over chords of several edges, and a square's four corners are still held.
"""

from __future__ import annotations

import igl
import numpy as np
import pytest
from numpy.typing import NDArray

from meshimp.geometry.prepare import Options, cut_disk, prepare, rim_corners
from tests.surfaces import grid_mesh

Float = NDArray[np.float64]
Int = NDArray[np.int64]

H = 1e-3  # the grids' edge, m
R = 0.02  # the disk's radius, m
HALF = 0.015  # the square's half side, m


def _flat(x: Float, y: Float) -> Float:
    return np.stack([x, y, 0.0 * x], axis=-1)


def _right_alternating() -> tuple[Float, Int]:
    u = np.arange(-0.03, 0.03 + H / 2, H)
    return grid_mesh(_flat, u, u)


def _right_one_way() -> tuple[Float, Int]:
    """Every square split along the same diagonal: a staircase along one diagonal and
    a zigzag along the other."""
    u = np.arange(-0.03, 0.03 + H / 2, H)
    n = len(u)
    V = _flat(*np.meshgrid(u, u, indexing="ij")).reshape(-1, 3)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij"))
    a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
    return V, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def _equilateral() -> tuple[Float, Int]:
    rows, cols = 71, 63
    i, j = (a.ravel() for a in np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij"))
    V = _flat(-0.031 + (j + (i % 2) / 2) * H, -0.03 + i * H * np.sqrt(3) / 2).reshape(-1, 3)
    faces = []
    for r in range(rows - 1):
        for k in range(cols - 1):
            p, q, s, t = r * cols + k, r * cols + k + 1, (r + 1) * cols + k, (r + 1) * cols + k + 1
            faces += [[p, q, s], [q, t, s]] if r % 2 == 0 else [[p, t, s], [p, q, t]]
    return V, np.asarray(faces, dtype=np.int64)


GRIDS = {
    "right-alternating": _right_alternating,
    "right-one-way": _right_one_way,
    "equilateral": _equilateral,
}


def _square_distance(V: Float, tilt: float) -> Float:
    c, s = np.cos(tilt), np.sin(tilt)
    return np.asarray(
        np.maximum(np.abs(V[:, 0] * c + V[:, 1] * s), np.abs(-V[:, 0] * s + V[:, 1] * c))
    )


def _square_corners(tilt: float) -> Float:
    c, s = np.cos(tilt), np.sin(tilt)
    xy = HALF * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)
    return np.column_stack([xy @ [c, -s], xy @ [s, c], np.zeros(4)])


def _cut(grid: str, d: Float | None, radius: float) -> tuple[Float, Int]:
    """The pipeline's own ROI cut (along edges, ears off, notches in) of the grid."""
    V, F = GRIDS[grid]()
    dist = np.linalg.norm(V[:, :2], axis=1) if d is None else d(V)
    Vd, Fd, _ = cut_disk(V, F, dist, radius, grid)
    return Vd, Fd


def _rim_points(V: Float, F: Int) -> Float:
    """Points along the rim, ten per edge."""
    e = np.asarray(igl.boundary_facets(F)[0]).reshape(-1, 2)
    t = np.linspace(0.0, 1.0, 10, endpoint=False)[:, None, None]
    return np.asarray((V[e[:, 0]] + t * (V[e[:, 1]] - V[e[:, 0]])).reshape(-1, 3))


@pytest.mark.parametrize("grid", GRIDS)
def test_a_disk_cut_from_a_grid_has_no_corners(grid: str) -> None:
    """The zigzag of a disk cut from a 1 mm grid is no corner at any vertex (before:
    18-58 of its 108-135 rim vertices were). Fails before."""
    V, F = _cut(grid, None, R)
    held = rim_corners(V, F, float(np.median(igl.edge_lengths(V, F))))
    assert held.size == 0, (held.size, len(igl.boundary_loop(F)))


@pytest.mark.parametrize("edge", [H, None])
@pytest.mark.parametrize("grid", GRIDS)
def test_a_disk_cut_from_a_grid_comes_out_round(grid: str, edge: float | None) -> None:
    """Prepared at its own 1 mm (the remesh keeps it) and at the default 2 mm (decimated,
    the rim put back onto the zigzag): the rim lies in a band of 0.8 of an edge about a
    circle (now 0.5-0.7 at 1 mm, 0.3-0.6 at 2 mm; before 1.0-1.4 at 1 mm, as cut, and
    0.7-1.1 at 2 mm), and inside the cut circle by 0.3-0.8 of an edge on average (now
    and before 0.5-0.7: Taubin's filter does not shrink it). Fails before (but for the
    equilateral grid at 2 mm)."""
    V, F = _cut(grid, None, R)
    out = prepare(V, F, grid, Options(edge_length=edge))
    assert out.report["remesh"]["action"] == ("kept" if edge else "decimated")
    r = np.linalg.norm(_rim_points(out.V, out.F)[:, :2], axis=1)
    assert np.ptp(r) < 0.8 * H, np.ptp(r) / H
    assert -0.8 * H < r.mean() - R < -0.3 * H, (r.mean() - R) / H


@pytest.mark.parametrize("tilt", [7.0, 20.0, 33.0])
@pytest.mark.parametrize("grid", GRIDS)
def test_a_tilted_square_cut_keeps_its_corners_and_straightens_its_sides(
    grid: str, tilt: float
) -> None:
    """A 3 cm square ROI tilted on the grid: its sides zigzag, its corners are real. Each
    corner is held: the rim comes no farther from the square's true corner than the cut
    did plus a tenth of an edge at 1 mm, a quarter of an edge at the default 2 mm (the
    decimation keeps one vertex of a corner the cut chamfered); held nowhere, it is
    cut off by up to 0.3 and 1.4 edges of 1 mm. Away from the corners the sides lie in
    a band of 0.9 of an edge (before: 1.1-1.3 at 1 mm, as cut). Fails before (the
    sides)."""
    a = np.radians(tilt)
    V, F = _cut(grid, lambda X: _square_distance(X, a), HALF)
    C = _square_corners(a)
    rim0 = _rim_points(V, F)
    before = np.linalg.norm(rim0[None] - C[:, None], axis=2).min(axis=1)
    assert (before < 2.5 * H).all()  # (the cut is a square: its corners are there)
    for edge, slack in ((H, 0.1 * H), (None, 0.25 * 2 * H)):
        out = prepare(V, F, grid, Options(edge_length=edge))
        rim = _rim_points(out.V, out.F)
        after = np.linalg.norm(rim[None] - C[:, None], axis=2).min(axis=1)
        assert (after < before + slack).all(), (edge, (after - before) / H)
        side = HALF - _square_distance(rim, a)
        away = np.linalg.norm(rim[:, None] - C[None], axis=2).min(axis=1) > 5 * H
        assert np.ptp(side[away]) < 0.9 * H, (edge, np.ptp(side[away]) / H)


def _fan(P: Float) -> tuple[Float, Int]:
    """A disk: the outline P (n, 3) joined to its centroid."""
    n = len(P)
    V = np.vstack([P, P.mean(axis=0)])
    return V, np.column_stack([np.arange(n), (np.arange(n) + 1) % n, np.full(n, n)])


@pytest.mark.parametrize("n", [24, 34, 60])
def test_a_coarse_circle_has_no_corners_and_a_coarse_square_has_four(n: int) -> None:
    """A circle of n edges turns by 2 pi 6 / n over chords of 3 edges 1.5 edges clear of
    a vertex (61 degrees at 34 edges, the rim of a 56 mm disk decimated to 5 mm): a
    curve, no corner (held at every vertex, that rim is not smoothed at all: the disk
    lost 1.9% of its area instead of 0.3%). A square of n / 4 edges a side has its four
    held, and no vertex farther than an edge from them."""
    t = 2 * np.pi * np.arange(n) / n
    V, F = _fan(np.column_stack([np.cos(t), np.sin(t), 0 * t]) * 0.028)
    h = 2 * 0.028 * np.sin(np.pi / n)
    assert rim_corners(V, F, h, chamfer=1.0).size == 0
    k = n // 4
    side = np.linspace(-1.0, 1.0, k, endpoint=False)
    ones = np.ones(k)
    P = np.vstack([np.column_stack(c) for c in
                   ((side, -ones), (ones, side), (-side, ones), (-ones, -side))])  # fmt: skip
    V, F = _fan(np.column_stack([P * 0.015, np.zeros(len(P))]))
    e = 0.03 / k
    for chamfer in (None, 1.0):
        held = V[rim_corners(V, F, e, chamfer=chamfer), :2]
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.015
        gap = np.linalg.norm(held[:, None] - corners[None], axis=2)
        assert (gap.min(axis=0) < 1e-9).all() and (gap.min(axis=1) < 1.01 * e).all()
        if chamfer is None:
            assert len(held) == 4


def test_a_staircase_disk_decimated_to_5_mm_keeps_its_area() -> None:
    """A 1 mm grid cut to a 56 mm disk (faces inside the circle), prepared at 5 mm: its
    area within 1% of the input's (0.3%; 1.9% with every rim vertex held)."""
    u = np.arange(-0.03, 0.03 + H / 2, H)
    V, F = grid_mesh(_flat, u, u)
    F = F[(np.linalg.norm(V[:, :2], axis=1) <= 0.028)[F].all(axis=1)]
    out = prepare(V, F, "stair", Options(edge_length=5e-3))
    area = float(igl.doublearea(out.V, out.F).sum() / 2)
    assert abs(area / float(igl.doublearea(V, F).sum() / 2) - 1) < 0.01
