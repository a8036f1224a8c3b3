"""Red team, session 15: the geometry on meshes the other tests do not use.

Analytic surfaces (sphere caps of 0.1-0.3 m, a cylinder patch, the saddle
z = (x^2 - y^2) / (2a), a flat plane, a torus patch reaching into its saddle region, an
undulating height field), each meshed regularly (``tests.surfaces.grid_mesh``) and
irregularly (Delaunay of random points), at 5 mm to 1 mm edges, pushed through
``SurfaceModel`` and compared with independent truth: brute force over every face
(trimesh's point-triangle distance, another algorithm than the tree's), the closed
forms of the normal, the principal curvatures and the signed distance, finite
differences of s, and Richardson-extrapolated central differences of the controller's
rho (``tests.test_task``'s helper). Then a scan-like closed body in cm at an arbitrary
pose with holes, several components, non-manifold edges, duplicate, degenerate and
sliver faces and part of it flipped, through ``meshimp mesh prepare`` and ``mesh
inspect``.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray
from scipy.spatial import Delaunay, cKDTree
from scipy.spatial.transform import Rotation

from meshimp.control.task import SurfaceTask
from meshimp.geometry import DegenerateFaceError, SurfaceModel
from meshimp.geometry.prepare import Options, prepare, repair
from tests.meshes import add_bowtie, add_debris, add_fin, punch_hole
from tests.surfaces import grid_mesh
from tests.test_dmax import closed_loop, scores, seed_iii_a
from tests.test_task import BLOCKS, _errors, _pose

Float = NDArray[np.float64]
Int = NDArray[np.int64]
Patch = Callable[[Float, Float], Float]


# -- the surfaces and their truth --------------------------------------------------------


class Truth(NamedTuple):
    """A surface over a parameter disk: its map, and at a surface point its unit
    normal and principal curvatures (design.md's sign: a sphere with outward normals
    has +1/R), and, where there is one, the closed-form signed distance of any point."""

    fn: Patch
    normal_curvature: Callable[[Float, Float], tuple[Float, Float]]  # (u, v) -> (n, k)
    distance: Callable[[Float], Float] | None


def _graph(f: Callable[[Float, Float], tuple[Float, ...]]) -> Truth:
    """A height field z = f(x, y) with its derivatives (f, fx, fy, fxx, fxy, fyy);
    normals towards +z. Curvatures: the eigenvalues of -I^-1 II (the minus: design.md's
    dn = W X, so the bowl z = r^2 / 2R seen from above has -1/R)."""

    def fn(u: Float, v: Float) -> Float:
        return np.stack([u, v, f(u, v)[0]], axis=-1)

    def normal_curvature(u: Float, v: Float) -> tuple[Float, Float]:
        _, fx, fy, fxx, fxy, fyy = (np.broadcast_to(a, np.shape(u)) for a in f(u, v))
        w = np.sqrt(1 + fx**2 + fy**2)
        n = np.stack([-fx, -fy, np.ones_like(fx)], axis=-1) / w[..., None]
        first = np.stack([1 + fx**2, fx * fy, fx * fy, 1 + fy**2], -1).reshape(-1, 2, 2)
        second = np.stack([fxx, fxy, fxy, fyy], -1).reshape(-1, 2, 2) / w.reshape(-1, 1, 1)
        k = -np.sort(np.linalg.eigvals(np.linalg.solve(first, second)).real, axis=1)[:, ::-1]
        return n, np.sort(k, axis=1)[:, ::-1].reshape(*np.shape(u), 2)

    return Truth(fn, normal_curvature, None)


def sphere(R: float) -> Truth:
    def fn(u: Float, v: Float) -> Float:
        p = np.stack([u, v, np.full_like(u, R)], axis=-1)
        return R * p / np.linalg.norm(p, axis=-1, keepdims=True)

    def normal_curvature(u: Float, v: Float) -> tuple[Float, Float]:
        return fn(u, v) / R, np.full((*np.shape(u), 2), 1.0 / R)

    return Truth(fn, normal_curvature, lambda X: np.linalg.norm(X, axis=1) - R)


def cylinder(R: float) -> Truth:
    """About the y axis, outward normals, the patch around +z (u is arc length)."""

    def fn(u: Float, v: Float) -> Float:
        return np.stack([R * np.sin(u / R), v, R * np.cos(u / R)], axis=-1)

    def normal_curvature(u: Float, v: Float) -> tuple[Float, Float]:
        n = np.stack([np.sin(u / R), 0 * v, np.cos(u / R)], axis=-1)
        return n, np.stack(np.broadcast_arrays(1.0 / R, 0.0 * u), axis=-1)

    return Truth(fn, normal_curvature, lambda X: np.hypot(X[:, 0], X[:, 2]) - R)


def torus(R: float, r: float) -> Truth:
    """Outward normals; the patch around the outer equator, u and v arc lengths along
    the big circle there and along the tube: a parameter disk of radius 2 r reaches
    2 rad along the tube, past its top (pi / 2) into the saddle region, where the patch
    is no longer a graph over its mean plane (ARAP starts from the harmonic map). The
    torus's axis is y, the patch around +z (so the roll axis x lies along it)."""

    def angles(u: Float, v: Float) -> tuple[Float, Float]:
        return u / (R + r), v / r

    def fn(u: Float, v: Float) -> Float:
        a, b = angles(u, v)
        rho = R + r * np.cos(b)
        return np.stack([rho * np.sin(a), r * np.sin(b), rho * np.cos(a)], axis=-1)

    def normal_curvature(u: Float, v: Float) -> tuple[Float, Float]:
        a, b = angles(u, v)
        n = np.stack([np.cos(b) * np.sin(a), np.sin(b), np.cos(b) * np.cos(a)], axis=-1)
        k = np.stack(np.broadcast_arrays(1.0 / r, np.cos(b) / (R + r * np.cos(b))), axis=-1)
        return n, np.sort(k, axis=-1)[..., ::-1]

    def distance(X: Float) -> Float:
        return np.asarray(np.hypot(np.hypot(X[:, 2], X[:, 0]) - R, X[:, 1]) - r)

    return Truth(fn, normal_curvature, distance)


def saddle(a: float) -> Truth:
    zero = 0.0
    return _graph(
        lambda x, y: (
            (x**2 - y**2) / (2 * a),
            x / a,
            -y / a,
            1 / a + zero * x,
            zero * x,
            -1 / a + zero * x,
        )
    )


def plane() -> Truth:
    return _graph(lambda x, y: (0 * x, 0 * x, 0 * x, 0 * x, 0 * x, 0 * x))


def waves(A: float, lx: float, ly: float) -> Truth:
    """z = A sin(x / lx) cos(y / ly): a gently undulating height field."""

    def f(x: Float, y: Float) -> tuple[Float, ...]:
        s, c = np.sin(x / lx), np.cos(y / ly)
        sx, cy = np.cos(x / lx), -np.sin(y / ly)
        return (
            A * s * c,
            A * sx * c / lx,
            A * s * cy / ly,
            -A * s * c / lx**2,
            A * sx * cy / (lx * ly),
            -A * s * c / ly**2,
        )

    return _graph(f)


def disk_points(radius: float, h: float, irregular: bool, seed: int) -> tuple[Float, Int]:
    """Parameter points over a disk and their triangles: a square grid (alternating
    diagonals, ``grid_mesh``) cut to the disk, or random points (at least 0.3 h apart)
    inside a ring of rim points, triangulated by Delaunay."""
    if not irregular:
        t = np.arange(-radius, radius + h / 2, h)
        UV, F = grid_mesh(lambda u, v: np.stack([u, v, 0 * u], axis=-1), t, t)
        keep = np.linalg.norm(UV[F].mean(axis=1)[:, :2], axis=1) < radius
        F = F[keep]
        used = np.unique(F)
        remap = np.full(len(UV), -1)
        remap[used] = np.arange(len(used))
        return UV[used, :2], remap[F]
    rng = np.random.default_rng(seed)
    n = int(np.pi * radius**2 / (h * h * np.sqrt(3) / 2))
    r, t = 0.97 * radius * np.sqrt(rng.random(n)), 2 * np.pi * rng.random(n)
    rim = np.linspace(0.0, 2 * np.pi, int(2 * np.pi * radius / h), endpoint=False)
    P = np.vstack(
        [
            radius * np.column_stack([np.cos(rim), np.sin(rim)]),
            np.column_stack([r * np.cos(t), r * np.sin(t)]),
        ]
    )
    keep = np.ones(len(P), dtype=bool)
    for i, j in sorted(cKDTree(P).query_pairs(0.3 * h)):
        if keep[i] and keep[j]:
            keep[max(i, j)] = False  # rim points come first and stay
    P = P[keep]
    return P, np.asarray(Delaunay(P).simplices, dtype=np.int64)


def mesh(
    truth: Truth, radius: float, h: float, irregular: bool, seed: int = 0
) -> tuple[SurfaceModel, Float]:
    """The model and the parameters (u, v) of its vertices."""
    UV, F = disk_points(radius, h, irregular, seed)
    V = truth.fn(UV[:, 0], UV[:, 1])
    return SurfaceModel.from_arrays(V, F, use_cache=False), UV


def brute_force(V: Float, F: Int, X: Float) -> tuple[Float, Float]:
    """Distance and closest point of each x over every face (trimesh's triangle
    projection: another algorithm than the tree's)."""
    T = V[F]
    dist, point = np.empty(len(X)), np.empty((len(X), 3))
    for i, x in enumerate(X):
        c = trimesh.triangles.closest_point(T, np.repeat(x[None], len(T), axis=0))
        d = np.linalg.norm(c - x, axis=1)
        k = int(np.argmin(d))
        dist[i], point[i] = d[k], c[k]
    return dist, point


SURFACES: dict[str, tuple[Truth, float]] = {
    # name: (truth, parameter-disk radius, m)
    "sphere R=0.1": (sphere(0.1), 0.04),
    "sphere R=0.3": (sphere(0.3), 0.06),
    "cylinder R=0.12": (cylinder(0.12), 0.05),
    "saddle a=0.1": (saddle(0.1), 0.04),
    "plane": (plane(), 0.05),
    "torus 0.25/0.04": (torus(0.25, 0.04), 0.08),
    "waves 4 mm": (waves(0.004, 0.02, 0.025), 0.05),
}
# (surface, edge length h, irregular): the 1 mm meshes over half the disk (their
# brute force and preprocessing stay within a few seconds)
CASES = [
    (name, h, irregular)
    for name in SURFACES
    for h, irregular in ((5e-3, False), (5e-3, True), (2.5e-3, True), (1e-3, False))
]
_MESHES: dict[tuple[str, float, bool], tuple[SurfaceModel, Float]] = {}


def case_mesh(name: str, h: float, irregular: bool) -> tuple[SurfaceModel, Float]:
    key = (name, h, irregular)
    if key not in _MESHES:
        truth, radius = SURFACES[name]
        _MESHES[key] = mesh(truth, radius if h > 1e-3 else radius / 2, h, irregular)
    return _MESHES[key]


def _longest_edge(m: SurfaceModel) -> float:
    E = m.V[m.F[:, [1, 2, 0]]] - m.V[m.F]
    return float(np.linalg.norm(E, axis=2).max())


# -- closest point, distance and its sign --------------------------------------------------


@pytest.mark.parametrize(("name", "h", "irregular"), CASES)
def test_closest_point_is_the_brute_force_one(name: str, h: float, irregular: bool) -> None:
    """Near and 1 m far points, points exactly on vertices, on edge midpoints, on the rim
    and beyond it: the tree's distance is the brute force's to round-off (1e-12 m; both
    compute it in float64 from the same triangle) and its point lies on the mesh at that
    distance (ties between equally near faces may pick either). On a vertex the answer is
    the vertex itself, distance 0."""
    m, UV = case_mesh(name, h, irregular)
    rng = np.random.default_rng(len(m.F))
    lo, hi = m.V.min(axis=0) - 0.02, m.V.max(axis=0) + 0.02
    rim = np.unique(m.F[np.linalg.norm(UV[m.F].mean(axis=1), axis=1) > 0.9 * np.abs(UV).max()])
    f = m.F[rng.integers(0, len(m.F), 6)]
    centre = m.V.mean(axis=0)
    outward = m.V[rim[:6]] - centre
    X = np.vstack(
        [
            rng.uniform(lo, hi, (30, 3)),
            centre
            + rng.normal(size=(6, 3)) / np.linalg.norm(rng.normal(size=(6, 3)), axis=1)[:, None],
            m.V[rng.integers(0, len(m.V), 6)],
            0.5 * (m.V[f[:, 0]] + m.V[f[:, 1]]),
            m.V[rim[:6]],
            m.V[rim[:6]] + 0.3 * outward,
        ]
    )
    dist, _ = brute_force(m.V, m.F, X)
    for x, d in zip(X, dist, strict=True):
        q = m.query(x)
        assert abs(abs(q.distance) - d) < 1e-12, (x, q.distance, d)
        assert abs(np.linalg.norm(x - q.point) - d) < 1e-12
        tri = m.V[m.F[q.face]]
        assert np.linalg.norm(q.bary @ tri - q.point) < 1e-12 and q.bary.min() >= -1e-12
    for v in rng.integers(0, len(m.V), 6):
        q = m.query(m.V[v])
        assert q.distance == 0.0 and np.array_equal(q.point, m.V[v])


@pytest.mark.parametrize(("name", "h", "irregular"), CASES)
def test_normals_curvatures_and_signed_distance_match_the_closed_form(
    name: str, h: float, irregular: bool
) -> None:
    """At the vertices of the inner 60% of the disk (the 5-ring fit there has a full
    neighbourhood):

    - the normal within 0.6 h kappa_max rad (+1e-9): angle-weighted vertex normals are
      first order in h on irregular triangles (measured up to 0.54 h kappa on the
      Delaunay sphere cap, 0.53 on the torus), second order on the symmetric grid;
    - the principal curvatures within 0.6 kappa_max h / 5 mm at worst and 0.3 at the
      median (+1e-9 1/m): the quadric fit over the 5-ring has an O(h) error on irregular
      triangles and a bias where the curvature varies within the ring (the waves vary
      over 20 mm, the ring spans 25 mm at 5 mm edges: worst 0.25, median 0.14);
    - where the distance has a closed form, d at 0.5 d_max (at most 10 mm) along the
      true normal on either side within kappa_max L^2 / 4 of it, L the longest edge
      (a triangle of a surface curved at most kappa deviates from it by at most
      kappa r_c^2 / 2 <= kappa L^2 / 6 to leading order, r_c its circumradius or L / 2
      where it is obtuse), and its sign always the true side's."""
    m, UV = case_mesh(name, h, irregular)
    truth, radius = SURFACES[name]
    inner = np.flatnonzero(np.linalg.norm(UV, axis=1) < 0.6 * np.abs(UV).max())
    n_true, k_true = truth.normal_curvature(UV[inner, 0], UV[inner, 1])
    kappa = float(np.abs(k_true).max())
    angle, k_err = [], []
    for v, nt, kt in zip(inner, n_true, k_true, strict=True):
        q = m.query(m.V[v])
        angle.append(np.arccos(min(1.0, float(q.normal @ nt))))
        k_err.append(np.abs(np.array([q.k1, q.k2]) - kt).max())
    assert max(angle) <= 0.6 * h * kappa + 1e-9, (max(angle), h * kappa)
    assert max(k_err) <= 0.6 * kappa * h / 5e-3 + 1e-9, max(k_err)
    assert float(np.median(k_err)) <= 0.3 * kappa * h / 5e-3 + 1e-9
    if truth.distance is None:
        return
    D = min(0.5 * m.d_max, 0.01)
    L = _longest_edge(m)
    for side in (1.0, -1.0):
        X = m.V[inner] + side * D * n_true
        d_true = truth.distance(X)
        d = np.array([m.query(x).distance for x in X])
        assert np.abs(d - d_true).max() <= kappa * L**2 / 4, (np.abs(d - d_true).max(), L)
        assert np.all(np.sign(d) == side)


# -- the parametrization and the controller's Jacobian --------------------------------------

JACOBIAN_CASES = [
    ("torus 0.25/0.04", 2.5e-3, True),
    ("waves 4 mm", 2.5e-3, True),
    ("saddle a=0.1", 5e-3, True),
    ("sphere R=0.3", 1e-3, False),
    ("cylinder R=0.12", 5e-3, False),
    ("plane", 5e-3, True),
]


@pytest.mark.parametrize(("name", "h", "irregular"), JACOBIAN_CASES)
def test_task_jacobian_against_richardson_differences(name: str, h: float, irregular: bool) -> None:
    """The controller's exact Jacobian of rho = (s1, s2, d, eps, roll) at 40 poses over
    the inner faces (``tests.test_task._errors``: tips within 0.9 d_max, tilted up to
    1 rad): within 1e-6 as there (the rates are exact; the differences' truncation and
    round-off are below 1e-8), at most 10% of the poses skipped for a stencil across an
    edge. On the plane the normal is constant, so eps and roll do not change with the
    tip's position: those blocks (zero, where a relative error means nothing) are held
    to 1e-12 absolute instead."""
    m, UV = case_mesh(name, h, irregular)
    inner = np.flatnonzero(np.linalg.norm(UV[m.F].mean(axis=1), axis=1) < 0.6 * np.abs(UV).max())
    flat = m.kappa_max == 0.0
    blocks = tuple(b for b in BLOCKS if not (flat and b[2] in ("eps v", "roll v")))
    err, skipped = _errors(m, inner, 40, 7, blocks)
    assert err.max() < 1e-6, err.max(axis=0)
    assert skipped <= 0.1 * (len(err) + skipped)
    if flat:
        rng = np.random.default_rng(8)
        task = SurfaceTask(m, roll_axis=np.array([1.0, 0.0, 0.0]))
        for _ in range(20):
            J = task.evaluate(*_pose(m, int(rng.choice(inner)), rng)).J
            assert np.abs(J[3:6, 0:3]).max() < 1e-12


def test_grad_s_against_differences_of_s() -> None:
    """grad_s (the vertex-averaged face gradients, interpolated) against central
    differences of s at the closest point, along tangent steps of 2 edge lengths, on the
    irregular torus patch (curved both ways and past the top of the tube): the average
    of the neighbouring faces' gradients differs from the local slope by O(h kappa)
    (h kappa = 0.06 here) plus the ARAP map's own variation over the ring (measured:
    median 0.26%, worst 0.8%); allowed 1% median and 3% worst. ``(grad s1, grad s2,
    n)`` right-handed everywhere."""
    m, UV = case_mesh("torus 0.25/0.04", 2.5e-3, True)
    rng = np.random.default_rng(3)
    inner = np.flatnonzero(np.linalg.norm(UV, axis=1) < 0.6 * np.abs(UV).max())
    step = 5e-3
    errors = []
    for v in rng.choice(inner, 100, replace=False):
        q = m.query(m.V[v])
        assert q.grad_s is not None and q.s is not None
        assert np.cross(q.grad_s[0], q.grad_s[1]) @ q.normal > 0
        t = np.cross(q.normal, rng.normal(size=3))
        t /= np.linalg.norm(t)
        a, b = m.query(m.V[v] + step * t).s, m.query(m.V[v] - step * t).s
        assert a is not None and b is not None
        fd = (a - b) / (2 * step)
        errors.append(np.linalg.norm(q.grad_s @ t - fd) / np.linalg.norm(fd))
    assert float(np.median(errors)) < 0.01 and max(errors) < 0.03, (np.median(errors), max(errors))


# -- defects found -----------------------------------------------------------------------


def test_a_flat_surface_has_a_finite_distance_bound() -> None:
    """kappa = 0 made r_min and the recommended d_max infinite: the distance spring
    then never saturates (its force bound k_d (d_max + |d_d|) is gone), tests' poses at
    0.9 d_max were NaN and ``mesh inspect --json`` printed ``Infinity`` (not JSON). The
    default is capped at 0.5 m, the largest d_max a config may set (meshimp/schema.py)."""
    m, _ = case_mesh("plane", 5e-3, True)
    assert m.r_min == np.inf and m.d_max == 0.5
    big, _ = mesh(sphere(1.0), 0.05, 5e-3, False)  # 0.8 r_min = 0.8 m: capped too
    assert 0.5 == big.d_max < 0.8 * big.r_min


def _cap_with(extra: Callable[[Float, Int], tuple[Float, Int, int]]) -> tuple[Float, Int, int]:
    truth, radius = SURFACES["sphere R=0.1"]
    UV, F = disk_points(radius, 5e-3, False, 0)
    return extra(truth.fn(UV[:, 0], UV[:, 1]), F)


def _directed(F: Int) -> set[tuple[int, int]]:
    return {(int(f[t]), int(f[(t + 1) % 3])) for f in F for t in range(3)}


def _rim_sliver(V: Float, F: Int) -> tuple[Float, Int, int]:
    """A face hung on a rim edge whose third vertex lies 0.1 um off the edge's middle
    (its altitude 2e-5 of the edge): its normal, and that vertex's, which only it
    sets, are the sliver's, not the surface's. Wound as its neighbour."""
    edges = _directed(F)
    a, b = next((a, b) for a, b in edges if (b, a) not in edges)  # a rim edge, a -> b
    apex = 0.5 * (V[a] + V[b]) + [0.0, 0.0, 1e-7]
    return np.vstack([V, apex]), np.vstack([F, [b, a, len(V)]]), len(F)


def _inner_sliver(V: Float, F: Int) -> tuple[Float, Int, int]:
    """Two faces (a, b, c), (b, a, d) of the interior re-split at a vertex m 0.1 um off
    the middle of their edge a-b: (a, b, c), the sliver (b, a, m), (m, a, d), (b, m, d).
    A manifold, consistently wound disk, each edge twice."""
    centre = int(np.argmin(np.linalg.norm(V[:, :2], axis=1)))
    i = int(np.flatnonzero((F == centre).any(axis=1))[0])
    a, b, c = F[i]
    j = next(k for k, f in enumerate(F) if (b, a) in _directed(f[None]))
    d = next(int(x) for x in F[j] if x not in (a, b))
    normal = np.cross(V[b] - V[a], V[c] - V[a])
    m_pos = 0.5 * (V[a] + V[b]) - 1e-7 * normal / np.linalg.norm(normal)
    mid = len(V)
    F2 = np.delete(F, [j], axis=0)
    F2 = np.vstack([F2, [[b, a, mid], [mid, a, d], [b, mid, d]]])
    return np.vstack([V, m_pos]), F2, len(F2) - 3


@pytest.mark.parametrize("make", [_rim_sliver, _inner_sliver], ids=["rim", "interior"])
def test_a_sliver_face_is_refused_by_name(
    make: Callable[[Float, Int], tuple[Float, Int, int]],
) -> None:
    """A sliver (area 1e-10 m^2 on 5 mm edges: above the zero-area test's 1e-10 h^2)
    was accepted and its normal, at 90 degrees to the surface's, went into the vertex
    normals. 2 mm above the rim sliver (a sphere of R = 0.1 m, outward) ``query`` gave
    d = -2 mm, a normal 99 degrees off and k2 = -10.1 1/m for +10; below the interior
    one a normal 44 degrees off and k2 = 5.4 (the sliver's apex normal is 45 degrees
    off: its obtuse corner weighs half the angle sum). Such a face written to an OBJ
    (collinear to the file's digits) also moved kappa_max, so d_max, by 25%.
    The validation now refuses a face thinner than 1e-3 of the median edge (its normal
    is then set by the last digits of its coordinates: a 0.3 m scan in float32 STL is
    rounded to 0.04 um, 1 degree of a 2 um altitude), naming the face."""
    V, F, sliver = _cap_with(make)
    with pytest.raises(DegenerateFaceError, match=rf"sliver.*\[{sliver}\]"):
        SurfaceModel.from_arrays(V, F, use_cache=False)


@pytest.mark.parametrize("make", [_rim_sliver, _inner_sliver], ids=["rim", "interior"])
def test_prepare_collapses_a_sliver(make: Callable[[Float, Int], tuple[Float, Int, int]]) -> None:
    """``mesh prepare``, which the refusal points to, collapses the sliver as it does a
    zero-area face (before, only zero-area ones: the sliver went through and the
    prepared surface was refused), and the answer 2 mm above where it was is the
    sphere's: d = +2 mm within the chord sag (kappa h^2 / 8 = 31 um), the normal within
    0.6 h kappa as in the closed-form test above."""
    V, F, sliver = _cap_with(make)
    where = V[F[sliver]].mean(axis=0)
    out = prepare(V, F, "sliver", Options(smooth_iterations=0))
    m = SurfaceModel.from_arrays(out.V, out.F, use_cache=False)
    n = where / np.linalg.norm(where)
    q = m.query(where + 2e-3 * n)
    assert abs(q.distance - 2e-3) < 31e-6 + abs(np.linalg.norm(where) - 0.1)
    assert np.arccos(min(1.0, float(q.normal @ n))) < 0.6 * 5e-3 * 10.0


def scroll(R0: float, gap: float, turns: float, width: float, h: float) -> tuple[Float, Int]:
    """A strip rolled into a spiral about the y axis, r = R0 - gap theta / 2 pi: each turn
    ``gap`` inside the last, the curvature at most 1 / r at the inner end (a disk: one
    rim). The sheets face each other as a skin fold's or an arm's and the torso's do."""
    theta = [0.0]
    while theta[-1] < 2 * np.pi * turns:  # arc steps of h
        theta.append(theta[-1] + h / (R0 - gap * theta[-1] / (2 * np.pi)))
    th = np.array(theta)
    y = np.linspace(-width / 2, width / 2, int(round(width / h)) + 1)

    def fn(a: Float, b: Float) -> Float:
        r = R0 - gap * a / (2 * np.pi)
        return np.stack([r * np.sin(a), b, r * np.cos(a)], axis=-1)

    return grid_mesh(fn, th, y)


def test_d_max_stays_below_the_gap_to_another_sheet() -> None:
    """A scroll of 1.3 turns (R0 = 40 mm, turns 12 mm apart, 2 mm edges): the curvature
    alone (at most 1 / 23.4 mm) recommended d_max = 18.7 mm, but halfway between two
    turns, 6 mm from each, the closest point jumps to the other sheet: 7 mm inside the
    outer turn ``query`` answered the inner turn, d = +5 mm for -7 and s 0.2 m away along
    the strip, a silent wrong answer well within d_max. d_max must keep every point along
    a vertex's normal, within d_max on either side, closest to that vertex's own sheet:
    d there is the offset (to the chord sag kappa h^2 / 8 = 20 um and the normal's O(h
    kappa) tilt, 1e-4 of the offset). The reach found is the gap / 1.9 of parallel
    sheets (``differential.reach``: 6.32 mm) to 0.1 mm (the spiral's normals are not
    quite radial, the gap along them a little smaller), and the note names it; none of
    the analytic patches above has one (reach inf)."""
    V, F = scroll(0.04, 0.012, 1.3, 0.05, 2e-3)
    m = SurfaceModel.from_arrays(V, F, use_cache=False)
    assert abs(m.reach - 0.012 / 1.9) < 1e-4 and m.d_max == pytest.approx(0.8 * m.reach)
    assert any("another sheet" in n for n in m.notes)
    with pytest.raises(ValueError, match=r"d_max=0.01 m must be below reach=0.0062.*vertex \d+ at"):
        SurfaceModel.from_arrays(V, F, d_max=0.01)
    assert all(case_mesh(*c)[0].reach == np.inf for c in CASES)
    t = np.linspace(-1.0, 1.0, 9) * m.d_max
    for v in np.random.default_rng(4).choice(len(m.V), 200, replace=False):
        for ti in t:
            q = m.query(m.V[v] + ti * m.normals[v])
            assert abs(q.distance - ti) < 20e-6 + 1e-3 * abs(ti), (v, ti, q.distance)


# -- a scan-like body through mesh prepare ------------------------------------------------

BODY_AXES_CM = np.array([14.0, 9.0, 22.0])
BODY_R = Rotation.from_euler("xyz", [20.0, -35.0, 110.0], degrees=True).as_matrix()
BODY_T_CM = np.array([30.0, -12.0, 85.0])


def body_cm(seed: int, subdivisions: int = 5) -> tuple[Float, Int, int]:
    """A closed ellipsoid 28 x 18 x 44 cm in cm (icosphere, ~5.5 mm edges at 5), 0.5 mm
    noise along the normals, at an arbitrary pose (BODY_R, BODY_T_CM), with what a
    clinic's export brings: a 12 mm dropout on the front (filled) and a 6 cm one on the
    back, a 10-edge fin (each edge three faces), a speck, a bow-tie vertex, five
    duplicate faces, a zero-area face, and the front's upper patch (y > 6, z > 8 cm)
    wound the other way.

    Returns:
        V, F and the number of faces wound the other way.
    """
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(subdivisions, 1.0)
    V = np.asarray(s.vertices) * BODY_AXES_CM
    F = np.asarray(s.faces, dtype=np.int64)
    n = V / BODY_AXES_CM**2
    V = V + rng.normal(0.0, 0.05, (len(V), 1)) * n / np.linalg.norm(n, axis=1, keepdims=True)
    F = punch_hole(V, F, np.array([0.0, 9.0, 0.0]), 0.6)
    F = punch_hole(V, F, np.array([0.0, -9.0, 5.0]), 3.0)

    def nearest(p: list[float]) -> int:
        return int(np.argmin(np.linalg.norm(V - p, axis=1)))

    V, F, _ = add_fin(V, F, nearest([14.0, 0.0, -5.0]), nearest([13.0, 0.0, -12.0]), 0.8)
    V, F = add_debris(V, F, np.array([0.0, 14.0, 0.0]), 0.5)
    V, F = add_bowtie(V, F, nearest([-14.0, 0.0, 0.0]), 0.5)
    a, b = F[100, 0], F[100, 1]
    V, F = np.vstack([V, 0.5 * (V[a] + V[b])]), np.vstack([F, F[:5], [[b, a, len(V)]]])
    flip = (V[F, 1] > 6.0).all(axis=1) & (V[F, 2].mean(axis=1) > 8.0)
    F[flip] = F[flip, ::-1]
    return V @ BODY_R.T + BODY_T_CM, F, int(flip.sum())


def body_distance_mm(X_m: Float) -> Float:
    """Signed distance (mm, outward +) of points in metres, base frame, from the
    noise-free ellipsoid: g / |grad g| with g = sum (x_i / a_i)^2 - 1 (first order: 2 um
    at 1 mm off a surface curved 12 1/m at most)."""
    x = (X_m * 100.0 - BODY_T_CM) @ BODY_R / BODY_AXES_CM  # body frame over the axes
    g = np.sum(x**2, axis=1) - 1.0
    grad = 2.0 * x / BODY_AXES_CM
    return np.asarray(10.0 * g / np.linalg.norm(grad, axis=1))


def test_a_flipped_patch_is_not_cut_off_as_a_component() -> None:
    """A scan with a non-manifold edge anywhere made ``repair`` split the mesh with
    libigl's split_nonmanifold, which also cuts along every seam of inconsistent
    winding: the patch wound the other way (671 faces, 450 cm^2 of the front) came off
    as a component and was dropped (``faces_in_dropped_components``; 156 faces of the
    coarser body here) or, without a ROI,
    the mesh refused as '2 connected components of comparable size'. The winding is
    made consistent first; the split cuts only the fin and the bow-tie, and the patch is
    kept, turned."""
    V, F, flipped = body_cm(0, subdivisions=4)
    V, F, info = repair(V * 1e-2, F, "body")
    fin = info["non_manifold_edges"]
    assert fin > 0 and info["non_manifold_vertices"] >= 1
    # dropped: the speck (80 faces), the fin's two a path edge and the bow-tie's 2
    assert info["faces_in_dropped_components"] == 80 + 2 * fin + 2, info
    assert info["reoriented_faces"] == flipped


def _meshimp(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "meshimp", *args], capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def prepared_body(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The body (full resolution) as an OBJ in cm through ``meshimp mesh prepare`` with
    a 7 cm region of interest on its front, over the filled dropout and under the
    flipped patch; the output (cm) and the report."""
    d = tmp_path_factory.mktemp("body")
    V, F, _ = body_cm(0)
    trimesh.Trimesh(V, F, process=False).export(d / "body.obj")
    centre = (BODY_R @ [0.0, 9.0, 2.0] + BODY_T_CM) / 100.0  # m, the file's frame
    out = d / "roi.obj"
    r = _meshimp(
        "mesh", "prepare", str(d / "body.obj"), "--units", "cm", "--out", str(out),
        "--roi-center", *map(str, centre), "--roi-radius", "0.07", "--json",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out, json.loads(r.stdout)


def test_mesh_prepare_turns_the_scan_into_the_body(
    prepared_body: tuple[Path, dict[str, Any]],
) -> None:
    """The report counts what was wrong (the fin's 10 edges, the bow-tie, 5 duplicates,
    the zero-area face, the flipped patch turned, the speck dropped, the 12 mm dropout
    filled); the output is in cm, where the body is (the pose kept), outward, and its
    distance from the noise-free ellipsoid 0.24 mm RMS (0.8 max) for 0.5 mm of noise:
    allowed 0.3 RMS (Taubin's 40 steps halve white noise at the edge length, measured
    0.31-0.33 on 1 mm on the phantom) and 1.5 max; the area (137.6 cm^2) at least 85% of
    the 7 cm geodesic disk's, pi 7^2 within 0.4% on this ellipsoid (K r^2 / 12)."""
    out, rep = prepared_body
    fix = rep["repair"]
    assert fix["non_manifold_edges"] == 10 and fix["non_manifold_vertices"] == 1
    assert fix["duplicate_faces"] == 5 and fix["degenerate_faces"] == 1
    assert fix["reoriented_faces"] > 0 and fix["faces_in_dropped_components"] == 80 + 20 + 2
    assert rep["holes"]["filled"] == 1 and 12.0 < rep["holes"]["filled_at"][0]["diameter_mm"] < 30.0
    m = SurfaceModel.from_file(out, units="cm", use_cache=False)
    d = body_distance_mm(m.V)
    assert float(np.sqrt(np.mean(d**2))) < 0.3 and float(np.abs(d).max()) < 1.5
    x = (m.V * 100.0 - BODY_T_CM) @ BODY_R / BODY_AXES_CM**2  # the body's outward normal
    outward = (x / np.linalg.norm(x, axis=1, keepdims=True)) @ BODY_R.T
    assert np.einsum("ij,ij->i", m.normals, outward).min() > 0.95
    assert rep["after"]["area_cm2"] > 0.85 * np.pi * 7.0**2
    info = json.loads(
        _meshimp("mesh", "inspect", str(out), "--units", "cm", "--json").stdout,
        parse_constant=lambda c: pytest.fail(f"not JSON: {c}"),
    )
    assert info["faces"] == len(m.F) and info["d_max_recommended_mm"] == pytest.approx(
        m.d_max * 1e3
    )


BAD_MESHES: dict[str, tuple[Callable[[Float, Int], tuple[Float, Int]], str]] = {
    # name: (the defect made on the sphere cap, what the one-line refusal must say)
    "non-manifold edge": (
        lambda V, F: (np.vstack([V, V[F[10, 0]] + 0.01]), np.vstack([F, [[*F[10, :2], len(V)]]])),
        r"1 edges shared by more than two faces, e.g. vertex pairs .*faces involved: \[.*396\]",
    ),
    "duplicate face": (
        lambda V, F: (V, np.vstack([F, F[:1, ::-1]])),
        r"edges shared by more than two faces.*faces involved: \[0, .*396\]",
    ),
    "repeated vertex": (
        lambda V, F: (V, np.vstack([F, [[5, 5, 6]]])),
        r"degenerate faces.*\[396\]",
    ),
    "two components": (
        lambda V, F: (np.vstack([V, V + [0.2, 0, 0]]), np.vstack([F, F + len(V)])),
        r"2 connected components with \[396, 396\] faces",
    ),
    "hole": (
        lambda V, F: (V, F[~(np.linalg.norm(V - V[len(V) // 2], axis=1) < 0.01)[F].any(axis=1)]),
        r"not a disk \(2 boundary loops",
    ),
    "in mm": (lambda V, F: (V * 1000, F), r"extent|units"),
    "NaN vertex": (
        lambda V, F: (np.where(np.arange(len(V))[:, None] == 7, np.nan, V), F),
        r"NaN.*\[7\]",
    ),
}


@pytest.mark.parametrize("name", BAD_MESHES)
def test_mesh_inspect_refuses_a_bad_mesh_in_one_line(name: str, tmp_path: Path) -> None:
    """Each defect on the sphere cap, written as an OBJ: ``meshimp mesh inspect`` exits 2
    with one line naming the file and the defect with its ids, no traceback."""
    make, says = BAD_MESHES[name]
    truth, radius = SURFACES["sphere R=0.1"]
    UV, F = disk_points(radius, 5e-3, False, 0)
    V, F = make(truth.fn(UV[:, 0], UV[:, 1]), F)
    p = tmp_path / "bad.obj"
    trimesh.Trimesh(V, F, process=False).export(p)
    r = _meshimp("mesh", "inspect", str(p), "--no-cache")
    assert r.returncode == 2 and r.stdout == "", (r.stdout, r.stderr)
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(f"meshimp: error: {p}: ") and re.search(says, r.stderr), r.stderr


def test_closed_loop_on_the_prepared_scan(prepared_body: tuple[Path, dict[str, Any]]) -> None:
    """The prepared scan as a config's surface (cm, placed by position and rpy so that
    s = 0 lies where the phantom's top is, its normal up): the service loop with the
    config's controller and the MuJoCo emulator of that body (``tests.test_dmax``),
    a Lissajous of 20 mm at d0 = -4 mm, 6 s of arm time. No fault, no contact lost;
    over the last 2 s d within 0.1 mm of -4 mm (measured 11 um: the distance spring
    against the tissue at rest in d) and s within 3 mm of its set-point (measured
    1.3 mm: Table I's springs lag the moving set-point, docs/derivations.md)."""
    out, _ = prepared_body
    m = SurfaceModel.from_file(out, units="cm", use_cache=False)
    centre, normal = m.at_s([0.0, 0.0])
    up, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [normal])
    cfg = seed_iii_a()
    cfg["surface"] = {
        "mesh": str(out),
        "units": "cm",
        "position": (np.array([0.55, 0.0, 0.08]) - up.apply(centre)).tolist(),
        "rpy": up.as_euler("xyz").tolist(),
    }
    lissajous = {"type": "lissajous", "amplitude": 0.02, "omega0": 0.12, "d0": -0.004}
    cfg["control"]["modes"]["autonomous"]["trajectory"] = lissajous
    run = closed_loop(cfg, 6.0)
    with warnings.catch_warnings():  # d's RMSE where d_d > 0: never here (nan)
        warnings.simplefilter("ignore", RuntimeWarning)
        assert run.faults == 0 and scores(run)["contact_loss_events"] == 0
    late = run.t > 4.0
    assert abs(run.rho[late, 2].mean() + 0.004) < 1e-4
    assert np.abs(run.rho[late, :2] - run.rho_d[late, :2]).max() < 3e-3


def test_the_medial_plane_of_a_thin_closed_part() -> None:
    """A closed lens 80 mm across and 4 mm thick (an ellipsoid 40 x 40 x 2 mm, icosphere
    of 5 subdivisions, outward), without s: at its centre, on the medial plane, d is
    -2 mm to the chord sag (the top's curvature 2 / 40^2 mm = 1.25 1/m: sub-um) whichever
    sheet answers, and the brute force's; 1 um above or below it the nearer sheet
    answers, d still negative and its normal pointing away from the point. Its rim is
    curved 10 1/mm: the recommended d_max (0.8 of 0.1 mm, robust) keeps the controller
    off the medial plane."""
    s = trimesh.creation.icosphere(5, 1.0)
    V = np.asarray(s.vertices) * [0.04, 0.04, 0.002]
    m = SurfaceModel.from_arrays(V, s.faces, parametrize=False, use_cache=False)
    assert m.d_max < 0.8 * 0.0021
    dist, _ = brute_force(m.V, m.F, np.zeros((1, 3)))
    q = m.query([0.0, 0.0, 0.0])
    assert abs(q.distance + 0.002) < 1e-6 and abs(-q.distance - dist[0]) < 1e-12
    for z in (1e-6, -1e-6):
        q = m.query([0.0, 0.0, z])
        assert q.distance < 0 and np.sign(q.normal[2]) == np.sign(z) and abs(q.normal[2]) > 0.999


def test_sign_of_d_around_a_closed_noisy_body_at_a_pose() -> None:
    """The closed body (no holes, no defects, 0.5 mm noise) in cm at its pose, without s:
    at 300 points within 30 cm of its centre, d's sign is the noise-free ellipsoid's
    side wherever that is more than 2 mm away (4 sigma of the noise), |d| the brute
    force's at 40 of them, and at the centre d = -9 cm (the shortest half axis) to
    2 mm."""
    rng = np.random.default_rng(0)
    s = trimesh.creation.icosphere(5, 1.0)
    V = np.asarray(s.vertices) * BODY_AXES_CM
    n = V / BODY_AXES_CM**2
    V = V + rng.normal(0.0, 0.05, (len(V), 1)) * n / np.linalg.norm(n, axis=1, keepdims=True)
    m = SurfaceModel.from_arrays(
        V @ BODY_R.T + BODY_T_CM, s.faces, units="cm", parametrize=False, use_cache=False
    )
    X = (rng.uniform(-30.0, 30.0, (300, 3)) + BODY_T_CM) / 100.0
    d = np.array([m.query(x).distance for x in X])
    truth = body_distance_mm(X)
    clear = np.abs(truth) > 2.0
    assert clear.sum() > 250 and np.all(np.sign(d[clear]) == np.sign(truth[clear]))
    dist, _ = brute_force(m.V, m.F, X[:40])
    assert np.abs(np.abs(d[:40]) - dist).max() < 1e-12
    assert abs(m.query(BODY_T_CM / 100.0).distance + 0.09) < 2e-3


def test_a_flipped_part_is_turned_with_a_note() -> None:
    """The sphere cap with 50 of its faces wound the other way (neither the majority nor
    a component): loaded, turned back, said in a note naming how many, and every
    answer (normal, d, curvature) the cleanly wound cap's."""
    truth, radius = SURFACES["sphere R=0.1"]
    UV, F = disk_points(radius, 5e-3, False, 0)
    V = truth.fn(UV[:, 0], UV[:, 1])
    flipped = F.copy()
    flipped[:50] = flipped[:50, ::-1]
    clean = SurfaceModel.from_arrays(V, F, use_cache=False)
    m = SurfaceModel.from_arrays(V, flipped, use_cache=False)
    assert any(n.startswith("re-oriented 50 faces") for n in m.notes), m.notes
    for x in np.random.default_rng(9).normal(0.0, 0.02, (50, 3)) + [0.0, 0.0, 0.1]:
        a, b = m.query(x), clean.query(x)
        assert a.distance == b.distance and np.array_equal(a.normal, b.normal) and a.k1 == b.k1
