"""Closest point, signed distance and barycentrics against brute force over all faces."""

from __future__ import annotations

import igl
import numpy as np
import pytest
from numpy.typing import NDArray

from meshimp.geometry import SurfaceModel, phantom
from meshimp.geometry.query import (
    OUT_BARY,
    OUT_DISTANCE,
    OUT_DISTANCE_RATE,
    OUT_NORMAL,
    OUT_NORMAL_RATE,
    OUT_POINT,
    OUT_POINT_RATE,
    OUT_S,
    OUT_S_RATE,
    OUT_WIDTH,
    project_into,
    query_into,
)
from tests.surfaces import sphere_cap


def brute_force(
    x: NDArray[np.float64], V: NDArray[np.float64], F: NDArray[np.int64]
) -> tuple[float, int]:
    """Distance to the mesh and the nearest face, by a different algorithm than ours:
    the plane projection if it falls inside the triangle, else the nearest of the three
    edge segments; evaluated for every face."""
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(B - A, C - A)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = np.sum((x - A) * n, axis=1)
    proj = x - h[:, None] * n
    inside = np.ones(len(F), dtype=bool)
    for P, Q in ((A, B), (B, C), (C, A)):
        inside &= np.sum(np.cross(Q - P, proj - P) * n, axis=1) >= 0
    best = np.where(inside, np.abs(h), np.inf)
    for P, Q in ((A, B), (B, C), (C, A)):
        d = Q - P
        t = np.clip(np.sum((x - P) * d, axis=1) / np.sum(d * d, axis=1), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(x - (P + t[:, None] * d), axis=1))
    k = int(np.argmin(best))
    return float(best[k]), k


@pytest.fixture(scope="module")
def coarse_phantom() -> SurfaceModel:
    V, F = phantom.torso(phantom.spacing_for_faces(6000))
    return SurfaceModel.from_arrays(V, F)


def _near_points(model: SurfaceModel, rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    """Points near face interiors, edges and vertices, on both sides."""
    F, V = model.F, model.V
    f = rng.integers(0, len(F), n)
    kind = rng.integers(0, 3, n)
    w = rng.dirichlet([1, 1, 1], n)
    w[kind == 1, 2] = 0.0  # on an edge
    w[kind == 2] = [1.0, 0.0, 0.0]  # at a vertex
    w /= w.sum(axis=1, keepdims=True)
    base = np.einsum("ij,ijk->ik", w, V[F[f]])
    normal = model.normals[F[f, 0]]
    offset = rng.uniform(-model.d_max, model.d_max, (n, 1))
    return base + offset * normal + rng.normal(scale=2e-4, size=(n, 3))


def test_matches_brute_force(coarse_phantom: SurfaceModel) -> None:
    rng = np.random.default_rng(7)
    m = coarse_phantom
    for x in _near_points(m, rng, 400):
        sp = m.query(x)
        d_true, k_true = brute_force(x, m.V, m.F)
        assert abs(abs(sp.distance) - d_true) < 1e-12
        # the returned face attains the minimum (ties at shared edges/vertices allowed)
        d_face, _ = brute_force(x, m.V, m.F[sp.face : sp.face + 1])
        assert abs(d_face - d_true) < 1e-12
        assert np.all(sp.bary >= -1e-12) and abs(sp.bary.sum() - 1.0) < 1e-12
        assert np.allclose(sp.bary @ m.V[m.F[sp.face]], sp.point, atol=1e-12)
        assert abs(np.linalg.norm(x - sp.point) - abs(sp.distance)) < 1e-12


def test_distance_sign_against_height_field(coarse_phantom: SurfaceModel) -> None:
    """Above the analytic surface is the normal's side: d > 0 there, d < 0 below."""
    rng = np.random.default_rng(3)
    m = coarse_phantom
    a, b = phantom.SEMI_AXES_M
    xy = rng.uniform(-1, 1, (3000, 2)) * [a, b]
    xy = xy[(xy[:, 0] / a) ** 2 + (xy[:, 1] / b) ** 2 < 0.7**2][:500]
    z0 = phantom.height(xy[:, 0], xy[:, 1])
    dz = rng.uniform(1e-3, 0.8 * m.d_max, len(xy)) * rng.choice([-1.0, 1.0], len(xy))
    for (x, y), z, s in zip(xy, z0, dz, strict=True):
        assert np.sign(m.query([x, y, z + s]).distance) == np.sign(s)


def test_hint_never_changes_the_answer(coarse_phantom: SurfaceModel) -> None:
    rng = np.random.default_rng(11)
    m = coarse_phantom
    P = _near_points(m, rng, 200)
    for x, h in zip(P, rng.integers(0, len(m.F), len(P)), strict=True):
        a, b = m.query(x), m.query(x, near_face=int(h))
        assert a.distance == pytest.approx(b.distance, abs=1e-15)
        assert np.allclose(a.point, b.point, atol=1e-15)


def test_outputs_are_unit_tangent_and_read_only(coarse_phantom: SurfaceModel) -> None:
    sp = coarse_phantom.query([0.01, 0.02, 0.1])
    n, d1, d2 = sp.normal, sp.dir1, sp.dir2
    assert np.allclose([n @ n, d1 @ d1, d2 @ d2], 1.0)
    assert np.allclose([n @ d1, n @ d2, d1 @ d2], 0.0, atol=1e-12)
    assert sp.k1 >= sp.k2
    assert sp.grad_s is not None and np.allclose(sp.grad_s @ n, 0.0, atol=1e-12)
    with pytest.raises(ValueError):
        sp.normal[0] = 1.0


def test_far_points_and_rim() -> None:
    """Far outside the footprint the closest point lies on the boundary rim."""
    V, F = sphere_cap(0.1, 0.5, 21)
    m = SurfaceModel.from_arrays(V, F)
    x = np.array([1.0, 0.0, 0.1])
    d_true, _ = brute_force(x, m.V, m.F)
    assert abs(m.query(x).distance) == pytest.approx(d_true, abs=1e-12)


@pytest.mark.parametrize("bad", [[np.nan, 0, 0], [0, np.inf, 0], [1, 2]])
def test_bad_query_point(coarse_phantom: SurfaceModel, bad: list[float]) -> None:
    with pytest.raises(ValueError, match="query point"):
        coarse_phantom.query(bad)


def test_no_parametrization_gives_none() -> None:
    V, F = sphere_cap(0.1, 0.5, 15)
    m = SurfaceModel.from_arrays(V, F, parametrize=False)
    sp = m.query([0, 0, 0.11])
    assert sp.s is None and sp.grad_s is None and m.S is None


def test_projection_is_the_normal_foot_on_a_sphere() -> None:
    """On a sphere mesh the normal-field foot lies on the ray from the centre."""
    V, F = sphere_cap(0.1, 0.6, 41)
    m = SurfaceModel.from_arrays(V, F)
    rng = np.random.default_rng(8)
    for _ in range(200):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 5
        d /= np.linalg.norm(d)
        x = d * (0.1 + rng.uniform(-0.8, 0.8) * m.d_max)
        sp = m.project(x)
        # vertex normals are radial; inside a face the blend is radial to O(h^2)
        assert np.linalg.norm(np.cross(sp.normal, d)) < 2e-3
        c = x - sp.point
        assert np.linalg.norm(np.cross(c, sp.normal)) < 1e-9 * max(np.linalg.norm(c), 1e-3)
        assert abs(sp.distance - abs(sp.distance) * np.sign(c @ sp.normal)) < 1e-15


def test_projection_is_continuous_where_the_closest_point_sticks(phantom: SurfaceModel) -> None:
    """Along a line 6 mm above a mound, s at the closest point stalls and jumps; s at the
    normal-field foot moves on every 20 um step, never by more than 2x the step."""
    base = phantom.project([0.03, 0.04, 0.2])
    start = base.point + 0.006 * base.normal
    steps = np.linspace(0.0, 0.06, 3001)
    s_closest = np.array([phantom.query(start + [a, 0, 0]).s for a in steps])
    s_proj = np.array([phantom.project(start + [a, 0, 0]).s for a in steps])
    dc = np.abs(np.diff(s_closest[:, 0]))
    dp = np.abs(np.diff(s_proj[:, 0]))
    assert np.mean(dc < 1e-12) > 0.01 and dc.max() > 1e-4  # the closest point sticks
    assert np.all(dp > 0) and dp.max() < 2 * 2e-5


def test_projection_continues_the_rim_face_beyond_the_rim(coarse_phantom: SurfaceModel) -> None:
    """Past the rim the foot lies on the rim face's prism continued (x = chi + t n with
    a barycentric < 0) and moves continuously from the inside out."""
    m = coarse_phantom
    a = phantom.SEMI_AXES_M[0]
    inside = m.project([a - 0.01, 0.0, 0.0])
    start = inside.point + 0.005 * inside.normal
    steps = np.linspace(0.0, 0.03, 1501)  # 20 um steps across the rim at x = a
    s = np.array([m.project(start + [dx, 0, 0]).s for dx in steps])
    assert np.all(np.abs(np.diff(s[:, 0])) < 2 * 2e-5) and np.all(np.diff(s[:, 0]) != 0)
    out = m.project(start + [0.03, 0, 0])
    assert out.bary.min() < 0
    c = start + [0.03, 0, 0] - out.point
    assert np.linalg.norm(np.cross(c, out.normal)) < 1e-9
    with pytest.raises(ValueError, match="finite"):
        m.project([np.nan, 0, 0])


def _feature(out: NDArray[np.float64], corners: NDArray[np.int64]) -> tuple[int, ...]:
    """The vertices of the face, edge or vertex holding the proxy (nonzero barycentrics)."""
    return tuple(sorted(corners[out[OUT_BARY] != 0.0]))


def _values(out: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate([out[OUT_POINT], out[OUT_NORMAL], [out[OUT_DISTANCE]], out[OUT_S]])


def _rates(out: NDArray[np.float64]) -> NDArray[np.float64]:
    """(9, 3): the rows of d (chi, n, d, s) / dx as the kernel wrote them."""
    return np.vstack(
        [
            out[OUT_POINT_RATE].reshape(3, 3),
            out[OUT_NORMAL_RATE].reshape(3, 3),
            out[OUT_DISTANCE_RATE][None],
            out[OUT_S_RATE].reshape(2, 3),
        ]
    )


def _rate_check(kernel, m: SurfaceModel, X: NDArray[np.float64]) -> tuple[list[float], list[int]]:  # type: ignore[no-untyped-def]
    """Relative errors of the kernel's rates against Richardson-extrapolated central
    differences (steps h, h/2, the largest h of 1e-4, 1e-5, 1e-6 m whose stencil keeps
    the proxy on the same face, edge or vertex: between them the map is not
    differentiable), and the kind of feature (0 face, 1 edge, 2 vertex) of each point
    checked."""
    tree, tables = tuple(m.tree), tuple(m.tables)
    out = np.empty(OUT_WIDTH)

    def at(x: NDArray[np.float64]) -> tuple[tuple[int, ...], NDArray[np.float64]]:
        k = kernel(x, tree, tables, -1, out)
        return _feature(out, m.tables.face_vertices[k]), _values(out)

    errors, kinds = [], []
    for x in X:
        feature, _ = at(x)
        rates = _rates(out)
        for h in (1e-4, 1e-5, 1e-6):
            cols, same = [], True
            for i in range(3):
                est = []
                for step in (h, h / 2):
                    fp, vp = at(x + step * np.eye(3)[i])
                    fm, vm = at(x - step * np.eye(3)[i])
                    same &= fp == fm == feature
                    est.append((vp - vm) / (2 * step))
                cols.append((4 * est[1] - est[0]) / 3)
            if same:
                fd = np.column_stack(cols)
                # a floor per row: the normal's rate is ~1/edge where the others are ~1
                floor = np.r_[1.0, 1.0, 1.0, [m.kappa_max] * 3, 1.0, 1.0, 1.0]
                worst = np.abs(rates - fd).max(axis=1) / (np.abs(fd).max(axis=1) + floor)
                errors.append(float(worst.max()))
                kinds.append(3 - len(feature))
                break
    return errors, kinds


def test_closest_point_rates_in_every_voronoi_region(coarse_phantom: SurfaceModel) -> None:
    """The closest point's map is smooth inside each Voronoi region of a face, edge or
    vertex and has a different derivative in each (docs/derivations.md)."""
    m = coarse_phantom
    rng = np.random.default_rng(5)
    # above and below vertices and edge midpoints: one side is the convex one, where the
    # closest point is the vertex or a point of the edge
    v = rng.integers(0, len(m.V), 100)
    f = m.F[rng.integers(0, len(m.F), 100)]
    mid = 0.5 * (m.V[f[:, 0]] + m.V[f[:, 1]])
    n_mid = m.normals[f[:, 0]] + m.normals[f[:, 1]]
    n_mid /= np.linalg.norm(n_mid, axis=1, keepdims=True)
    height = rng.uniform(0.001, 0.8 * m.d_max, (100, 1)) * rng.choice([-1.0, 1.0], (100, 1))
    above = np.vstack([m.V[v] + height * m.normals[v], mid + height * n_mid])
    # the concave side's points lie on the bisector of two faces, where the closest
    # point jumps: keep those whose closest point is the vertex or on the edge
    on_feature = [min(m.query(x).bary) == 0.0 for x in above]
    X = np.vstack([_near_points(m, rng, 100), above[on_feature]])
    errors, kinds = _rate_check(query_into, m, X)
    assert len(errors) > 0.9 * len(X)
    assert min(kinds.count(r) for r in (0, 1, 2)) >= 20, np.bincount(kinds)
    assert max(errors) < 1e-6


def test_foot_rates_on_the_faces_and_beyond_the_rim(coarse_phantom: SurfaceModel) -> None:
    """The normal-field foot's rates, and the closest point's where the projection falls
    back to it beyond the rim (``project_into``)."""
    m = coarse_phantom
    rng = np.random.default_rng(6)
    rim = m.V[np.unique(igl.boundary_loop(m.F))]
    outward = rim - rim.mean(axis=0)
    outward[:, 2] = 0.0
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    pick = rng.choice(len(rim), 100)
    beyond = rim[pick] + rng.uniform(0.002, 0.01, (100, 1)) * outward[pick]
    X = np.vstack([_near_points(m, rng, 200), beyond])
    errors, _ = _rate_check(project_into, m, X)
    assert len(errors) > 0.9 * len(X)
    assert max(errors) < 1e-6
