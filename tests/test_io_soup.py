"""A triangle soup (each face with its own three vertices, as several scanners and
exporters write an OBJ or PLY, and as every STL is) is read welded, in every format
alike: the same vertices and faces as the indexed mesh it was written from, and a
surface the controller takes. Failed before: an OBJ or PLY soup was read unwelded
and refused as 'too small ... no vertex with 5 neighbours'."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshimp.config import path
from meshimp.geometry.io import read_mesh
from meshimp.geometry.surface import SurfaceModel
from tests.meshes import unwelded
from tests.surfaces import sphere_cap

PHANTOM = path("phantoms/torso.obj")
SUFFIXES = (".obj", ".ply", ".stl")


def _faces(V: np.ndarray, F: np.ndarray) -> set[tuple[float, ...]]:
    """Each face as its corners' coordinates, from its least corner on (the winding
    kept): the face set, whatever the vertex numbering and face order."""
    out = set()
    for tri in V[F].tolist():
        k = tri.index(min(tri))
        out.add(tuple(c for corner in tri[k:] + tri[:k] for c in corner))
    return out


def _same_mesh(soup: Path, V: np.ndarray, F: np.ndarray) -> None:
    """``soup`` is read as the indexed (V, F): as many vertices, and the faces of the
    file (its coordinates as written: STL's float32, an exporter's digits)."""
    Vg, Fg = read_mesh(soup)
    raw = trimesh.load(soup, process=False, force="mesh")
    assert len(Vg) == len(V) and len(Fg) == len(F)
    assert _faces(Vg, Fg) == _faces(np.asarray(raw.vertices), np.asarray(raw.faces))


def _soup(where: Path, V: np.ndarray, F: np.ndarray) -> Path:
    trimesh.Trimesh(*unwelded(V, F), process=False).export(where)
    assert len(trimesh.load(where, process=False).vertices) == 3 * len(F)  # (a soup indeed)
    return where


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_a_soup_of_the_phantom_is_read_as_the_indexed_phantom(tmp_path: Path, suffix: str) -> None:
    V, F = read_mesh(PHANTOM)
    _same_mesh(_soup(tmp_path / f"soup{suffix}", V, F), V, F)


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_a_soup_of_a_sphere_cap_is_the_surface_the_indexed_cap_is(
    tmp_path: Path, suffix: str
) -> None:
    """The welded soup is what the rest takes (manifold, one winding, a disk for ARAP)
    and answers as the sphere does: the distance to it and its outward normal."""
    R = 0.1
    V, F = sphere_cap(R, 0.6, 15)
    soup = _soup(tmp_path / f"cap{suffix}", V, F)
    _same_mesh(soup, V, F)
    model = SurfaceModel.from_file(soup, use_cache=False)
    assert not model.notes  # (nothing re-oriented, nothing dropped)
    x = np.array([0.01, -0.02, 0.13])
    p = model.query(x)
    assert abs(p.distance - (np.linalg.norm(x) - R)) < 1e-3
    assert float(np.dot(p.normal, x / np.linalg.norm(x))) > 0.999


def test_texture_seams_of_an_obj_are_welded(tmp_path: Path) -> None:
    """An OBJ whose vertices carry several texture coordinates (a UV seam: the position
    is shared, its 'vt' differs face by face) is the indexed mesh: geometry ignores UVs."""
    V, F = sphere_cap(0.1, 0.6, 9)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
    lines += [f"vt {k % 2} {k // 2 % 2}" for k in range(4)]  # each corner its own of four
    lines += [
        "f " + " ".join(f"{i + 1}/{(3 * j + c) % 4 + 1}" for c, i in enumerate(t))
        for j, t in enumerate(F.tolist())
    ]
    obj = tmp_path / "seams.obj"
    obj.write_text("\n".join(lines) + "\n")
    assert len(trimesh.load(obj, process=False).vertices) > len(V)  # (trimesh splits them)
    _same_mesh(obj, V, F)
