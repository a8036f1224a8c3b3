"""Red team s16: ``meshimp mesh prepare`` and ``meshimp register`` as a clinic uses them,
through the real CLI (a subprocess each): a raw scan of any size on disk, CAD exports of
fine strips, a dropout the hole filling cannot triangulate, and the files a clinic's
tools write (quads and ngons, PLY with colours and extra properties, NaN vertices, empty
files, inches). Each is prepared or refused in one line naming what and where.
"""

from __future__ import annotations

import json
import re
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray

from meshimp.geometry import SurfaceModel
from meshimp.geometry.io import MAX_BYTES_PER_FACE, MAX_SCAN_FACES
from tests.surfaces import sphere_cap

Float = NDArray[np.float64]
Int = NDArray[np.int64]

# the address space a CLI run may take: a read of the whole sparse file fails in it
# (MemoryError, a traceback) instead of taking the machine's memory
MEMORY_LIMIT = 3 << 30


def _meshimp(*args: str, memory: int | None = None) -> subprocess.CompletedProcess[str]:
    def limit() -> None:
        if memory is not None:
            resource.setrlimit(resource.RLIMIT_AS, (memory, memory))

    return subprocess.run(
        [sys.executable, "-m", "meshimp", *args],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )


def _refused(r: subprocess.CompletedProcess[str], path: Path) -> str:
    """The one line of a refusal (exit 2, nothing on stdout, no traceback), naming ``path``."""
    assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout, r.stderr[-2000:])
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stderr.startswith(f"meshimp: error: {path}"), r.stderr
    return r.stderr


def _touches(tmp_path: Path) -> Path:
    p = tmp_path / "touches.csv"
    p.write_text("x,y,z\n" + "".join(f"0.5,{k * 0.01},0.1\n" for k in range(8)))
    return p


# -- 1. a raw scan's size ----------------------------------------------------------------


@pytest.mark.parametrize("command", ["prepare", "register"])
def test_a_sparse_20_gb_scan_is_refused_unread(command: str, tmp_path: Path) -> None:
    """A local user's sparse file of 20 GB named scan.stl (truncate: no disk, made at
    once): mesh prepare and register read a mesh of any size, so it was read whole
    (in a 3 GB address space: MemoryError, a traceback; on the machine, 20 GB of its
    memory). Both read a raw scan by one rule, at most MAX_SCAN_FACES faces at
    MAX_BYTES_PER_FACE bytes each, and refuse a larger file by its size before reading,
    in one line naming the file, its size and the limit. Fails before."""
    big = tmp_path / "scan.stl"
    with open(big, "wb") as fh:
        fh.truncate(20 * 10**9)
    if command == "prepare":
        r = _meshimp("mesh", "prepare", str(big), "--out", str(tmp_path / "o.obj"),
                     memory=MEMORY_LIMIT)  # fmt: skip
    else:
        r = _meshimp("register", "--mesh", str(big), "--points", str(_touches(tmp_path)),
                     "--init", "0.5", "0", "0", "0", "0", "0", memory=MEMORY_LIMIT)  # fmt: skip
    line = _refused(r, big)
    limit_mb = MAX_SCAN_FACES * MAX_BYTES_PER_FACE / 1e6
    assert "20000 MB" in line and f"{limit_mb:.0f} MB" in line, line
    assert f"{MAX_SCAN_FACES} faces" in line, line


def test_a_binary_stl_of_more_faces_than_a_scan_has_is_refused_by_its_header(
    tmp_path: Path,
) -> None:
    """A binary STL whose header declares MAX_SCAN_FACES + 1 triangles and whose size
    matches (sparse, 500 MB): refused by the count before its triangles are parsed, by
    the scan's limit (not the controller's, whose advice is this very mesh prepare).
    Fails before (parsed whole: out of a 3 GB address space, or minutes)."""
    big = tmp_path / "scan.stl"
    with open(big, "wb") as fh:
        fh.write(b"\0" * 80 + (MAX_SCAN_FACES + 1).to_bytes(4, "little"))
        fh.truncate(84 + 50 * (MAX_SCAN_FACES + 1))
    r = _meshimp("mesh", "prepare", str(big), "--out", str(tmp_path / "o.obj"),
                 memory=MEMORY_LIMIT)  # fmt: skip
    line = _refused(r, big)
    assert f"{MAX_SCAN_FACES + 1} faces, more than the {MAX_SCAN_FACES}" in line, line
    assert "--edge" not in line, line  # (the controller's advice: prepare it coarser)


def test_a_scan_of_more_faces_than_the_controller_takes_is_read(tmp_path: Path) -> None:
    """The raw-scan limit is not the controller's: a binary STL of 1.2 million faces (more
    than MAX_FACES, as a fine scan has) is read by register, whose pose holds for the
    mesh prepare makes of it, and not refused by the controller's limit."""
    V, F = sphere_cap(0.1, 0.5, 776)  # 1.2 M faces, 1.3 mm edges over a 10 cm cap
    assert len(F) > 1_000_000
    p = tmp_path / "fine.stl"
    trimesh.Trimesh(V, F, process=False).export(p)
    touches = tmp_path / "t.csv"
    idx = np.random.default_rng(0).choice(len(V), 12, replace=False)
    P = V[idx] + [0.5, 0.0, 0.0]
    touches.write_text("x,y,z\n" + "".join(f"{a},{b},{c}\n" for a, b, c in P))
    r = _meshimp("register", "--mesh", str(p), "--points", str(touches), "--init",
                 "0.5", "0", "0", "0", "0", "0", "--allow-unconstrained", "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["rms_mm"] < 0.1


# -- 2, 3. CAD strips ----------------------------------------------------------------------


def half_cylinder_strips(n: int, R: float = 0.05, L: float = 0.3) -> tuple[Float, Int]:
    """A CAD export of a half cylinder (radius R, length L along y): n flat strips of
    two long triangles each (what an exporter writes for a ruled surface)."""
    th = np.linspace(0.0, np.pi, n + 1)
    ring = np.column_stack([R * np.cos(th), np.zeros_like(th), R * np.sin(th)])
    V = np.concatenate([ring, ring + [0.0, L, 0.0]])
    i = np.arange(n)
    F = np.concatenate(
        [np.column_stack([i, i + 1, n + 2 + i]), np.column_stack([i, n + 2 + i, n + 1 + i])]
    )
    return V, F


@pytest.mark.parametrize(
    ("strips", "edge"),
    [(1024, None), (1024, "3"), (64, None)],
    ids=["1024 strips", "1024 strips --edge 3", "64 strips"],
)
def test_mesh_prepare_remeshes_cad_strips(strips: int, edge: str | None, tmp_path: Path) -> None:
    """1024 strips 0.15 mm wide and 0.3 m long (needles: every face's altitude below 1e-3
    of the median edge, the strip's length): the repair collapsed every face as a sliver
    and said 'every face is degenerate', false, with --edge too (the repair runs first).
    64 strips (2.5 mm wide) by default: the median edge is the strips' length, the mesh
    was kept and refused: 'no vertex with 5 neighbours'. Now the needles' long edges are
    split and the result decimated to the target edge (the default: the input's median,
    or for needles the edge of equilateral faces of their mean area): a sound mesh on the
    cylinder (0.25 mm RMS, 1 mm at most), its median edge the target's (within 35%:
    the decimation's faces are not all equilateral), its area the cylinder's but a rim
    band (libigl's decimation moves rim vertices to edge midpoints, the smoothing
    rounds the corners). Fails before."""
    V, F = half_cylinder_strips(strips)
    src, out = tmp_path / "cad.stl", tmp_path / "out.obj"
    trimesh.Trimesh(V, F, process=False).export(src)
    r = _meshimp("mesh", "prepare", str(src), "--out", str(out), "--json",
                 *(["--edge", edge] if edge else []))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    rep: dict[str, Any] = json.loads(r.stdout)
    m = SurfaceModel.from_file(out, use_cache=False)
    off = np.hypot(m.V[:, 0], m.V[:, 2]) - 0.05
    # (the remesh within its 0.5 mm; the smoothing then moves the rim's corners more)
    assert np.sqrt(np.mean(off**2)) < 0.25e-3 and np.abs(off).max() < 1e-3, np.abs(off).max()
    target = rep["remesh"]["edge_target_mm"]
    band = 2 * target / 10  # cm
    assert (np.pi * 5.0 - band) * (30.0 - band) < rep["after"]["area_cm2"] < np.pi * 5.0 * 30.0
    assert rep["remesh"]["edge_out_mm"] == pytest.approx(target, rel=0.35)
    if edge is not None:
        assert target <= float(edge)
    assert m.d_max > 5e-3


# -- 4. a hole that cannot be triangulated -----------------------------------------------


def _cap_with_a_pinched_dropout() -> tuple[Float, Int, Float]:
    """A sphere cap (R = 0.1 m, 2.6 mm edges) with a scanner dropout of two faces that
    touch at one vertex: a hole whose outline passes that vertex twice (not simple), 4 mm
    across. Its centre."""
    V, F = sphere_cap(0.1, 0.5, 40)
    c = int(np.argmin(np.linalg.norm(V[:, :2], axis=1)))
    fan = np.flatnonzero((F == c).any(axis=1))
    f2 = next(f for f in fan[1:] if len(set(F[f]) & set(F[fan[0]])) == 1)
    return V, np.delete(F, [fan[0], f2], axis=0), V[c]


def test_a_hole_that_cannot_be_filled_is_named_for_what_it_is(tmp_path: Path) -> None:
    """A 4 mm dropout whose outline touches itself: the hole filling's triangulation
    cannot take it, and the refusal listed it as '(larger than --max-hole 30 mm)',
    false. It is filled, or named as what it is: where, its size, why it could not be
    filled and what to do. Fails before."""
    V, F, centre = _cap_with_a_pinched_dropout()
    src, out = tmp_path / "scan.obj", tmp_path / "out.obj"
    trimesh.Trimesh(V, F, process=False).export(src)
    r = _meshimp("mesh", "prepare", str(src), "--out", str(out), "--json")
    if r.returncode == 0:
        rep = json.loads(r.stdout)
        assert rep["holes"]["filled"] == 1 and rep["holes"]["left"] == []
        m = SurfaceModel.from_file(out, use_cache=False)
        assert np.abs(np.linalg.norm(m.V, axis=1) - 0.1).max() < 0.5e-3
        return
    line = _refused(r, src)
    assert "larger than --max-hole" not in line, line
    assert re.search(r"hole [\d.]+ mm across at \[", line), line
    assert "cannot" in line and "--max-hole" not in line.split("cannot")[1][:40], line


# -- what a clinic's tools write ---------------------------------------------------------


def _paraboloid_cm(n: int = 30) -> tuple[Float, Int, Int]:
    """A 16 x 16 cm patch of z = 0.02 (x^2 + y^2), cm: vertices, its grid's quads
    (n - 1)^2 and their ids by row and column."""
    x = np.linspace(-8.0, 8.0, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    V = np.column_stack([X.ravel(), Y.ravel(), 0.02 * (X.ravel() ** 2 + Y.ravel() ** 2)])
    idx = np.arange(n * n).reshape(n, n)
    Q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    return V, Q, idx


def _obj(path: Path, V: Float, faces: list[list[int]]) -> Path:
    with open(path, "w") as fh:
        fh.writelines(f"v {a!r} {b!r} {c!r}\n" for a, b, c in V.tolist())
        fh.writelines("f " + " ".join(str(i + 1) for i in f) + "\n" for f in faces)
    return path


def _patch_area_cm2() -> float:
    """The paraboloid patch's area by a fine grid (its own 4x finer triangulation)."""
    V, Q, _ = _paraboloid_cm(241)
    T = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    return float(trimesh.Trimesh(V, T, process=False).area)


@pytest.mark.parametrize("kind", ["quads", "ngons"])
def test_an_obj_of_quads_and_ngons_is_prepared(kind: str, tmp_path: Path) -> None:
    """An OBJ of quads, or of quads and hexagons (a CAD or retopology tool's), in cm: each
    polygon is triangulated, the patch prepared in cm, its area the surface's within
    the chords' 0.5%. Holds."""
    V, Q, idx = _paraboloid_cm()
    faces = [list(q) for q in Q]
    if kind == "ngons":  # every other pair of quads in a row as one hexagon
        faces = []
        n = len(idx)
        for i in range(n - 1):
            j = 0
            while j < n - 1:
                if j + 2 < n and (i + j) % 3 == 0:
                    faces.append([idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i + 1, j + 2],
                                  idx[i, j + 2], idx[i, j + 1]])  # fmt: skip
                    j += 2
                else:
                    faces.append([idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]])
                    j += 1
    src, out = _obj(tmp_path / f"{kind}.obj", V, faces), tmp_path / "out.obj"
    r = _meshimp("mesh", "prepare", str(src), "--units", "cm", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    m = SurfaceModel.from_file(out, units="cm", use_cache=False)
    assert _area(m.V, m.F) * 1e4 == pytest.approx(_patch_area_cm2(), rel=5e-3)


def _area(V: Float, F: Int) -> float:
    return float(trimesh.Trimesh(V, F, process=False).area)


def test_a_ply_with_colours_normals_and_extra_properties_is_prepared(tmp_path: Path) -> None:
    """An ASCII PLY as a scanner writes it: per vertex a normal, RGB and a confidence, per
    face a quality byte, comments in the header. Prepared in cm. Holds."""
    V, Q, _ = _paraboloid_cm()
    T = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    src, out = tmp_path / "scan.ply", tmp_path / "out.ply"
    head = (
        f"ply\nformat ascii 1.0\ncomment scanner X\nelement vertex {len(V)}\n"
        "property float x\nproperty float y\nproperty float z\nproperty float nx\n"
        "property float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\n"
        f"property uchar blue\nproperty float confidence\nelement face {len(T)}\n"
        "property list uchar int vertex_indices\nproperty uchar quality\nend_header\n"
    )
    rows = "".join(f"{a} {b} {c} 0 0 1 200 150 120 0.9\n" for a, b, c in V.tolist())
    src.write_text(head + rows + "".join(f"3 {a} {b} {c} 7\n" for a, b, c in T.tolist()))
    r = _meshimp("mesh", "prepare", str(src), "--units", "cm", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    m = SurfaceModel.from_file(out, units="cm", use_cache=False)
    assert _area(m.V, m.F) * 1e4 == pytest.approx(_patch_area_cm2(), rel=5e-3)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"])
def test_nan_vertices_are_refused_by_id(suffix: str, tmp_path: Path) -> None:
    """A vertex (OBJ, PLY) or a triangle's corner (STL) with a NaN coordinate: refused in
    one line naming it, by prepare and by register. Holds."""
    V, Q, _ = _paraboloid_cm()
    T = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    V[17, 2] = np.nan
    src = tmp_path / f"nan{suffix}"
    trimesh.Trimesh(V, T, process=False).export(src)
    r = _meshimp("mesh", "prepare", str(src), "--units", "cm", "--out", str(tmp_path / "o.obj"))
    assert "NaN" in _refused(r, src)
    r = _meshimp("register", "--mesh", str(src), "--units", "cm", "--points",
                 str(_touches(tmp_path)), "--init", "0.5", "0", "0", "0", "0", "0")  # fmt: skip
    line = _refused(r, src)
    assert re.search(r"NaN/Inf coordinates: \[\d+", line), line


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"])
def test_an_empty_file_is_refused_as_empty(suffix: str, tmp_path: Path) -> None:
    """An empty file (a failed export): refused in one line that says it is empty, in
    each format (the PLY one said trimesh's 'Not a ply file!'). Fails before for PLY."""
    src = tmp_path / f"scan{suffix}"
    src.write_bytes(b"")
    r = _meshimp("mesh", "prepare", str(src), "--out", str(tmp_path / "o.obj"))
    line = _refused(r, src).removeprefix(f"meshimp: error: {src}")
    assert re.search(r"empty|\b0 bytes", line), line


def test_a_mesh_in_inches_is_refused_with_what_to_do(tmp_path: Path) -> None:
    """A torso-sized patch written in inches (16 cm: 6.3 in), given without units (read as
    m: 6.3 m) or as --units in: refused in one line; what the line says must not lead
    to a silently wrong scale (cm would make it 2.54 times too small), it names inches
    and how to give them. Fails before."""
    V, Q, _ = _paraboloid_cm()
    T = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    src = tmp_path / "inch.obj"
    trimesh.Trimesh(V / 2.54, T, process=False).export(src)
    out = tmp_path / "o.obj"
    for units in ([], ["--units", "in"]):
        r = _meshimp("mesh", "prepare", str(src), *units, "--out", str(out), "--json")
        if r.returncode == 0:  # inches taken: the output is the patch, in m, cm or mm
            rep = json.loads(r.stdout)
            assert rep["after"]["area_cm2"] == pytest.approx(_patch_area_cm2(), rel=0.01)
            continue
        line = _refused(r, src)
        assert "inches" in line.removeprefix(f"meshimp: error: {src}"), line
