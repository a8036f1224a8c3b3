"""Red team s15 (geometry): this session's checks (slivers, seams, reach, the 0.5 m cap,
the one read, strict JSON) against what a clinic's scans, a CAD exporter, marching
cubes and a hostile local user give them. Each case names what it found or that it held.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from meshimp import config
from meshimp.geometry import DegenerateFaceError, MeshError, SurfaceModel
from meshimp.geometry.io import read_bytes, read_mesh
from meshimp.geometry.prepare import Options, prepare

PHANTOM = config.path("phantoms/torso.obj")


@pytest.fixture(scope="module")
def phantom() -> tuple[np.ndarray, np.ndarray]:
    return read_mesh(PHANTOM)


def test_a_noisy_scan_of_the_phantom_has_no_other_sheet(
    phantom: tuple[np.ndarray, np.ndarray],
) -> None:
    """Gaussian noise of 0.5 mm (a hand-held scanner's) on the phantom's vertices (2.1 mm
    edges): the phantom is one height field, no fold, no second sheet. The noisy vertex
    normals tilt by more than the reach ball's 26 degrees at some vertices, and the ball
    along such a normal met the vertex's own sheet just beyond the 4-edge exclusion: a
    note said 'another sheet of the surface within 9.56 mm' and d_max fell from the
    curvature's 9.7 mm to 7.65 mm (0.2% of the vertices). Found by this test, which
    fails before: reach is inf and d_max is the curvature's."""
    V, F = phantom
    for seed in (1, 2):
        W = V + np.random.default_rng(seed).normal(0.0, 0.5e-3, V.shape)
        m = SurfaceModel.from_arrays(W, F, use_cache=False)
        assert m.reach == np.inf, (seed, m.reach, m.notes)
        assert not any("another sheet" in n for n in m.notes)
        assert m.d_max == pytest.approx(0.8 * m.r_min)


def _anisotropic_cap() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sphere cap (R = 0.1 m) on a grid of 1 x 3 mm cells, as a structured-light
    scanner's rows and columns give it, each face written from its 1 mm edge; its rows
    and columns as an index array."""
    x, y = np.arange(-0.03, 0.0301, 1e-3), np.arange(-0.03, 0.0301, 3e-3)
    X, Y = (a.ravel() for a in np.meshgrid(x, y, indexing="ij"))
    V = np.column_stack([X, Y, np.sqrt(0.1**2 - X**2 - Y**2)])
    idx = np.arange(len(V)).reshape(len(x), len(y))
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, d], -1), np.stack([c, d, b], -1)]).reshape(-1, 3)
    return V, F, idx


def test_mesh_prepare_collapses_the_slivers_the_validation_refuses() -> None:
    """The validation calls a face a sliver below 1e-3 of the median of all edges;
    prepare's collapse measured the median of each face's first edge only: on a grid of
    1 x 3 mm cells written from the 1 mm edge that is 1 mm where the validation's is
    3 mm, and a rim sliver of 2 um altitude passed the repair untouched. With the
    smoothing off (``mesh prepare --smooth 0``) the prepared mesh was refused: 'sliver
    faces ...; meshimp mesh prepare collapses them'. Fails before."""
    V, F, idx = _anisotropic_cap()
    a, b = idx[10, 0], idx[11, 0]  # a rim edge along x, a -> b in its face
    V = np.vstack([V, 0.5 * (V[a] + V[b]) + [0.0, -2e-6, 0.0]])
    F = np.vstack([F, [b, a, len(V) - 1]])
    with pytest.raises(DegenerateFaceError, match=rf"sliver faces.*\[{len(F) - 1}\]"):
        SurfaceModel.from_arrays(V, F, use_cache=False)
    p = prepare(V, F, "scan", Options(smooth_iterations=0))
    m = SurfaceModel.from_arrays(p.V, p.F, use_cache=False)
    assert m.d_max == pytest.approx(0.8 * m.r_min) and m.r_min > 0.09


def test_a_file_larger_than_a_million_faces_take_is_refused_unread(tmp_path: Path) -> None:
    """A local user's sparse file named scan.stl (``truncate -s 2G``: no disk, made at
    once) was read whole before any check: mesh inspect held 2.4 GB and took 28 s to
    say 'binary STL declares 0 triangles'; 20 GB would end the service (or the lead's
    soak) out of memory. The read now stops at what a mesh of MAX_FACES takes in any
    format (io.MAX_BYTES_PER_FACE), by the opened file's size and the read itself (a
    file growing while read, a /proc file whose size says 0). Fails before (512 MB
    here, read and refused by the STL's count, naming no size)."""
    from meshimp.geometry.io import MAX_BYTES_PER_FACE, MAX_FACES

    big = tmp_path / "scan.stl"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FACES * MAX_BYTES_PER_FACE + 1)
    with pytest.raises(
        MeshError, match=r"scan.stl: 512 MB, more than a mesh of 1000000 faces takes"
    ):
        SurfaceModel.from_file(big, use_cache=False)
    assert len(read_bytes(big, big.stat().st_size)) == big.stat().st_size  # (at the limit)
    with pytest.raises(MeshError, match=r"scan.stl: .*more than"):
        read_bytes(big, max_bytes=1000)


# ---- what held -------------------------------------------------------------------------


def test_the_phantom_and_the_emulators_body_keep_their_d_max(
    phantom: tuple[np.ndarray, np.ndarray],
) -> None:
    """The bundled phantom keeps d_max = 12.25 mm (the curvature's, no other sheet: the
    experiments' d_margin is set against it), read in m or, scaled, in mm; the
    emulator's realistic body (the phantom's vertices on realism.Body's surface: 1.5 mm
    shape error, 0.25 mm scan noise) has no other sheet either. Holds."""
    from meshimp.hw_sim.realism import Body, BodyModel

    m = SurfaceModel.from_file(PHANTOM, use_cache=False)
    assert m.d_max == pytest.approx(12.2465e-3, abs=1e-6) and m.reach == np.inf
    V, F = phantom
    mm = SurfaceModel.from_arrays(V * 1e3, F, units="mm", use_cache=False)
    assert mm.d_max == pytest.approx(m.d_max, rel=1e-9)
    for seed in range(2):
        body = Body(BodyModel(), (0.55, 0.0, 0.0), np.random.default_rng(seed))
        W = V.copy()
        W[:, 2] = body.height(W[:, 0], W[:, 1])
        b = SurfaceModel.from_arrays(W, F, use_cache=False)
        assert b.reach == np.inf and 9e-3 < b.d_max < 12.5e-3, (seed, b.d_max, b.notes)


def _graded_cap(R: float) -> tuple[np.ndarray, np.ndarray]:
    """A sphere cap of radius 0.15 m (R = 0.2 m) whose edges grow from 0.5 mm at its
    centre to 30 mm at its rim (60x), rings of Delaunay points as an adaptive remesher
    grades them: the median edge (5 mm) is none of the local ones."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    pts, r, h = [[0.0, 0.0]], 5e-4, 5e-4
    while r < 0.15:
        a = np.linspace(0, 2 * np.pi, max(6, int(2 * np.pi * r / h)), endpoint=False)
        a = a + rng.uniform()
        pts += np.column_stack([r * np.cos(a), r * np.sin(a)]).tolist()
        h = min(5e-4 * (1 + r / 0.15 * 60), 0.03)
        r += h
    P = np.array(pts)
    return np.column_stack([P, np.sqrt(R**2 - (P**2).sum(1))]), Delaunay(P).simplices


@pytest.mark.parametrize("side", ["outside", "inside"])
def test_an_adaptive_mesh_is_neither_slivers_nor_seams_nor_another_sheet(side: str) -> None:
    """The global median edge is wrong everywhere on a graded mesh; the sliver, seam and
    reach checks scaled by it still pass a 60x grading, the sphere seen from outside
    and from inside (reach inf; d_max the curvature's 0.8 R to the fit's few percent).
    Holds."""
    V, F = _graded_cap(0.2)
    m = SurfaceModel.from_arrays(V, F if side == "outside" else F[:, ::-1], use_cache=False)
    assert m.reach == np.inf and m.d_max == pytest.approx(0.8 * 0.2, rel=0.1)


def _marching_cubes_cap(R: float) -> tuple[np.ndarray, np.ndarray]:
    """libigl's marching cubes of |x| = R on a 4 mm grid that has points on the sphere
    (R a multiple of the spacing, plus a little), the cap above z = 20 mm."""
    import igl

    g = np.linspace(-0.12, 0.12, 61)
    GV = np.ascontiguousarray(
        np.stack([a.ravel(order="F") for a in np.meshgrid(g, g, g, indexing="ij")], 1)
    )
    V, F = igl.marching_cubes(np.linalg.norm(GV, axis=1) - R, GV, 61, 61, 61)[:2]
    F = F[V[F].mean(axis=1)[:, 2] > 0.02]
    used = np.unique(F)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]


@pytest.mark.parametrize("offset", [1e-9, 1e-6])
def test_marching_cubes_slivers_are_named_and_mesh_prepare_mends_them(offset: float) -> None:
    """Marching cubes puts vertices at grid points the surface passes close to: zero-area
    faces (1e-9 m off) and slivers (1 um off) where it passes near. Both are refused by
    id, never as a seam, and mesh prepare's result is a surface of the sphere's d_max
    (0.8 R to the fit's 10%). Holds."""
    V, F = _marching_cubes_cap(0.1 + offset)
    with pytest.raises(DegenerateFaceError, match=r"(degenerate|sliver) faces.*\(\d+ in all\)"):
        SurfaceModel.from_arrays(V, F, use_cache=False)
    p = prepare(V, F, "mc")
    m = SurfaceModel.from_arrays(p.V, p.F, use_cache=False)
    assert m.reach == np.inf and m.d_max == pytest.approx(0.08, rel=0.1)


def _one_line(exc: pytest.ExceptionInfo[MeshError], name: str) -> str:
    text = str(exc.value)
    assert "\n" not in text and name in text, text
    return text


def test_what_a_local_user_puts_under_a_mesh_name_is_refused_in_one_line(
    tmp_path: Path,
) -> None:
    """scan.obj as a symlink to a FIFO (refused on the opened file, no wait for a
    writer), to /dev/zero, to a directory; scan.stl as a symlink to /proc/self/status
    (a regular file whose size says 0: read, refused as no STL); an empty file; a file
    gone between the name's check and the read. Each a MeshError in one line naming the
    file. Holds."""
    from meshimp.geometry.io import checked_path

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    (tmp_path / "dir").mkdir()
    for target, name, said in [
        (fifo, "scan.obj", "a FIFO, not a regular file"),
        (Path("/dev/zero"), "zero.obj", "a device, not a regular file"),
        (tmp_path / "dir", "dir.obj", "a directory, not a regular file"),
        (Path("/proc/self/status"), "proc.stl", ""),
    ]:
        (tmp_path / name).symlink_to(target)
        with pytest.raises(MeshError) as exc:
            SurfaceModel.from_file(tmp_path / name, use_cache=False)
        assert said in _one_line(exc, name)
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(MeshError) as exc:
        SurfaceModel.from_file(tmp_path / "empty.ply", use_cache=False)
    _one_line(exc, "empty.ply")
    gone = tmp_path / "gone.stl"
    gone.write_bytes(b"solid x\nendsolid x\n")
    p = checked_path(gone)
    gone.unlink()
    with pytest.raises(MeshError, match="gone.stl: cannot read: No such file") as exc:
        read_bytes(p)
    _one_line(exc, "gone.stl")


def test_every_json_output_parses_strictly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """mesh inspect / prepare --json of a flat patch (r_min inf) and register --json of
    ten touches at one point (nothing pinned down, allowed) parse with a strict parser
    (no NaN, Infinity). Holds."""
    import trimesh

    from meshimp.cli import main

    x = np.linspace(0.0, 0.1, 21)
    X, Y = (a.ravel() for a in np.meshgrid(x, x))
    V = np.column_stack([X, Y, np.zeros_like(X)])
    from scipy.spatial import Delaunay

    trimesh.Trimesh(V, Delaunay(V[:, :2]).simplices, process=False).export(tmp_path / "flat.stl")
    (tmp_path / "touch.csv").write_text("x,y,z\n" + "0.55,0.0,0.1\n" * 10)

    def refuse(constant: str) -> None:
        raise AssertionError(f"not strict JSON: {constant}")

    f = str(tmp_path / "flat.stl")
    for argv in [
        ["mesh", "inspect", f, "--json"],
        ["mesh", "prepare", f, "--out", str(tmp_path / "out.stl"), "--json"],
        [
            "register",
            "--mesh",
            f,
            "--points",
            str(tmp_path / "touch.csv"),
            "--init",
            "0.5",
            "0",
            "0.1",
            "0",
            "0",
            "0",
            "--allow-unconstrained",
            "--json",
        ],
    ]:
        assert main(argv) == 0, capsys.readouterr().err
        out = json.loads(capsys.readouterr().out, parse_constant=refuse)
        assert out


def test_mesh_prepare_does_not_refuse_the_slivers_its_smoothing_makes() -> None:
    """A CAD export of a half cylinder (R = 50 mm, 0.3 m long, 64 strips of two long
    triangles: what the strip mesh needs is --edge, its median edge is the strip's
    length) prepared at 3 mm edges: the subdivision is sound, but the Taubin smoothing
    pulls the strips' corners along the rim and left 482 slivers; mesh prepare refused
    its own result with 'sliver faces ...; meshimp mesh prepare collapses them'. The
    slivers the smoothing makes are collapsed as the repair's are. Fails before. (Since
    session 16 the remesh splits the strips' needles along before the smoothing, which
    then makes no slivers here: the prepared mesh must still load and lie on the
    cylinder.)"""
    n, th = 64, np.linspace(0.0, np.pi, 65)
    ring = np.column_stack([0.05 * np.cos(th), np.zeros_like(th), 0.05 * np.sin(th)])
    V = np.concatenate([ring, ring + [0.0, 0.3, 0.0]])
    i = np.arange(n)
    F = np.concatenate(
        [np.column_stack([i, i + 1, n + 1 + i]), np.column_stack([i + 1, n + 2 + i, n + 1 + i])]
    )
    p = prepare(V, F, "cad.stl", Options(edge_length=3e-3))
    m = SurfaceModel.from_arrays(p.V, p.F, parametrize=False, use_cache=False)
    assert m.d_max > 5e-3 and p.report["distance_to_input_mm"]["max"] < 0.5


def test_noise_does_not_hide_another_sheet() -> None:
    """The averaged normals that keep a noisy scan's own sheet out of its balls still see
    the scroll's next turn through 0.5 mm of noise (turns 12 mm apart, 2 mm edges): its
    reach stays at or below the noise-free gap / 1.9 and d_max below the medial 6 mm;
    the noisy phantom's sliver check and reach pass it at 1 mm (d_max then the
    curvature's). Holds."""
    from tests.test_redteam_s15_meshes import scroll

    V, F = scroll(0.04, 0.012, 1.3, 0.05, 2e-3)
    W = V + np.random.default_rng(1).normal(0.0, 0.5e-3, V.shape)
    m = SurfaceModel.from_arrays(W, F, parametrize=False, use_cache=False)
    assert 0.004 < m.reach <= 0.012 / 1.9 + 1e-4 and m.d_max < 0.006
    Vp, Fp = read_mesh(PHANTOM)
    Wp = Vp + np.random.default_rng(3).normal(0.0, 1e-3, Vp.shape)
    p = SurfaceModel.from_arrays(Wp, Fp, parametrize=False, use_cache=False)
    assert p.reach == np.inf and p.d_max == pytest.approx(0.8 * p.r_min)


def test_mesh_prepare_welds_the_seam_the_validation_refuses() -> None:
    """A seam cut open for half the cap's length, its two copies 1 um apart (patches a
    scanner stitched, a registration's micrometre): the validation refuses it below
    1e-3 of the median edge (3 um) and says 'weld them (meshimp mesh prepare merges
    close vertices)', but the repair merged within 1e-6 of the diagonal only (0.085 um
    here): the prepared mesh was refused with the same advice. Fails before."""
    from meshimp.geometry import TopologyError

    V, F, idx = _anisotropic_cap()
    cut = idx[:30, 10]  # rows 0-29 of column 10: a slit from the rim
    col = np.zeros(len(V), dtype=np.int64)
    col[idx] = np.arange(idx.shape[1])[None, :]
    copy = np.arange(len(V))
    copy[cut] = len(V) + np.arange(len(cut))
    side = (col[F] >= 10).all(axis=1) & np.isin(F, idx[:31]).all(axis=1)
    F = np.where(side[:, None], copy[F], F)
    V = np.vstack([V, V[cut] + [1e-6, 0.0, 0.0]])
    with pytest.raises(TopologyError, match="not joined by an edge.*mesh prepare merges"):
        SurfaceModel.from_arrays(V, F, parametrize=False, use_cache=False)
    p = prepare(V, F, "scan")
    SurfaceModel.from_arrays(p.V, p.F, parametrize=False, use_cache=False)
    assert p.report["repair"]["merged_vertices"] >= len(cut) - 1
