"""SurfaceModel: a preprocessed patient surface answering closest-point queries.

Build once (``from_file`` / ``from_arrays``; seed Sec. II-C), then ``query`` the tool
position as often as the control loop runs. Everything the query returns is computed
in one compiled call (``geometry.query``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import igl
import numpy as np
from numpy.typing import NDArray

from meshimp.geometry import bvh, cache, differential, parametrize, validate
from meshimp.geometry.errors import shown
from meshimp.geometry.io import MAX_FACES, checked_path, parse_mesh, read_bytes, to_metres
from meshimp.geometry.query import (
    OUT_BARY,
    OUT_DIR1,
    OUT_DIR2,
    OUT_DISTANCE,
    OUT_GRAD_S,
    OUT_K1,
    OUT_K2,
    OUT_NORMAL,
    OUT_POINT,
    OUT_S,
    OUT_WIDTH,
    V_GRAD1,
    V_GRAD2,
    V_NORMAL,
    V_S,
    V_SHAPE,
    VDATA_WIDTH,
    SurfaceTables,
    project_into,
    query_into,
)

log = logging.getLogger("meshimp.geometry")

# recommended d_max as a fraction of r_min: the parallel surfaces fold at r_min
# (seed Sec. II, Fig. 2a); the margin keeps the closest-point map well conditioned
# where the controller still acts (1 + d kappa >= 1 - D_MAX_RATIO).
D_MAX_RATIO = 0.8
# the recommended d_max at most the largest a config may set (meshimp/schema.py,
# surface.d_max): a flat patch has r_min = inf, and an infinite d_max took away the
# distance spring's saturation, k_d (d_max + |d_d|) (docs/derivations.md, "Beyond d_max")
D_MAX_LIMIT = 0.5
REACH_NOTE = "another sheet of the surface within"


def recommended_d_max(r_min: float, reach: float = float("inf")) -> float:
    """The default distance bound for a surface whose radii of curvature are >= r_min
    and whose other sheets are at least ``reach`` away along its normals."""
    return min(D_MAX_RATIO * min(r_min, reach), D_MAX_LIMIT)


class SurfacePoint:
    """Result of one query. Arrays are read-only views into one buffer.

    Attributes:
        point: (3,) closest point chi on the mesh, metres.
        face: id of the face holding ``point``.
        bary: (3,) barycentric coordinates of ``point`` in ``face``.
        normal: (3,) unit interpolated normal at ``point``.
        distance: signed distance, eq. (6); positive on the normal's side.
        k1, k2: principal curvatures, k1 >= k2, 1/m (sphere, outward normal: +1/R).
        dir1, dir2: (3,) orthonormal tangent principal directions.
        s: (2,) parametrization coordinates in metres, or None without one.
        grad_s: (2, 3) tangent gradients of s1, s2 (rows), or None.
    """

    __slots__ = ("_buf", "face", "_has_s")

    def __init__(self, buf: NDArray[np.float64], face: int, has_s: bool) -> None:
        buf.flags.writeable = False
        self._buf = buf
        self.face = face
        self._has_s = has_s

    @property
    def point(self) -> NDArray[np.float64]:
        return self._buf[OUT_POINT]

    @property
    def bary(self) -> NDArray[np.float64]:
        return self._buf[OUT_BARY]

    @property
    def normal(self) -> NDArray[np.float64]:
        return self._buf[OUT_NORMAL]

    @property
    def distance(self) -> float:
        return float(self._buf[OUT_DISTANCE])

    @property
    def k1(self) -> float:
        return float(self._buf[OUT_K1])

    @property
    def k2(self) -> float:
        return float(self._buf[OUT_K2])

    @property
    def dir1(self) -> NDArray[np.float64]:
        return self._buf[OUT_DIR1]

    @property
    def dir2(self) -> NDArray[np.float64]:
        return self._buf[OUT_DIR2]

    @property
    def s(self) -> NDArray[np.float64] | None:
        return self._buf[OUT_S] if self._has_s else None

    @property
    def grad_s(self) -> NDArray[np.float64] | None:
        return self._buf[OUT_GRAD_S].reshape(2, 3) if self._has_s else None

    def __repr__(self) -> str:
        return (
            f"SurfacePoint(face={self.face}, distance={self.distance:.6g}, "
            f"point={self.point.tolist()}, k1={self.k1:.4g}, k2={self.k2:.4g})"
        )


class SurfaceModel:
    """A validated, preprocessed triangle mesh in metres.

    Attributes:
        name: where it came from (its path as ``errors.shown`` prints it, or "arrays").
        V: (N, 3) vertices; F: (M, 3) faces (after safe repairs, see ``notes``).
        normals: (N, 3) unit vertex normals.
        shape: (N, 6) per-vertex shape operators (xx, xy, xz, yy, yz, zz).
        S: (N, 2) parametrization in metres, or None.
        grad_S: (N, 2, 3) vertex-averaged gradients of s1, s2, or None.
        kappa_max: largest |principal curvature| over vertices, 1/m, after the outliers'
            tensors are clipped (robust: a high percentile, ``differential.robust_curvature``).
        curvature_outliers: ids of the clipped vertices; outlier_kappa: their raw |k|.
        r_min: 1 / kappa_max, m.
        reach: how far along the normals the closest point stays on the vertex's own
            sheet where another sheet (a fold, a limb) comes closer than 0.8 r_min, m;
            inf elsewhere (``differential.reach``).
        d_max: the distance bound the controller enforces, m (< r_min and < reach).
        distortion: ARAP distortion summary, or None.
        tree: the closest-point tree (``geometry.bvh.Tree``), faces in its leaf order.
        leaf_order: (M,) the face id of each leaf-order face.
        tables: the faces, their neighbours and the per-vertex data in leaf order
            (``geometry.query.SurfaceTables``).
        notes: repairs applied while loading.
        timings: seconds per preprocessing stage; ``cached`` is 1.0 on a cache hit.
    """

    def __init__(
        self,
        name: str,
        arrays: dict[str, NDArray[np.generic]],
        notes: Sequence[str],
        d_max: float | None,
        timings: dict[str, float],
    ) -> None:
        self.name = name
        self.V = np.asarray(arrays["V"], dtype=np.float64)
        self.F = np.asarray(arrays["F"], dtype=np.int64)
        self.normals = np.asarray(arrays["normals"], dtype=np.float64)
        self.shape = np.asarray(arrays["shape"], dtype=np.float64)
        has_s = "S" in arrays
        self.S = np.asarray(arrays["S"], dtype=np.float64) if has_s else None
        self.grad_S = np.asarray(arrays["grad_S"], dtype=np.float64) if has_s else None
        self.distortion = None
        if has_s:
            p01, p99, mean_log, flipped = (float(x) for x in arrays["distortion"])
            self.distortion = parametrize.Distortion(p01, p99, mean_log, int(flipped))
        self.bad_curvature_vertices = np.asarray(arrays["bad"], dtype=np.int64)
        # vertices whose |k| exceeded the robust cap (differential.robust_curvature)
        self.curvature_outliers = np.asarray(arrays["outliers"], dtype=np.int64)
        self.outlier_kappa = np.asarray(arrays["outlier_kappa"], dtype=np.float64)
        self.notes = tuple(notes)
        self.timings = timings
        self.tree = bvh.Tree(*(np.ascontiguousarray(arrays[f]) for f in bvh.Tree._fields))
        self.leaf_order = np.asarray(arrays["order"], dtype=np.int64)
        order = self.leaf_order
        self._rank = np.empty_like(order)
        self._rank[order] = np.arange(len(order))
        TT = np.asarray(arrays["adjacency"], dtype=np.int64)  # face -> neighbour per edge
        self.tables = SurfaceTables(
            face_vertices=np.ascontiguousarray(self.F[order]),
            adjacency=np.ascontiguousarray(np.where(TT < 0, -1, self._rank[TT])[order]),
            vdata=_vertex_table(self.normals, self.shape, self.S, self.grad_S),
        )
        # the kernels' arguments (geometry.bvh.Fields)
        self._tree, self._tables = tuple(self.tree), tuple(self.tables)
        # built on first at_s(): the tree's kernel argument and its leaf order
        self._param_tree: tuple[bvh.Fields, NDArray[np.int64]] | None = None

        k = np.linalg.eigvalsh(_shape_matrices(self.shape))
        self.kappa_max = float(np.abs(k).max())
        self.r_min = 1.0 / self.kappa_max if self.kappa_max > 0 else float("inf")
        self.reach = float(arrays["reach"][0])
        if d_max is None:
            self.d_max = recommended_d_max(self.r_min, self.reach)
        elif not 0.0 < d_max < self.r_min:
            raise ValueError(
                f"{name}: d_max={d_max} m must be in (0, r_min={self.r_min:.6g} m); "
                f"beyond r_min the parallel surfaces fold (kappa_max={self.kappa_max:.4g} 1/m)"
            )
        elif not d_max < self.reach:
            sheet = next(n for n in self.notes if n.startswith(REACH_NOTE))
            raise ValueError(
                f"{name}: d_max={d_max} m must be below reach={self.reach:.6g} m, beyond which "
                f"the closest point jumps to the other sheet: {sheet}"
            )
        else:
            self.d_max = float(d_max)

    # -- construction ------------------------------------------------------------------

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        *,
        units: str = "m",
        parametrize: bool = True,
        repair_winding: bool = True,
        d_max: float | None = None,
        use_cache: bool = True,
        cache_dir: str | Path | None = None,
        curvature_radius: float | None = None,
    ) -> SurfaceModel:
        """Load an STL/OBJ/PLY file and preprocess it.

        The cache is keyed by the file's bytes, so a hit skips parsing too.
        Options as in ``from_arrays``.

        Raises:
            MeshError: the file cannot be read or the mesh is unusable.
        """
        t0 = time.perf_counter()
        p = checked_path(path)
        params: dict[str, object] = {
            "parametrize": parametrize,
            "repair_winding": repair_winding,
            "units": units,
            "format": p.suffix.lower(),
            "curvature_radius": curvature_radius,
        }
        data = read_bytes(p)  # (once: the key's bytes are the ones parsed; MAX_FACES' bytes)
        digest = cache.key([data], params)
        directory = Path(cache_dir) if cache_dir is not None else cache.default_dir()

        name = shown(p)  # (a hostile file name splits no line of a message or the log)

        def produce() -> tuple[NDArray[np.float64], NDArray[np.int64]]:
            V, F = validate.as_arrays(*parse_mesh(data, p, MAX_FACES), name)
            return to_metres(V, units, name), F

        return cls._load_or_compute(
            name, digest, directory if use_cache else None, produce, params, d_max, t0
        )

    @classmethod
    def from_arrays(
        cls,
        V: object,
        F: object,
        *,
        units: str = "m",
        parametrize: bool = True,
        repair_winding: bool = True,
        d_max: float | None = None,
        use_cache: bool = True,
        cache_dir: str | Path | None = None,
        name: str = "arrays",
        curvature_radius: float | None = None,
    ) -> SurfaceModel:
        """Validate and preprocess a mesh given as arrays.

        Args:
            V: (N, 3) vertex positions in ``units``.
            F: (M, 3) vertex ids.
            units: "m", "cm" or "mm"; converted to metres once, here.
            parametrize: compute the ARAP parametrization s (needs a disk).
            repair_winding: fix inconsistent face orientation (else refuse).
            d_max: distance bound in metres; default ``recommended_d_max(r_min)``.
            use_cache: read and write the on-disk cache.
            cache_dir: cache location; default ``geometry.cache.default_dir()``.
            name: label used in messages.
            curvature_radius: neighbourhood of the quadric fit in metres (larger: less
                noise, more bias); default the 5-ring (``differential.shape_operator``).

        Raises:
            MeshError: one subclass per defect (``geometry.errors``).
        """
        t0 = time.perf_counter()
        Va, Fa = validate.as_arrays(V, F, name)
        Va = to_metres(Va, units, name)
        params: dict[str, object] = {
            "parametrize": parametrize,
            "repair_winding": repair_winding,
            "curvature_radius": curvature_radius,
        }
        content = [Va.tobytes(), Fa.tobytes(), str((Va.shape, Fa.shape)).encode()]
        digest = cache.key(content, params)
        directory = Path(cache_dir) if cache_dir is not None else cache.default_dir()
        return cls._load_or_compute(
            name, digest, directory if use_cache else None, lambda: (Va, Fa), params, d_max, t0
        )

    @classmethod
    def _load_or_compute(
        cls,
        name: str,
        digest: str,
        directory: Path | None,
        produce: Callable[[], tuple[NDArray[np.float64], NDArray[np.int64]]],
        params: dict[str, object],
        d_max: float | None,
        t0: float,
    ) -> SurfaceModel:
        arrays = cache.load(directory, digest) if directory is not None else None
        if arrays is not None:
            notes = [str(n) for n in arrays.pop("notes")]
            model = cls(name, arrays, notes, d_max, {"cached": 1.0})
            model.timings["total"] = time.perf_counter() - t0
            return model
        V, F = produce()
        timings = {"read": time.perf_counter() - t0}
        radius = params.get("curvature_radius")
        arrays, notes = _preprocess(
            V,
            F,
            name,
            bool(params["parametrize"]),
            bool(params["repair_winding"]),
            timings,
            None if radius is None else float(str(radius)),
        )
        for note in notes:
            log.info("%s: %s", name, note)
        if directory is not None:
            cache.store(directory, digest, {**arrays, "notes": np.array(notes, dtype=str)})
        timings["cached"] = 0.0
        model = cls(name, arrays, notes, d_max, timings)
        model.timings["total"] = time.perf_counter() - t0
        return model

    # -- queries -----------------------------------------------------------------------

    def query(self, x: object, near_face: int | None = None) -> SurfacePoint:
        """Closest point on the mesh to ``x`` (3,) and everything interpolated there.

        Args:
            x: tool position, world frame, metres.
            near_face: a face id expected to be close (e.g. the previous answer's
                ``face``); it only speeds up the search, never changes the result.
        """
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape != (3,):
            raise ValueError(f"query point must have shape (3,), got {xa.shape}")
        out = np.empty(OUT_WIDTH)
        hint = -1 if near_face is None else int(self._rank[near_face])
        k = query_into(xa, self._tree, self._tables, hint, out)
        if k < 0:
            raise ValueError(f"query point must be finite, got {xa.tolist()}")
        return SurfacePoint(out, int(self.leaf_order[k]), self.S is not None)

    def project(self, x: object, near_face: int | None = None) -> SurfacePoint:
        """Like ``query``, but the proxy is the foot of x along the interpolated normal
        field (``geometry.query.project_into``): continuous in x, unlike the closest
        point of a mesh; the control task uses it. ``distance`` is still |x - point|
        signed by the normal."""
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape != (3,):
            raise ValueError(f"query point must have shape (3,), got {xa.shape}")
        out = np.empty(OUT_WIDTH)
        hint = -1 if near_face is None else int(self._rank[near_face])
        k = project_into(xa, self._tree, self._tables, hint, out)
        if k < 0:
            raise ValueError(f"query point must be finite, got {xa.tolist()}")
        return SurfacePoint(out, int(self.leaf_order[k]), self.S is not None)

    def at_s(self, s: object) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Surface point and unit normal where the parametrization takes the value s (2,).

        The inverse of s (seed Sec. II-B, Phi): the face containing s in the parameter
        domain, found with the same tree over the flattened triangles; outside the
        domain, the nearest point of its rim.

        Raises:
            ValueError: no parametrization, or s not two finite numbers.
        """
        if self.S is None:
            raise ValueError(f"{self.name}: no parametrization (parametrize is off)")
        sa = np.asarray(s, dtype=np.float64)
        if sa.shape != (2,) or not np.isfinite(sa).all():
            raise ValueError(f"s must be two finite numbers, got {s!r}")
        if self._param_tree is None:
            tree, order = bvh.build(np.column_stack([self.S, np.zeros(len(self.S))]), self.F)
            self._param_tree = tuple(tree), order
        fields, order = self._param_tree
        k, _, u, v, w = bvh.closest_triangle(sa[0], sa[1], 0.0, fields, -1)
        f = self.F[order[k]]
        b = np.array([u, v, w])
        n = b @ self.normals[f]
        return b @ self.V[f], n / np.linalg.norm(n)

    def leaf_index(self, face: int) -> int:
        """Leaf-order index of ``face``, the ``hint`` of the query kernels (control path)."""
        return int(self._rank[face])


def stopwatch(timings: dict[str, float]) -> Callable[[str], None]:
    """``lap(stage)``, which records in ``timings[stage]`` the seconds since the previous
    lap (the first: since this call)."""
    t = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal t
        now = time.perf_counter()
        timings[stage] = now - t
        t = now

    return lap


def _preprocess(
    V: NDArray[np.float64],
    F: NDArray[np.int64],
    name: str,
    parametrized: bool,
    repair: bool,
    timings: dict[str, float],
    curvature_radius: float | None = None,
) -> tuple[dict[str, NDArray[np.generic]], list[str]]:
    lap = stopwatch(timings)
    mesh = validate.clean(V, F, name, repair_winding=repair, require_disk=parametrized)
    V, F = mesh.V, mesh.F
    lap("validate")
    normals = differential.vertex_normals(V, F)
    lap("normals")
    shape, bad = differential.shape_operator(V, F, curvature_radius)
    curv = differential.robust_curvature(shape, V, F)
    shape = curv.shape
    lap("curvature")
    arrays: dict[str, NDArray[np.generic]] = {"V": V, "F": F, "normals": normals, "shape": shape}
    arrays["bad"] = bad
    arrays["outliers"] = curv.outliers
    arrays["outlier_kappa"] = curv.outlier_kappa
    notes = list(mesh.notes)
    if bad.size:
        notes.append(f"curvature re-estimated from neighbours at {bad.size} vertices")
    if curv.outliers.size:
        notes.append(differential.outlier_note(curv, V))
    tree, order = bvh.build(V, F)
    arrays.update(tree._asdict(), order=order)
    arrays["adjacency"] = np.asarray(igl.triangle_triangle_adjacency(F)[0], dtype=np.int64)
    lap("tree")
    r_min = 1.0 / curv.kappa_max if curv.kappa_max > 0 else float("inf")
    sheets = differential.reach(V, F, normals, tree, recommended_d_max(r_min))
    arrays["reach"] = np.array([sheets.radius])
    if np.isfinite(sheets.radius):
        worst = int(np.argmin(sheets.per_vertex))
        limited = recommended_d_max(r_min, sheets.radius)
        notes.append(
            f"{REACH_NOTE} {sheets.radius * 1e3:.3g} mm along the "
            f"normals (closest {sheets.per_vertex[worst] * 1e3:.3g} mm from vertex {worst} at "
            f"{np.round(V[worst], 4).tolist()}): d_max {limited * 1e3:.3g} mm"
        )
    lap("reach")
    if parametrized:
        S = parametrize.arap(V, F, normals)
        grad_f = differential.face_gradients(V, F, S)  # (M, 2, 3)
        arrays["S"] = S
        arrays["grad_S"] = differential.average_to_vertices(V, F, grad_f)
        arrays["distortion"] = np.array(parametrize.distortion(V, F, S), dtype=np.float64)
        lap("parametrize")
    return arrays, notes


def _shape_matrices(shape6: NDArray[np.float64]) -> NDArray[np.float64]:
    return shape6[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)


def _vertex_table(
    normals: NDArray[np.float64],
    shape: NDArray[np.float64],
    S: NDArray[np.float64] | None,
    grad_S: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    vdata = np.zeros((len(normals), VDATA_WIDTH))
    vdata[:, V_NORMAL : V_NORMAL + 3] = normals
    vdata[:, V_SHAPE : V_SHAPE + 6] = shape
    if S is not None and grad_S is not None:
        vdata[:, V_S : V_S + 2] = S
        vdata[:, V_GRAD1 : V_GRAD1 + 3] = grad_S[:, 0]
        vdata[:, V_GRAD2 : V_GRAD2 + 3] = grad_S[:, 1]
    return vdata
