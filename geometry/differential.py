"""Per-vertex differential quantities (seed Sec. II-C): normals, shape operator, gradients."""

from __future__ import annotations

import igl
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

# libigl's neighbourhood size for the quadric fit, in average edge lengths
CURVATURE_RADIUS = 5


def vertex_normals(V: NDArray[np.float64], F: NDArray[np.int64]) -> NDArray[np.float64]:
    """Unit, angle-weighted vertex normals (N, 3), on the side the winding defines."""
    N = igl.per_vertex_normals(
        V, F, igl.PerVertexNormalsWeightingType.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE
    )
    return np.ascontiguousarray(N / np.linalg.norm(N, axis=1, keepdims=True))


def shape_operator(
    V: NDArray[np.float64], F: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Per-vertex shape operator W = k1 d1 d1^T + k2 d2 d2^T by quadric fitting.

    Uses libigl's ``principal_curvature`` (Panozzo et al. 2010, the seed's ref. 27).
    Sign: dn(X) = W X for the normal the winding defines, so a sphere with outward
    normals has +1/R (``../shared/design.md``); libigl uses the same sign (tested).
    Vertices the estimator marks bad get the mean tensor of their good neighbours,
    spreading inward until every vertex has one.

    Returns:
        W (N, 6) as xx, xy, xz, yy, yz, zz, and the ids the estimator marked bad.
    """
    d1, d2, k1, k2, bad_list = igl.principal_curvature(V, F, CURVATURE_RADIUS, True)
    W = (
        k1[:, None, None] * d1[:, :, None] * d1[:, None, :]
        + k2[:, None, None] * d2[:, :, None] * d2[:, None, :]
    )
    W6 = np.ascontiguousarray(W[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
    bad = np.asarray(bad_list, dtype=np.int64)
    good = np.isfinite(W6).all(axis=1)
    good[bad] = False
    return fill_from_neighbours(W6, good, F), np.flatnonzero(~good)


def fill_from_neighbours(
    values: NDArray[np.float64], good: NDArray[np.bool_], F: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Replace rows where ``good`` is False by the mean over good 1-ring neighbours.

    Rows filled in one sweep count as good for the next, so isolated clusters of bad
    vertices are filled from their rim inward.

    Raises:
        ValueError: no good vertex in a connected piece.
    """
    out = values.copy()
    if good.all():
        return out
    n = len(values)
    i = F[:, [0, 1, 1, 2, 2, 0]].ravel()
    j = F[:, [1, 0, 2, 1, 0, 2]].ravel()
    A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    A.data[:] = 1.0
    ok = good.copy()
    while not ok.all():
        weight = A @ ok.astype(np.float64)
        fill = ~ok & (weight > 0)
        if not fill.any():
            raise ValueError("vertices without any well-estimated neighbour")
        summed = A @ np.where(ok[:, None], out, 0.0)
        out[fill] = summed[fill] / weight[fill, None]
        ok |= fill
    return out


def face_gradients(
    V: NDArray[np.float64], F: NDArray[np.int64], S: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Per-face gradients (M, k, 3) of the piecewise-linear functions S (N, k)."""
    G = igl.grad(V, F)  # (3M, N), rows grouped x-block, y-block, z-block
    g = np.asarray(G @ S)  # (3M, k)
    m = len(F)
    return np.ascontiguousarray(np.stack([g[:m], g[m : 2 * m], g[2 * m :]], axis=-1))


def average_to_vertices(
    V: NDArray[np.float64], F: NDArray[np.int64], per_face: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Area-weighted average of per-face values (M, ...) over each vertex's faces."""
    area = igl.doublearea(V, F)
    flat = per_face.reshape(len(F), -1) * area[:, None]
    n = len(V)
    rows = F.ravel()
    cols = np.repeat(np.arange(len(F)), 3)
    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, len(F)))
    total = A @ flat
    weight = A @ area
    return np.ascontiguousarray((total / weight[:, None]).reshape((n,) + per_face.shape[1:]))
