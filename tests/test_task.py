"""Task Jacobian against finite differences of what the controller computes.

``SurfaceTask.evaluate`` calls the compiled ``task_coordinates`` the controller's law
calls. On a face, rho is a smooth function of the tool pose (the foot of the
interpolated normal field, docs/derivations.md, "The exact Jacobian on a mesh"); across
the ruled surface over an edge it is continuous but its one-sided derivatives differ
(the two faces' vertex data), so it has no derivative there. A central difference
whose stencil straddles that surface measures neither side: the largest of the steps
STEPS_V whose whole stencil keeps the proxy's face is used, Richardson-extrapolated
from h and h / 2, and a pose whose stencil leaves the face even at the smallest step is
skipped and counted (a small fraction: the strip within a few um of an edge).
Rotations do not move the proxy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from meshimp.control.task import SurfaceTask
from meshimp.geometry import SurfaceModel, phantom
from tests.surfaces import cylinder_patch, sphere_cap

STEPS_V = (2e-4, 2e-5, 2e-6)  # m
STEP_W = 1e-4  # rad
# the blocks compared: (rows, columns, name)
Block = tuple[slice, slice, str]
BLOCKS: tuple[Block, ...] = (
    (slice(0, 2), slice(0, 3), "s v"),
    (slice(2, 3), slice(0, 3), "d v"),
    (slice(3, 5), slice(0, 3), "eps v"),
    (slice(3, 5), slice(3, 6), "eps w"),
    (slice(5, 6), slice(0, 3), "roll v"),
    (slice(5, 6), slice(3, 6), "roll w"),
)
Mesh = tuple[NDArray[np.float64], NDArray[np.int64]]


def _wrap(diff: NDArray[np.float64]) -> NDArray[np.float64]:
    diff[5:] = np.angle(np.exp(1j * diff[5:]))  # roll differences across the +-pi cut
    return diff


def _richardson(central: Callable[[float], NDArray[np.float64]], h: float) -> NDArray[np.float64]:
    return (4 * central(h / 2) - central(h)) / 3


def _fd(
    task: SurfaceTask, p: NDArray[np.float64], R: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """(m, 6) finite-difference Jacobian, or None if no step keeps the proxy's face."""
    face = task.evaluate(p, R).face
    for h in STEPS_V:
        cols, same = [], True
        for i in range(3):
            e = np.eye(3)[i]

            def central(step: float, e: NDArray[np.float64] = e) -> NDArray[np.float64]:
                nonlocal same
                a, b = task.evaluate(p + step * e, R), task.evaluate(p - step * e, R)
                same &= a.face == b.face == face
                return _wrap(a.rho - b.rho) / (2 * step)

            cols.append(_richardson(central, h))
        if same:
            break
    else:
        return None
    for i in range(3):

        def turn(step: float, i: int = i) -> NDArray[np.float64]:
            dR = Rotation.from_rotvec(step * np.eye(3)[i]).as_matrix()
            return _wrap(task.evaluate(p, dR @ R).rho - task.evaluate(p, dR.T @ R).rho) / (2 * step)

        cols.append(_richardson(turn, STEP_W))
    return np.column_stack(cols)


def _pose(
    surface: SurfaceModel, face: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A tip within 0.9 d_max of a random point of ``face`` along its interpolated
    normal, the probe tilted by up to 1 rad about a random axis, rolled at random."""
    b = rng.dirichlet([1.0, 1.0, 1.0])
    corners = surface.F[face]
    n = b @ surface.normals[corners]
    n /= np.linalg.norm(n)
    p = b @ surface.V[corners] + rng.uniform(-0.9, 0.9) * surface.d_max * n
    z = -n
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    axis = np.cross(z, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    tilt = Rotation.from_rotvec(rng.uniform(0.0, 1.0) * axis).as_matrix()
    roll = Rotation.from_rotvec([0.0, 0.0, rng.uniform(-2.5, 2.5)]).as_matrix()
    return p, tilt @ np.column_stack([x, np.cross(z, x), z]) @ roll


def _errors(
    surface: SurfaceModel,
    faces: NDArray[np.int64],
    n: int,
    seed: int,
    blocks: tuple[Block, ...] = BLOCKS,
) -> tuple[NDArray[np.float64], int]:
    """Per-block relative Frobenius errors at n poses over ``faces``, and how many poses
    were skipped (stencil across an edge at every step)."""
    rng = np.random.default_rng(seed)
    task = SurfaceTask(surface, roll_axis=np.array([1.0, 0.0, 0.0]))
    rows: list[list[float]] = []
    skipped = 0
    while len(rows) < n:
        p, R = _pose(surface, int(rng.choice(faces)), rng)
        Jfd = _fd(task, p, R)
        if Jfd is None:
            skipped += 1
            continue
        J = task.evaluate(p, R).J
        rows.append(
            [np.linalg.norm(J[r, c] - Jfd[r, c]) / np.linalg.norm(Jfd[r, c]) for r, c, _ in blocks]
        )
    return np.array(rows), skipped


def scan_patch(seed: int = 0, edge: float = 2.7e-3, radius: float = 0.045) -> Mesh:
    """A held-out coarse 'scan': a jittered lattice triangulated by Delaunay (irregular
    triangles), on a saddle with a bump (up to ~34 1/m), with 30 um of depth noise."""
    rng = np.random.default_rng(seed)
    rows = np.arange(-radius, radius + edge, edge * np.sqrt(3) / 2)
    lattice = np.vstack(
        [
            np.column_stack(
                [
                    np.arange(-radius, radius + edge, edge) + edge / 2 * (i % 2),
                    np.full(len(np.arange(-radius, radius + edge, edge)), y),
                ]
            )
            for i, y in enumerate(rows)
        ]
    )
    lattice += rng.uniform(-0.25, 0.25, lattice.shape) * edge
    lattice = lattice[np.hypot(*lattice.T) < radius - 0.6 * edge]
    t = np.linspace(0.0, 2 * np.pi, int(2 * np.pi * radius / edge), endpoint=False)
    XY = np.vstack([lattice, radius * np.column_stack([np.cos(t), np.sin(t)])])
    F = Delaunay(XY).simplices.astype(np.int64)
    e1, e2 = XY[F[:, 1]] - XY[F[:, 0]], XY[F[:, 2]] - XY[F[:, 0]]
    cw = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    F[cw] = F[cw][:, ::-1]
    x, y = XY.T
    bump = 0.004 * np.exp(-((x - 0.01) ** 2 + (y + 0.005) ** 2) / (2 * 0.011**2))
    z = 6.0 * x**2 - 4.0 * y**2 + bump + rng.normal(0.0, 3e-5, len(x))
    return np.column_stack([x, y, z]), F


def coarse_ellipsoid() -> Mesh:
    """A held-out closed coarse mesh: an icosphere (3 mm edges) scaled to semi-axes
    50 x 40 x 30 mm (curvature up to 56 1/m)."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    return np.asarray(s.vertices) * [0.05, 0.04, 0.03], np.asarray(s.faces, dtype=np.int64)


def _inner(surface: SurfaceModel, fraction: float) -> NDArray[np.int64]:
    """Faces whose centroid lies within ``fraction`` of the footprint's half extent."""
    c = surface.V[surface.F].mean(axis=1)[:, :2]
    half = 0.5 * np.ptp(surface.V[:, :2], axis=0)
    centre = surface.V[:, :2].min(axis=0) + half
    return np.flatnonzero(np.linalg.norm((c - centre) / half, axis=1) < fraction)


@pytest.mark.parametrize(
    "make",
    [
        pytest.param(lambda: SurfaceModel.from_file(phantom.DEFAULT_PATH), id="phantom"),
        pytest.param(lambda: SurfaceModel.from_arrays(*scan_patch()), id="scan-patch"),
        pytest.param(
            lambda: SurfaceModel.from_arrays(*coarse_ellipsoid(), parametrize=False),
            id="ellipsoid-closed",
        ),
        pytest.param(
            lambda: SurfaceModel.from_arrays(*sphere_cap(0.1, 0.7, 161)), id="sphere-fine"
        ),
        pytest.param(
            lambda: SurfaceModel.from_arrays(*cylinder_patch(0.08, 0.9, 0.08, 121)),
            id="cylinder-fine",
        ),
        pytest.param(
            lambda: SurfaceModel.from_arrays(*phantom.torso(phantom.spacing_for_faces(100_000))),
            id="phantom-fine",
        ),
    ],
)
def test_jacobian_is_the_derivative_of_the_task_coordinates(
    make: Callable[[], SurfaceModel],
) -> None:
    """Every block exact to 1e-6 (measured: below 2e-9) at 60 random poses, on the
    coarse bundled phantom (2.1 mm edges) and held-out coarse meshes (a noisy irregular
    scan patch, 2.7 mm; a closed ellipsoid, 3 mm) as on fine ones (1 mm): far inside the
    issue's 2% median / 5% p90 for the orientation rows. The curvature-based Jacobian
    before was 3.7% median / 10% p90 off in the orientation rows' translation columns on
    the phantom, 42% / 94% on the scan patch, 3.2% / 5.2% on the ellipsoid."""
    surface = make()
    closed = surface.S is None  # s rows are then tangent velocities, not derivatives
    blocks = BLOCKS[1:] if closed else BLOCKS
    faces = np.arange(len(surface.F)) if closed else _inner(surface, 0.8)
    err, skipped = _errors(surface, faces, 60, len(surface.F), blocks)
    worst = err.max(axis=0)
    assert np.all(worst < 1e-6), dict(zip([b[2] for b in blocks], worst.round(9), strict=True))
    assert skipped <= 0.1 * (len(err) + skipped), f"{skipped} poses skipped"


def test_jacobian_approximates_the_smooth_surface() -> None:
    """Against independent truth: on a sphere of radius R the task coordinates of the
    smooth surface (n = p / |p|, d = |p| - R) have the Jacobian the mesh's converges to.
    On 1 mm edges (h / R = 0.01), measured at these 40 poses: the distance row 0.40%
    median, 1.6% max (the interpolated normal is not the face's); the orientation rows'
    translation columns 0.06%, 0.27%."""
    R_s = 0.1
    surface = SurfaceModel.from_arrays(*sphere_cap(R_s, 0.7, 161), parametrize=False)
    task = SurfaceTask(surface)
    rng = np.random.default_rng(2)

    def smooth(p: NDArray[np.float64], R: NDArray[np.float64]) -> NDArray[np.float64]:
        n = p / np.linalg.norm(p)
        u = -R[:, 2]
        e = np.cross(u, n) / np.sqrt(2 * (1 + u @ n))
        return np.array([np.linalg.norm(p) - R_s, 2 * R[:, 0] @ e, 2 * R[:, 1] @ e])

    errors = []
    for face in rng.choice(_inner(surface, 0.6), 40, replace=False):
        p, R = _pose(surface, int(face), rng)

        def central(h: float, e: NDArray[np.float64]) -> NDArray[np.float64]:
            return (smooth(p + h * e, R) - smooth(p - h * e, R)) / (2 * h)  # noqa: B023

        Jv = np.column_stack([_richardson(lambda h, e=e: central(h, e), 1e-4) for e in np.eye(3)])
        J = task.evaluate(p, R).J
        errors.append(
            [
                np.linalg.norm(J[2, :3] - Jv[0]) / np.linalg.norm(Jv[0]),
                np.linalg.norm(J[3:5, :3] - Jv[1:]) / np.linalg.norm(Jv[1:]),
            ]
        )
    err = np.array(errors)
    assert np.all(np.median(err, axis=0) < 0.01) and np.all(err.max(axis=0) < 0.03), err.max(axis=0)


def test_printed_distance_row_flips_inside() -> None:
    """Seed eq. (10), c^T/|c|, is -n^T for d < 0; the true row is n^T on both sides."""
    V, F = sphere_cap(0.1, 0.5, 61)
    task = SurfaceTask(SurfaceModel.from_arrays(V, F))
    R = np.diag([1.0, -1.0, -1.0])
    for d in (-0.01, 0.01):
        p = np.array([0.0, 0.0, 0.1 + d])
        ev = task.evaluate(p, R)
        assert ev.rho[2] == pytest.approx(d, abs=1e-4)
        # n^T up to n . chi_dot: the interpolated normal is not the face's (1% here)
        assert np.allclose(ev.J[2, :3], [0.0, 0.0, 1.0], atol=0.02)
        c = p - np.array([0.0, 0.0, 0.1])
        printed = c / np.linalg.norm(c)
        assert printed[2] == pytest.approx(np.sign(d))


def test_orientation_coordinates() -> None:
    """eps = 0 iff z_T = -n, |eps| = 2 sin(theta / 2), roll = angle about the axis."""
    V, F = sphere_cap(0.1, 0.5, 61)
    task = SurfaceTask(SurfaceModel.from_arrays(V, F), roll_axis=np.array([1.0, 0.0, 0.0]))
    p = np.array([0.0, 0.0, 0.105])
    aligned = np.diag([1.0, -1.0, -1.0])  # x_T = world x, z_T = -z = -n
    ev = task.evaluate(p, aligned)
    assert np.allclose(ev.rho[3:], 0.0, atol=1e-9)
    for theta in (0.1, 0.5, 1.5):
        R = Rotation.from_rotvec([theta, 0.0, 0.0]).as_matrix() @ aligned
        assert np.linalg.norm(task.evaluate(p, R).rho[3:5]) == pytest.approx(
            2 * np.sin(theta / 2), abs=1e-6
        )
    R = Rotation.from_rotvec([0.0, 0.0, 0.4]).as_matrix() @ aligned
    assert abs(task.evaluate(p, R).rho[5]) == pytest.approx(0.4, abs=1e-6)
    assert np.linalg.matrix_rank(ev.J, tol=1e-6) == 6


def test_without_parametrization_s_rows_are_tangent_velocities() -> None:
    V, F = sphere_cap(0.1, 0.5, 41)
    task = SurfaceTask(SurfaceModel.from_arrays(V, F, parametrize=False))
    ev = task.evaluate([0.01, 0.0, 0.105], np.diag([1.0, -1.0, -1.0]))
    assert np.allclose(ev.rho[:2], 0.0)
    assert np.linalg.matrix_rank(ev.J, tol=1e-6) == 5


@pytest.mark.parametrize("bad", [([np.nan, 0, 0], np.eye(3)), ([0, 0], np.eye(3))])
def test_bad_pose(bad: tuple[list[float], NDArray[np.float64]]) -> None:
    V, F = sphere_cap(0.1, 0.5, 21)
    task = SurfaceTask(SurfaceModel.from_arrays(V, F))
    with pytest.raises(ValueError, match="pose"):
        task.evaluate(*bad)


def test_surface_pose_in_the_base_frame() -> None:
    V, F = sphere_cap(0.1, 0.5, 41)
    s = SurfaceModel.from_arrays(V, F)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    T[:3, 3] = [0.5, -0.1, 0.02]
    local, moved = SurfaceTask(s, np.array([1.0, 0, 0])), SurfaceTask(s, np.array([1.0, 0, 0]), T)
    p, R = (
        np.array([0.01, 0.02, 0.106]),
        Rotation.from_rotvec([0.1, -0.15, 0.05]).as_matrix() @ np.diag([1.0, -1.0, -1.0]),
    )
    a = local.evaluate(p, R)
    b = moved.evaluate(T[:3, :3] @ p + T[:3, 3], T[:3, :3] @ R)
    assert np.allclose(a.rho, b.rho, atol=1e-12)
    twist = np.random.default_rng(4).normal(size=6)
    twist_base = np.concatenate([T[:3, :3] @ twist[:3], T[:3, :3] @ twist[3:]])
    assert np.allclose(a.J @ twist, b.J @ twist_base, atol=1e-9)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])  # orthonormal, but not a rotation
    with pytest.raises(ValueError, match="rigid transform"):
        SurfaceTask(s, None, mirror)
