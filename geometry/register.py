"""Touch registration: the pose of a surface mesh in the robot's base frame from points
touched on it (``meshimp register``).

Point-to-surface ICP from an initial guess: the closest points are found again at every
evaluation (libigl's AABB query), the pose is solved by ``scipy.optimize.least_squares``
with a robust loss (soft L1), so a touch that missed the surface does not pull the fit.
The conditioning of the fit tells which motions the points do not pin down (a sphere's
rotations about its centre, a cylinder's slide along and turn about its axis).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import igl
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from meshimp.geometry import table
from meshimp.geometry.errors import MeshError, shown

Float = NDArray[np.float64]
Int = NDArray[np.int64]

# residual scale of the robust loss, m: touches farther than this count less and less
LOSS_SCALE = 1e-3
# a direction is unconstrained when the fit's standard deviation along it exceeds this:
# a translation in m, a rotation as the motion it makes at the points' RMS radius
FREE_MOTION = 5e-3
# floor of the touch noise used for that standard deviation (exact points fit exactly), m
NOISE_FLOOR = 1e-4
# an eigenvalue of J^T J below this fraction of the largest is rounding, no constraint at
# all (identical or collinear touches): its direction's std is infinite
RANK_TOL = 1e-12
# mm: the largest RMS residual of the touches (inliers) to the fitted surface that
# ``check`` accepts by default. A good touch registration on a body leaves about 2 mm:
# the body differs from its scan (the emulator's model: 1.5 mm shape error, 0.25 mm scan
# noise; hw_sim/realism.py) and the tip presses the skin in by a few mm, differently at
# each touch (tests/test_register.py: 1-2 mm with 0-4 mm); 5 mm leaves room for a
# worse day, and refuses touches in the air or a fit in a wrong local minimum
MAX_RESIDUAL_MM = 5.0
# a touch whose residual exceeds max(this, 4 x the robust residual scale) is an outlier, m
OUTLIER_MIN = 2e-3
MIN_POINTS = 6
# touches are placed by hand, one by one: a thousand is more than any session takes (a
# point cloud or a log is the wrong file), and the fit's cost grows with them
MAX_POINTS = 1000
MAX_POINTS_BYTES = 1 << 20
# m: the guess puts the median touch at most this far outside the mesh's bounding box
# (the fit starts from it and takes small steps: STEP_SCALE)
MAX_GUESS_OFF = 0.2
# the other starts of the fit: the guess moved by this along each direction (rotations
# as the motion at the points' RMS radius), m
START_STEP = 0.01
# another start's result replaces the guess's only below this fraction of its cost
BETTER = 0.8
# the solver's first trust region, m: small steps, so that the closest points it
# linearizes about stay meaningful (a step of the order of the surface runs off it)
STEP_SCALE = 5e-3


class RegistrationError(MeshError):
    """The points or the initial guess are unusable, or the fit failed (named)."""


class FreeDirection(NamedTuple):
    """A motion of the surface the points do not pin down, in the base frame."""

    kind: str  # "translation" or "rotation"
    axis: tuple[float, float, float]  # unit direction (translation) or axis (rotation)
    point: tuple[float, float, float] | None  # a point on the rotation axis, m
    std_mm: float  # the fit's standard deviation along it (rotation: at the points' spread);
    # inf: no touch constrains it at all

    def describe(self) -> str:
        a = ", ".join(f"{x:.3f}" for x in self.axis)
        if self.kind == "translation":
            return f"translation along [{a}]"
        p = ", ".join(f"{x:.4f}" for x in self.point or (0.0, 0.0, 0.0))
        return f"rotation about [{a}] through [{p}] m"

    def how_free(self) -> str:
        return "not constrained at all" if math.isinf(self.std_mm) else f"std {self.std_mm:.1f} mm"


class Registration(NamedTuple):
    T_base_surface: Float  # (4, 4) maps surface-frame points to the base frame
    rms_mm: float  # RMS residual of the inliers
    residuals_mm: Float  # (K,) signed distance of each touch from the fitted surface
    outliers: Int  # ids of the touches treated as outliers
    unconstrained: tuple[FreeDirection, ...]
    std_mm: float  # largest standard deviation over all directions (rotation: at the
    # spread); inf when a direction is not constrained at all
    iterations: int

    def as_dict(self) -> dict[str, Any]:
        T = self.T_base_surface
        return {
            "T_base_surface": T.tolist(),
            "position": T[:3, 3].tolist(),
            "rpy": Rotation.from_matrix(T[:3, :3]).as_euler("xyz").tolist(),
            "rms_mm": self.rms_mm,
            "residuals_mm": self.residuals_mm.tolist(),
            "outliers": self.outliers.tolist(),
            "unconstrained": [
                f._asdict() | {"std_mm": _finite(f.std_mm), "text": f.describe()}
                for f in self.unconstrained
            ],
            "std_mm": _finite(self.std_mm),
            "iterations": self.iterations,
        }


def _finite(v: float) -> float | None:
    """JSON has no infinity: an unbounded std is null."""
    return v if math.isfinite(v) else None


def pose_matrix(position: object, rpy: object) -> Float:
    """4x4 from a position (m) and xyz Euler angles (rad), as ``meshimp.build`` applies them."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", np.asarray(rpy, dtype=np.float64)).as_matrix()
    T[:3, 3] = np.asarray(position, dtype=np.float64)
    return T


def register(
    V: Float,
    F: Int,
    points_base: Float,
    T_init: Float,
    loss_scale: float = LOSS_SCALE,
) -> Registration:
    """Fit T_base_surface so that the touched points lie on the surface.

    Args:
        V: (N, 3) surface vertices in the surface frame, m. F: (M, 3).
        points_base: (K, 3) touched tip positions in the base frame, m.
        T_init: (4, 4) initial guess of T_base_surface.
        loss_scale: residual scale of the soft-L1 loss, m.

    Raises:
        RegistrationError: fewer than MIN_POINTS points, or non-finite input.
    """
    P = np.asarray(points_base, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise RegistrationError(f"points must have shape (K, 3), got {P.shape}")
    if len(P) < MIN_POINTS:
        raise RegistrationError(_too_few(len(P)))
    if not np.isfinite(P).all() or not np.isfinite(T_init).all():
        raise RegistrationError("points and initial pose must be finite")
    G0 = np.linalg.inv(T_init)
    Q0 = P @ G0[:3, :3].T + G0[:3, 3]  # the touches where the guess puts them on the mesh
    lo, hi = V.min(axis=0), V.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):  # (a guess of 1e308 m: inf, refused)
        off = np.linalg.norm(np.maximum(0.0, np.maximum(lo - Q0, Q0 - hi)), axis=1)
    if not np.isfinite(Q0).all() or not float(np.median(off)) <= MAX_GUESS_OFF:
        raise RegistrationError(
            f"the initial guess (--init) puts the touches {float(np.median(off)):.4g} m "
            f"(median) outside the surface's bounding box, more than {MAX_GUESS_OFF} m: "
            "the touches are in m in the base frame, --init in m and degrees"
        )
    tree = igl.AABB()
    tree.init(V, F)
    FN = igl.per_face_normals(V, F, np.array([0.0, 0.0, 1.0]))
    # G = T^-1 maps base -> surface; perturbations rotate about the points' centroid
    c = Q0.mean(axis=0)
    L = max(float(np.sqrt(np.mean(np.sum((Q0 - c) ** 2, axis=1)))), 1e-3)

    def moved(x: Float) -> Float:
        R = Rotation.from_rotvec(x[:3] / L).as_matrix()
        return np.asarray((Q0 - c) @ R.T + c + x[3:])

    def closest(Q: Float) -> tuple[Float, Float, Int]:
        _, face, cp = tree.squared_distance(V, F, Q)
        return np.asarray(cp), np.asarray(face, dtype=np.int64), np.asarray(FN[face])

    def signed(Q: Float) -> tuple[Float, Float]:
        cp, face, n = closest(Q)
        diff = Q - cp
        d = np.linalg.norm(diff, axis=1)
        sign = np.where(np.einsum("ij,ij->i", diff, n) < 0, -1.0, 1.0)
        grad = np.where(d[:, None] > 1e-9, diff / np.maximum(d, 1e-300)[:, None] * sign[:, None], n)
        return d * sign, grad

    active = np.ones(len(P))  # 0 for the touches rejected as outliers

    def fun(x: Float) -> Float:
        return signed(moved(x))[0] * active

    def jac(x: Float) -> Float:
        Q = moved(x)
        _, g = signed(Q)
        # d q / d omega = -[q - c]x / L (small rotation about c), d q / d v = I
        return np.column_stack([np.cross(Q - c, g) / L, g]) * active[:, None]

    total = 0

    def descend(x0: Float) -> tuple[Float, float]:
        # the loss scale shrinks from the initial error down to ``loss_scale``: far from
        # the pose every touch counts (none is an outlier yet), near it the robust loss
        # decides
        nonlocal total
        sol = least_squares(fun, x0, jac=jac, loss="linear", x_scale=STEP_SCALE)
        total += int(sol.nfev)
        x = sol.x
        start = max(loss_scale, float(np.sqrt(np.mean(sol.fun**2))))
        for f_scale in np.geomspace(start, loss_scale, int(np.log2(start / loss_scale)) + 2):
            sol = least_squares(
                fun, x, jac=jac, loss="soft_l1", f_scale=f_scale, x_scale=STEP_SCALE
            )
            total += int(sol.nfev)
            x = sol.x
        z = (sol.fun / loss_scale) ** 2
        return x, float(np.sum(2.0 * (np.sqrt(1.0 + z) - 1.0)))  # the soft-L1 cost

    # point-to-surface ICP has local minima (a touch set slid along a torso's front):
    # start also from the guess moved by START_STEP along each of the six directions,
    # and take another start's end only if it is clearly better (a free slide ends
    # anywhere along its line, at costs that differ by noise)
    starts = [np.zeros(6)] + [sign * START_STEP * e for e in np.eye(6) for sign in (1.0, -1.0)]
    x, best = descend(starts[0])
    for x0 in starts[1:]:
        xs, cost = descend(x0)
        if cost < BETTER * best:
            x, best = xs, cost
    # the soft-L1 loss still lets a far outlier pull with the force of one loss scale:
    # reject what it marked and refit on the rest (until the set of outliers settles)
    for _ in range(3):
        r = signed(moved(x))[0]
        outliers = _outliers(r * (active > 0), active > 0)
        if np.array_equal(active == 0, np.isin(np.arange(len(r)), outliers)):
            break
        active[:] = 1.0
        active[outliers] = 0.0
        sol = least_squares(fun, x, jac=jac, loss="soft_l1", f_scale=loss_scale, x_scale=STEP_SCALE)
        total += int(sol.nfev)
        x = sol.x
    active[:] = 1.0
    Q = moved(x)
    r, g = signed(Q)
    J = np.column_stack([np.cross(Q - c, g) / L, g])
    R = Rotation.from_rotvec(x[:3] / L).as_matrix()
    G = np.eye(4)
    G[:3, :3] = R @ G0[:3, :3]
    G[:3, 3] = R @ (G0[:3, 3] - c) + c + x[3:]
    T = np.asarray(np.linalg.inv(G), dtype=np.float64)

    outliers = _outliers(r, np.ones(len(r), dtype=bool))
    inl = np.setdiff1d(np.arange(len(r)), outliers)
    scale = _robust_scale(r[inl])
    rms = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.size else float("nan")
    sigma = max(NOISE_FLOOR, scale, rms if np.isfinite(rms) else 0.0)
    w, U = np.linalg.eigh(J[inl].T @ J[inl])
    some = w > RANK_TOL * max(float(w.max(initial=0.0)), 1e-300)
    std = np.full(6, np.inf)
    std[some] = sigma / np.sqrt(w[some])
    free = _free_directions(U[:, std > FREE_MOTION], std[std > FREE_MOTION], c, L, T)
    return Registration(T, rms * 1e3, r * 1e3, outliers, free, float(std.max()) * 1e3, total)


def check(
    reg: Registration,
    lines: Sequence[int],
    max_residual_mm: float = MAX_RESIDUAL_MM,
    allow_unconstrained: bool = False,
) -> None:
    """Refuse a registration that is not a pose to scan with: the touches (inliers) off
    the fitted surface by an RMS above ``max_residual_mm``, or directions the touches do
    not pin down (unless ``allow_unconstrained``). ``lines``: each touch's line in its
    file, for the message.

    Raises:
        RegistrationError: one line naming the RMS, the worst touch and the limit, or
            the free directions.
    """
    r = reg.residuals_mm
    inl = np.setdiff1d(np.arange(len(r)), reg.outliers)
    if not reg.rms_mm <= max_residual_mm:  # (nan: refused)
        w = int(inl[np.argmax(np.abs(r[inl]))]) if inl.size else int(np.argmax(np.abs(r)))
        raise RegistrationError(
            f"the touches do not fit the surface: RMS residual {reg.rms_mm:.1f} mm over "
            f"{inl.size} of {len(r)} touches, the worst touch {w} (line {lines[w]}) "
            f"{r[w]:+.1f} mm, more than --max-residual {max_residual_mm:g} mm: check --init, "
            "the mesh (--units) and that each touch was on the skin"
        )
    if reg.unconstrained and not allow_unconstrained:
        free = "; ".join(f"{f.describe()} ({f.how_free()})" for f in reg.unconstrained)
        raise RegistrationError(
            f"the touches do not pin the pose down (a std above {FREE_MOTION * 1e3:g} mm): "
            f"{free}: touch more points, where the surface turns the other ways too, or "
            "accept it with --allow-unconstrained"
        )


def _robust_scale(r: Float) -> float:
    """Standard deviation from the median absolute deviation (Gaussian-consistent)."""
    return 1.4826 * float(np.median(np.abs(r - np.median(r)))) if r.size else 0.0


def _outliers(r: Float, among: NDArray[np.bool_]) -> Int:
    """Touches whose residual exceeds max(OUTLIER_MIN, 4 x the robust scale of ``among``)."""
    scale = _robust_scale(r[among])
    return np.flatnonzero(np.abs(r) > max(OUTLIER_MIN, 4.0 * scale))


def _free_directions(
    null: Float, std: Float, c: Float, L: float, T: Float
) -> tuple[FreeDirection, ...]:
    """The poorly determined eigen-directions ``null`` (6, k) of J^T J (rotation about c
    scaled by L, translation), split into pure translations and rotations (screw axes),
    in the base frame."""
    if null.shape[1] == 0:
        return ()
    out: list[FreeDirection] = []
    Rb, tb = T[:3, :3], T[:3, 3]
    # the motions are of the points in the surface frame; the surface moves oppositely in
    # the base frame, along the same lines
    omega = null[:3]  # rows: omega * L
    _, s, vt = np.linalg.svd(omega)
    rank = int(np.sum(s > 1e-6))
    trans_basis = vt[rank:].T  # combinations with no rotation
    rot_basis = vt[:rank].T
    sens = float(std.min()) * 1e3
    for k in range(trans_basis.shape[1]):
        v = null[3:] @ trans_basis[:, k]
        v = v / np.linalg.norm(v)
        out.append(FreeDirection("translation", _t3(Rb @ v), None, sens))
    for k in range(rot_basis.shape[1]):
        z = null @ rot_basis[:, k]
        om = z[:3] / L
        v = z[3:]
        n2 = float(om @ om)
        axis = om / np.sqrt(n2)
        a = c + np.cross(om, v) / n2  # a point on the screw axis (surface frame)
        out.append(FreeDirection("rotation", _t3(Rb @ axis), _t3(Rb @ a + tb), sens))
    return tuple(out)


def _t3(v: Float) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _too_few(k: int) -> str:
    return f"{k} points; a pose needs at least {MIN_POINTS} touches spread over the surface"


def read_points(path: str | Path) -> tuple[Float, list[int]]:
    """Touched points from a CSV with the header x,y,z (m, base frame), as
    ``geometry.table`` reads tables, and the line of each.

    Raises:
        RegistrationError: an unreadable file, no header, fewer than MIN_POINTS or more
            than MAX_POINTS rows, or a line that is not three finite numbers (named with
            its line number).
    """
    try:
        rows = list(table.rows(path, ("x", "y", "z"), "points", MAX_POINTS, MAX_POINTS_BYTES))
    except ValueError as exc:
        raise RegistrationError(str(exc)) from None
    if len(rows) < MIN_POINTS:
        raise RegistrationError(f"{shown(Path(path))}: {_too_few(len(rows))}")
    return np.array([xyz for _, xyz in rows], dtype=np.float64).reshape(-1, 3), [
        line for line, _ in rows
    ]
