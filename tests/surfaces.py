"""Analytic surfaces meshed as grids: independent truth for the geometry tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

Patch = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


def grid_mesh(
    fn: Patch, u: NDArray[np.float64], v: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Mesh fn(u, v) -> (..., 3) over a grid; diagonals alternate to avoid a bias."""
    U, W = np.meshgrid(u, v, indexing="ij")
    V = fn(U, W).reshape(-1, 3)
    nu, nv = len(u), len(v)
    idx = np.arange(nu * nv).reshape(nu, nv)
    F = []
    for i in range(nu - 1):
        for j in range(nv - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            if (i + j) % 2:
                F += [[a, b, c], [a, c, d]]
            else:
                F += [[a, b, d], [b, c, d]]
    return V, np.array(F, dtype=np.int64)


def sphere_cap(
    R: float, half_angle: float, n: int
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Cap around +z, outward normals; grid in (polar-ish) tangent-plane coordinates."""
    t = np.linspace(-1.0, 1.0, n) * np.tan(half_angle)

    def fn(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        p = np.stack([a, b, np.ones_like(a)], axis=-1)
        return R * p / np.linalg.norm(p, axis=-1, keepdims=True)

    return grid_mesh(fn, t, t)


def cylinder_patch(
    R: float, half_angle: float, half_length: float, n: int
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Cylinder about the y axis, outward normals, centred on +z."""
    th = np.linspace(-half_angle, half_angle, n)
    y = np.linspace(-half_length, half_length, n)

    def fn(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([R * np.sin(a), b, R * np.cos(a)], axis=-1)

    return grid_mesh(fn, th, y)


def saddle(a: float, half: float, n: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """z = (x^2 - y^2) / (2a), normals towards +z."""
    t = np.linspace(-half, half, n)

    def fn(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([x, y, (x**2 - y**2) / (2 * a)], axis=-1)

    return grid_mesh(fn, t, t)
