"""Every bad input is refused with a MeshError subclass that names the defect and where."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

import meshimp.geometry as g
from meshimp.geometry import SurfaceModel
from tests.surfaces import cylinder_patch, grid_mesh, sphere_cap


@pytest.fixture(scope="module")
def cap() -> tuple[np.ndarray, np.ndarray]:
    return sphere_cap(0.1, 0.5, 11)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(g.MeshFileError, match="not found"):
        SurfaceModel.from_file(tmp_path / "nope.stl")


def test_unsupported_format(tmp_path: Path) -> None:
    p = tmp_path / "mesh.xyz"
    p.write_text("1 2 3\n")
    with pytest.raises(
        g.MeshFileError, match=r"unsupported mesh format '\.xyz'.*\.stl, \.obj, \.ply"
    ):
        SurfaceModel.from_file(p)


@pytest.mark.parametrize("suffix", [".stl", ".ply"])
def test_unreadable_file(tmp_path: Path, suffix: str) -> None:
    p = tmp_path / f"garbage{suffix}"
    p.write_bytes(b"\x00\x01garbage" * 3)
    with pytest.raises(g.MeshError, match="garbage"):
        SurfaceModel.from_file(p)


def test_empty(tmp_path: Path) -> None:
    with pytest.raises(g.EmptyMeshError, match="empty"):
        SurfaceModel.from_arrays(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    p = tmp_path / "empty.obj"
    p.write_text("# nothing\n")
    with pytest.raises(g.MeshError, match="empty"):
        SurfaceModel.from_file(p)


def test_non_finite_vertices(cap: tuple[np.ndarray, np.ndarray], tmp_path: Path) -> None:
    V, F = cap
    V = V.copy()
    V[[3, 40]] = [np.nan, 0, 0]
    with pytest.raises(g.NonFiniteVertexError, match=r"\[3, 40\] \(2 in all\)"):
        SurfaceModel.from_arrays(V, F)
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(g.NonFiniteVertexError, match=r"nan\.obj.*\[1\]"):
        SurfaceModel.from_file(p)


def test_face_index_out_of_range(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    F = F.copy()
    F[7, 1] = len(V) + 5
    F[9, 0] = -1
    with pytest.raises(g.FaceIndexError, match=r"\[7, 9\]"):
        SurfaceModel.from_arrays(V, F)
    with pytest.raises(g.FaceIndexError, match="shape"):
        SurfaceModel.from_arrays(V, F[:, :2])
    with pytest.raises(g.FaceIndexError, match="integers"):
        SurfaceModel.from_arrays(V, F + 0.5)


def test_degenerate_faces(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    F = np.vstack([F, [[0, 0, 1]]])
    with pytest.raises(g.DegenerateFaceError, match=rf"\[{len(F) - 1}\]"):
        SurfaceModel.from_arrays(V, F)
    V2 = np.vstack([V, V[0] + [1e-9, 0, 0], V[0] + [2e-9, 0, 0]])  # collinear sliver
    F2 = np.vstack([cap[1], [[0, len(V), len(V) + 1]]])
    with pytest.raises(g.DegenerateFaceError, match="zero area"):
        SurfaceModel.from_arrays(V2, F2)


def test_non_manifold_edge() -> None:
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float) * 0.1
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(g.NonManifoldError, match=r"more than two faces.*\[\[0, 1\]\]"):
        SurfaceModel.from_arrays(V, F, parametrize=False)


def test_non_manifold_vertex() -> None:
    """Two triangles touching at one vertex (a bow tie)."""
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]], float) * 0.1
    F = np.array([[0, 1, 2], [0, 3, 4]])
    with pytest.raises(g.NonManifoldError, match=r"non-manifold vertices.*\[0\]"):
        SurfaceModel.from_arrays(V, F, parametrize=False)


@pytest.mark.parametrize("gap", [0.0, 1e-12, 1e-7])
@pytest.mark.parametrize("parametrize", [True, False])
def test_a_seam_of_vertices_at_one_place_not_joined_is_refused(
    gap: float, parametrize: bool
) -> None:
    """A tube cut open along a seam whose two copies are ``gap`` apart (an exporter's
    UV seam, a scan stitched badly): a 'disk' to the topology check, but s jumps by the
    circumference across it (0.63 m in 0.2 mm) and the normals of its two sides are
    averaged apart. Refused naming two of the vertices (d alone too: the closest point
    flips between the two copies)."""
    u = np.linspace(0.0, 2 * np.pi, 41)
    V, F = grid_mesh(
        lambda a, b: np.stack([0.1 * np.cos(a), 0.1 * np.sin(a), b], -1),
        u,
        np.linspace(-0.05, 0.05, 11),
    )
    V[-11:] = V[:11] + [0.0, gap, 0.0]
    with pytest.raises(g.MeshError, match=r"vertices \d+ and \d+ .*apart.*not joined"):
        SurfaceModel.from_arrays(V, F, parametrize=parametrize, use_cache=False)


def test_inconsistent_winding_is_repaired_or_refused(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    bad = F.copy()
    bad[[5, 6, 30]] = bad[[5, 6, 30]][:, ::-1]
    m = SurfaceModel.from_arrays(V, bad)
    assert any("re-oriented 3 faces" in n and "[5, 6, 30]" in n for n in m.notes)
    assert np.array_equal(m.F, F)  # the majority orientation is kept
    with pytest.raises(g.WindingError, match="inconsistent"):
        SurfaceModel.from_arrays(V, bad, repair_winding=False)


def test_several_components(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    V2 = np.vstack([V, V + [0.5, 0, 0]])
    F2 = np.vstack([F, F + len(V)])
    with pytest.raises(
        g.ComponentError, match=rf"2 connected components with \[{len(F)}, {len(F)}\]"
    ):
        SurfaceModel.from_arrays(V2, F2)


def test_hole_needs_parametrize_off() -> None:
    V, F = cylinder_patch(0.1, 0.5, 0.05, 15)
    centre = np.argsort(np.linalg.norm(V - [0, 0, 0.1], axis=1))[:1]
    keep = ~np.isin(F, centre).any(axis=1)
    with pytest.raises(g.TopologyError, match="2 boundary loops.*parametrize: false"):
        SurfaceModel.from_arrays(V, F[keep])
    m = SurfaceModel.from_arrays(V, F[keep], parametrize=False)
    assert m.S is None


def test_closed_surface_needs_parametrize_off() -> None:
    sphere = trimesh.creation.icosphere(3, radius=0.1)
    with pytest.raises(g.TopologyError, match="closed surface.*parametrize: false"):
        SurfaceModel.from_arrays(sphere.vertices, sphere.faces)
    m = SurfaceModel.from_arrays(sphere.vertices, sphere.faces, parametrize=False)
    assert m.query([0, 0, 0.2]).distance == pytest.approx(0.1, abs=2e-3)


def test_millimetres_read_as_metres(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    with pytest.raises(g.UnitsError, match="probably in millimetres: declare units: mm"):
        SurfaceModel.from_arrays(V * 1e3 * 100, F)  # a 2 m cap written in mm
    with pytest.raises(g.UnitsError, match="unknown units 'inch'"):
        SurfaceModel.from_arrays(V, F, units="inch")
    m = SurfaceModel.from_arrays(V * 1e3, F, units="mm")
    assert np.allclose(m.V, V)


def test_unreferenced_vertices_are_dropped_with_a_note(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    m = SurfaceModel.from_arrays(np.vstack([V, [[0.0, 0.0, 1.0]]]), F)
    assert len(m.V) == len(V) and any("unreferenced" in n for n in m.notes)


def test_stl_round_trip_welds_vertices(cap: tuple[np.ndarray, np.ndarray], tmp_path: Path) -> None:
    V, F = cap
    p = tmp_path / "cap.stl"
    trimesh.Trimesh(V, F, process=False).export(p)
    m = SurfaceModel.from_file(p)
    assert len(m.V) == len(V) and len(m.F) == len(F) and m.S is not None


def test_bad_d_max(cap: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = cap
    with pytest.raises(ValueError, match=r"d_max=0.5 m must be in \(0, r_min="):
        SurfaceModel.from_arrays(V, F, d_max=0.5)


def test_cli_reports_one_line_without_traceback(tmp_path: Path) -> None:
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    r = subprocess.run(
        [sys.executable, "-m", "meshimp", "mesh", "inspect", str(p)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.startswith("meshimp: error:") and "Traceback" not in r.stderr
    assert "bad.obj" in r.stderr
