"""Red team s16 (reach): sheets closer than the reach's 4-edge exclusion (a scroll's
tight turns, a tube cut open whose flaps overlap, a sheet folded flat), a rough sheet
whose own faces stood in front of another sheet, and what must stay as it was (single
noisy sheets). The truth is libigl's exact closest point (its own tree, not ours) of
points along the vertex normals, labelled by the grid row the closest face lies in.
"""

from __future__ import annotations

import igl
import numpy as np
import pytest
from numpy.typing import NDArray

from meshimp.geometry import SurfaceModel, bvh, differential
from tests.surfaces import grid_mesh
from tests.test_redteam_s15_meshes import scroll

Float = NDArray[np.float64]
Int = NDArray[np.int64]
H = 2e-3  # edge, m
WIDTH = 0.05  # the strips' width, m
COLUMNS = int(round(WIDTH / H)) + 1  # grid_mesh's vertices per row
GAPS = (0.01, 0.5, 1.0, 2.0, 3.0)  # edges


def tube(gap: float, R: float = 0.04, overlap: float = np.deg2rad(40)) -> tuple[Float, Int]:
    """A tube (radius R) cut open along its length, its flaps overlapping by ``overlap``
    without joining: the radius eases from R to R + ``gap`` round the circumference, so
    the last 40 degrees lie ``gap`` outside the first. No curvature shows it."""
    th = np.arange(0.0, 2 * np.pi + overlap + 1e-12, H / R)

    def fn(a: Float, b: Float) -> Float:
        s = np.clip((a - overlap) / (2 * np.pi - overlap), 0.0, 1.0)
        r = R + gap * s * s * (3 - 2 * s)
        return np.stack([r * np.sin(a), b, r * np.cos(a)], axis=-1)

    return grid_mesh(fn, th, np.linspace(-WIDTH / 2, WIDTH / 2, COLUMNS))


def folded(gap: float, L: float = 0.1) -> tuple[Float, Int]:
    """A strip folded flat: two arms ``L`` long, ``gap`` apart, joined by a half circle
    of diameter ``gap`` (a skin fold pressed together). Its bend is a sliver of the area
    (0.01% to 5%), so kappa_max's percentile may clip it."""
    r = gap / 2
    arc = np.pi * r
    bend = L + np.linspace(0.0, arc, max(int(np.ceil(arc / H)), 2) + 1)[1:-1]
    s = np.concatenate([np.arange(0.0, L + 1e-12, H), bend, L + arc + np.arange(0.0, L + 1e-12, H)])

    def fn(a: Float, b: Float) -> Float:
        phi = np.clip((a - L) / r, 0.0, np.pi)
        x = np.where(a < L, L - a, np.where(a < L + arc, -r * np.sin(phi), a - L - arc))
        y = np.where(a < L, r, np.where(a < L + arc, r * np.cos(phi), -r))
        return np.stack([x, y, b], axis=-1)

    return grid_mesh(fn, s, np.linspace(0.0, WIDTH, COLUMNS))


def _rolled(gap: float) -> tuple[Float, Int]:
    return scroll(0.04, gap, 1.3, WIDTH, H)


def _landings(m: SurfaceModel, n: int = 300) -> int:
    """How many of the points at d in [-d_max, d_max] along the normals of ``n`` vertices
    have their closest point more than 3 grid rows from the vertex (on another sheet)."""
    vs = np.random.default_rng(5).choice(len(m.V), n, replace=False)
    d = np.linspace(-1.0, 1.0, 9) * m.d_max
    P = (m.V[vs, None, :] + d[None, :, None] * m.normals[vs, None, :]).reshape(-1, 3)
    _, face, _ = igl.point_mesh_squared_distance(P, m.V, m.F)
    row_face = face // (2 * (COLUMNS - 1))
    row_vertex = np.repeat(vs // COLUMNS, len(d))
    return int(np.count_nonzero(np.abs(row_face - row_vertex) > 3))


CASES = [(shape, gap) for shape in (_rolled, tube, folded) for gap in GAPS]


@pytest.mark.parametrize(("shape", "gap"), CASES)
def test_a_gap_below_the_exclusion_is_seen(shape: object, gap: float) -> None:
    """Sheets 0.01 to 3 edges apart (2 mm edges): the ball along the normal met the other
    sheet within the 4 edges (8 mm) left out as the vertex's own, and reach ignored it:
    the scroll and the tube kept reach inf and d_max the curvature's 29-31 mm, 26-30%
    of the points along the normals within d_max landed on the other sheet; at 2 and 3
    edges the reach came out 10-12 mm and 6.5-8 mm, above the gap. A gap below a tenth
    of the search radius was missed by the ball at the search radius too: it has passed
    beyond the other sheet (the balls are not nested). The folded strip's bend gave
    kappa_max (d_max below the gap from 2 edges) but at 0.01 to 1 edge the percentile
    clipped it: d_max 10.4, 2.4 and 1.3 mm across gaps of 0.02, 1 and 2 mm. Now the
    reach is the gap / 1.9 (its own sheet is what the mesh joins to the vertex within
    the 4 edges, not all that lies there), d_max below half the gap, and no point
    lands on the other sheet. Fails before for the scroll and the tube at every gap,
    for the fold at 0.01 to 1 edge; until s18 (balls a decade apart below the search
    radius, and the search around the vertex) still for the gaps below a tenth of it."""
    V, F = shape(gap * H)  # type: ignore[operator]
    m = SurfaceModel.from_arrays(V, F, parametrize=False, use_cache=False)
    assert np.array_equal(m.F, F) and len(m.V) == len(V)  # the rows label the faces
    assert m.d_max < gap * H / 2, (m.d_max, m.reach, m.r_min)
    assert _landings(m) == 0


def test_a_rough_sheet_does_not_hide_another_behind_its_own_faces() -> None:
    """The scroll with turns 10 mm apart (5 edges: beyond the exclusion) and 1 mm of noise
    on its 2 mm edges: each ball took the closest face only, and on a rough sheet that
    was often one of the vertex's own (left out), so the other sheet behind it in the
    same ball went unseen: with a 30 mm search radius 99.9% of the vertices had a reach
    above the noise-free gap / 1.9 (5.26 mm), the radius 8 mm, d_max 6.4 mm across a
    5 mm half gap. (SurfaceModel's search radius here is the noisy curvature's 1.9 mm,
    so its d_max held; a smoother fit or a larger radius of curvature would not.) The
    tree now leaves the own faces out of the search, and the reach is at most the
    noise-free gap / 1.9. Fails before."""
    V, F = _rolled(0.010)
    W = V + np.random.default_rng(1).normal(0.0, 1e-3, V.shape)
    N = differential.vertex_normals(W, F)
    tree, _ = bvh.build(W, F)
    r = differential.reach(W, F, N, tree, 0.03)
    assert r.radius <= 0.010 / 1.9 + 1e-4, r.radius


@pytest.mark.parametrize("noise", [0.5e-3, 1e-3])
@pytest.mark.parametrize("surface", ["flat", "cap"])
def test_a_single_noisy_sheet_has_no_other_sheet(surface: str, noise: float) -> None:
    """One sheet (flat, or a sphere cap of R = 0.15 m), 2 mm edges, Gaussian noise of 0.5
    and 1 mm: its own faces beyond the exclusion, no longer hidden behind nearer ones,
    and its bumps nearer than 4 edges, now each weighed, must not make another sheet:
    reach inf, d_max the curvature's. Holds."""
    x = np.arange(-0.06, 0.06 + 1e-9, H)
    if surface == "flat":
        V, F = grid_mesh(lambda a, b: np.stack([a, b, 0.0 * a], -1), x, x)
    else:
        V, F = grid_mesh(lambda a, b: np.stack([a, b, np.sqrt(0.15**2 - a**2 - b**2)], -1), x, x)
    for seed in (1, 2):
        W = V + np.random.default_rng(seed).normal(0.0, noise, V.shape)
        m = SurfaceModel.from_arrays(W, F, parametrize=False, use_cache=False)
        assert m.reach == np.inf, (seed, m.reach, m.notes)
        assert m.d_max == pytest.approx(min(0.8 * m.r_min, 0.5))


def test_closest_within_leaves_the_marked_triangles_out() -> None:
    """``bvh.closest_within`` with marks, from the root or climbing from any leaf, against
    libigl over the unmarked triangles: the nearest within the radius, or none."""
    rng = np.random.default_rng(2)
    V, F = grid_mesh(
        lambda a, b: np.stack([a, b, 0.01 * np.sin(40 * a) * np.cos(30 * b)], -1),
        np.linspace(0, 0.1, 21),
        np.linspace(0, 0.1, 21),
    )
    tree, order = bvh.build(V, F)
    parent, leaf = bvh.parents(tuple(tree))
    mark = np.where(rng.random(len(F)) < 0.5, 7, -1).astype(np.int64)  # leaf order
    keep = mark[np.argsort(order)] != 7  # by face id
    for n in range(400):
        x = rng.uniform([0, 0, -0.02], [0.1, 0.1, 0.02])
        radius = rng.uniform(0.001, 0.03)
        start = 0 if n % 2 else int(leaf[rng.integers(len(F))])  # the root, or any leaf
        k, d2, *_ = bvh.closest_within(*x, tuple(tree), radius, mark, 7, parent, start)
        sq, _, _ = igl.point_mesh_squared_distance(x[None, :], V, F[keep])
        if sq[0] < radius * radius:
            assert k >= 0 and mark[k] != 7 and d2 == pytest.approx(sq[0], rel=1e-9, abs=1e-18)
        else:
            assert k == -1
