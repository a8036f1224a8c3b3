"""ARAP parametrization s of a disk-topology surface (seed Sec. II-B, II-C; Liu et al. 2008).

libigl does the work: an initial flip-free map (the projection onto the mean tangent
plane when that has no flipped triangle, else libigl's harmonic map onto a disk), then
local/global ARAP iterations (ELEMENTS energy, one pinned vertex: libigl 2.6.3's
precomputation fails with no constraint at all) until a round of iterations moves no
vertex by more than ARAP_TOLERANCE of the size. ARAP reproduces triangle shapes, so s
comes out in metres.
We then fix the gauge so that s is reproducible and readable: s = 0 at the vertex
nearest the surface's centre, s1 along the surface's longest extent, and (grad s1,
grad s2, n) right-handed.
"""

from __future__ import annotations

from typing import NamedTuple

import igl
import numpy as np
from numpy.typing import NDArray

ARAP_ITERATIONS_PER_CALL = 5
ARAP_MAX_ITERATIONS = 60
# stop once a round of iterations moves no vertex by more than this fraction of the size
ARAP_TOLERANCE = 2e-4


class Distortion(NamedTuple):
    """Per-face singular values of ds on the tangent plane, area-weighted summaries."""

    sigma_p01: float  # 1st percentile of the smaller singular value
    sigma_p99: float  # 99th percentile of the larger singular value
    mean_abs_log: float  # area-weighted mean of (|log s_min| + |log s_max|) / 2
    flipped_faces: int  # faces whose image is mirrored (must be 0)


def arap(
    V: NDArray[np.float64], F: NDArray[np.int64], N: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Parametrization S (N, 2) in metres; ``N`` are the unit vertex normals."""
    P = _plane_coordinates(V, N)
    bnd = igl.boundary_loop(F)
    if np.all(_signed_area2(P, F) > 0):
        # the projection onto the mean tangent plane is already a flip-free map close
        # to the ARAP optimum (every height-field-like patch): start there and save
        # the harmonic solve, the most expensive step on large meshes
        S0 = P
    else:
        circle = igl.map_vertices_to_circle(np.asfortranarray(V), bnd.astype(np.int32))
        S0 = igl.harmonic(V, F, bnd, np.ascontiguousarray(circle), 1)
        # start at the right scale, so ARAP's first local step sees sensible rotations
        S0 *= np.sqrt(igl.doublearea(V, F).sum() / np.abs(_signed_area2(S0, F)).sum())
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_ELEMENTS
    data.max_iter = ARAP_ITERATIONS_PER_CALL
    pin = np.array([int(bnd[0])], dtype=np.int32)
    igl.arap_precomputation(V, F, 2, pin, data)
    size = float(np.ptp(S0, axis=0).max())
    S = S0
    for _ in range(ARAP_MAX_ITERATIONS // ARAP_ITERATIONS_PER_CALL):
        S_next = igl.arap_solve(S0[pin], data, S)
        moved = float(np.abs(S_next - S).max())
        S = S_next
        if moved < ARAP_TOLERANCE * size:
            break
    return _gauge(F, P, np.ascontiguousarray(S))


def _signed_area2(S: NDArray[np.float64], F: NDArray[np.int64]) -> NDArray[np.float64]:
    a, b, c = S[F[:, 0]], S[F[:, 1]], S[F[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _plane_coordinates(V: NDArray[np.float64], N: NDArray[np.float64]) -> NDArray[np.float64]:
    """Coordinates in the mean tangent plane: e1 along the longest extent, (e1, e2, n)
    right-handed, origin at the centroid; e1 points along the world axis it follows most."""
    n_mean = N.mean(axis=0)
    n_mean /= np.linalg.norm(n_mean)
    X = V - V.mean(axis=0)
    X_t = X - np.outer(X @ n_mean, n_mean)
    _, _, vt = np.linalg.svd(X_t, full_matrices=False)
    e1 = vt[0]
    if e1[np.argmax(np.abs(e1))] < 0:
        e1 = -e1
    e2 = np.cross(n_mean, e1)
    return np.column_stack([X @ e1, X @ e2])


def _gauge(
    F: NDArray[np.int64], P: NDArray[np.float64], S: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rotate and shift S onto the plane coordinates P: s = 0 at the vertex nearest the
    centre, s1 along the longest extent, (grad s1, grad s2, n) right-handed."""
    if _signed_area2(S, F).sum() < 0:
        S = S * np.array([1.0, -1.0])
    Sc = S - S.mean(axis=0)
    u, _, wt = np.linalg.svd(Sc.T @ P)  # rotation (no reflection) taking s onto P
    if np.linalg.det(u @ wt) < 0:
        u[:, -1] *= -1
    S_rot = Sc @ (u @ wt)
    centre = int(np.argmin(np.linalg.norm(P, axis=1)))
    return np.ascontiguousarray(S_rot - S_rot[centre])


def distortion(V: NDArray[np.float64], F: NDArray[np.int64], S: NDArray[np.float64]) -> Distortion:
    """Singular values of the map surface -> s on every face (1 is an isometry)."""
    e1 = V[F[:, 1]] - V[F[:, 0]]
    e2 = V[F[:, 2]] - V[F[:, 0]]
    # orthonormal frame of each face
    b1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    nrm = np.cross(e1, e2)
    b2 = np.cross(nrm / np.linalg.norm(nrm, axis=1, keepdims=True), b1)
    X = np.stack(
        [
            np.stack([np.sum(e1 * b1, 1), np.sum(e1 * b2, 1)], 1),
            np.stack([np.sum(e2 * b1, 1), np.sum(e2 * b2, 1)], 1),
        ],
        1,
    )  # (M, 2, 2) rows
    U = np.stack([S[F[:, 1]] - S[F[:, 0]], S[F[:, 2]] - S[F[:, 0]]], 1)  # (M, 2, 2) rows
    J = np.linalg.solve(X, U)  # X J = U: rows are edge vectors
    sig = np.linalg.svd(J, compute_uv=False)
    area = 0.5 * np.linalg.norm(nrm, axis=1)
    log = np.abs(np.log(sig)).mean(axis=1)
    return Distortion(
        sigma_p01=float(np.percentile(sig[:, 1], 1)),
        sigma_p99=float(np.percentile(sig[:, 0], 99)),
        mean_abs_log=float(np.sum(log * area) / area.sum()),
        flipped_faces=int(np.sum(np.linalg.det(J) <= 0)),
    )
