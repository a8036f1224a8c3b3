"""Red team, session 18: mesh files other tools write that the reader took without a
word and turned into another surface (a concave polygon fanned into a fold, a PLY's
fractional index cut to an integer, rows past its header's count or faces of two
corners dropped), or refused in words that name nothing (trimesh's "PLY is unexpected
length!", numpy's "cannot reshape array"). Each must end in one line naming the file
and the face, line or header field, exit 2. Each test failed on the code before its
fix."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from meshimp.cli import main

Float = np.ndarray

N = 10  # cells a side of the test patch


def _bump() -> tuple[Float, np.ndarray]:
    """A 10 cm patch in metres (a Gaussian bump) on an (N + 1)^2 grid, and the grid's
    vertex ids (N + 1, N + 1)."""
    t = np.linspace(-0.05, 0.05, N + 1)
    U, W = np.meshgrid(t, t, indexing="ij")
    V = np.stack([U, W, 0.02 * np.exp(-(U * U + W * W) / 0.002)], axis=-1).reshape(-1, 3)
    return V, np.arange((N + 1) ** 2).reshape(N + 1, N + 1)


def _quad(ids: np.ndarray, i: int, j: int) -> list[int]:
    return [int(ids[i, j]), int(ids[i + 1, j]), int(ids[i + 1, j + 1]), int(ids[i, j + 1])]


def _with_l(ids: np.ndarray) -> list[list[int]]:
    """The patch as quads, cells (0, 0), (1, 0) and (0, 1) one L-shaped 8-gon instead,
    listed from a corner its fan cannot start at: the fan's first triangle (2,1) (1,1)
    (1, 2) lies on cell (1, 1), outside the L, facing the other way; every edge still
    joins at most two faces, so nothing downstream sees it."""
    polygons = [
        _quad(ids, i, j)
        for i in range(N)
        for j in range(N)
        if (i, j) not in ((0, 0), (1, 0), (0, 1))
    ]
    corners = [(2, 1), (1, 1), (1, 2), (0, 2), (0, 1), (0, 0), (1, 0), (2, 0)]
    return [*polygons, [int(ids[c]) for c in corners]]


def _triangles(ids: np.ndarray) -> list[list[int]]:
    out = []
    for i in range(N):
        for j in range(N):
            a, b, c, d = _quad(ids, i, j)
            out += [[a, b, c], [a, c, d]]
    return out


def _obj(path: Path, V: Float, faces: list[list[int]]) -> Path:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
    lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _ply_ascii(
    path: Path, V: Float, faces: list[list[float]], declared: int | None = None, index="int"
) -> Path:
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(faces) if declared is None else declared}\n"
        f"property list uchar {index} vertex_indices\nend_header\n"
    )
    rows = [f"{x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
    rows += [" ".join(str(v) for v in [len(f), *f]) for f in faces]
    path.write_text(head + "\n".join(rows) + "\n")
    return path


def _ply_binary(
    path: Path, V: Float, faces: list[list[float]], index: str = "int", fmt: str = "<"
) -> Path:
    kind = {"<": "binary_little_endian", ">": "binary_big_endian"}[fmt]
    code = {"int": "i", "float": "f", "uint": "I"}[index]
    head = (
        f"ply\nformat {kind} 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(faces)}\nproperty list uchar {index} "
        "vertex_indices\nend_header\n"
    ).encode()
    body = b"".join(struct.pack(f"{fmt}3f", *v) for v in V.tolist())
    body += b"".join(struct.pack(f"{fmt}B{len(f)}{code}", len(f), *f) for f in faces)
    path.write_bytes(head + body)
    return path


def _refused(capsys: pytest.CaptureFixture[str], path: Path, *words: str) -> str:
    """``mesh inspect`` of ``path``: exit 2, one line on stderr naming the file and
    each of ``words``; the line."""
    code = main(["mesh", "inspect", str(path), "--no-cache", "--no-parametrize"])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert str(path) in lines[0], err
    for word in words:
        assert word in lines[0], err
    return lines[0]


def _taken(capsys: pytest.CaptureFixture[str], path: Path) -> str:
    code = main(["mesh", "inspect", str(path), "--no-cache", "--no-parametrize"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


# -- polygons ----------------------------------------------------------------------------


def test_a_concave_obj_polygon_is_refused_by_line_not_fanned_into_a_fold(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    V, ids = _bump()
    faces = _with_l(ids)
    path = _obj(tmp_path / "l.obj", V, faces)
    line = len(V) + len(faces)  # (the L is the last face line)
    _refused(capsys, path, f":{line}:", "8 corners")


def test_a_concave_ply_polygon_is_refused_by_face(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    V, ids = _bump()
    faces = _with_l(ids)
    path = _ply_ascii(tmp_path / "l.ply", V, faces)
    _refused(capsys, path, f"face {len(faces) - 1}", "8 corners")


def test_convex_polygons_and_curved_quads_are_still_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Quads of a curved patch are not flat, and an n-gon of a convex outline is fanned
    right from any corner: all read, the ones a fan folds only refused."""
    V, ids = _bump()
    quads = [_quad(ids, i, j) for i in range(N) for j in range(N)]
    assert "faces           200" in _taken(capsys, _obj(tmp_path / "q.obj", V, quads))
    assert "faces           200" in _taken(capsys, _ply_ascii(tmp_path / "q.ply", V, quads))
    assert "faces           200" in _taken(capsys, _ply_binary(tmp_path / "q.ply", V, quads))
    # cells (0, 0) and (1, 0) as one hexagon, from each of its corners
    hexagon = [int(ids[c]) for c in ((0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (0, 1))]
    rest = [q for q in quads if q not in (_quad(ids, 0, 0), _quad(ids, 1, 0))]
    for k in range(6):
        path = _obj(tmp_path / f"h{k}.obj", V, [*rest, hexagon[k:] + hexagon[:k]])
        assert "faces           200" in _taken(capsys, path)


def test_a_polygon_whose_fan_folds_only_a_sliver_is_the_slivers_case_not_a_fold(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A rim quad with a corner added on its outer edge, rounded 1e-7 m to the inside
    (an exporter's six decimals do that about half the time): its fan turns a sliver of
    no area over. That is no other surface: named as the sliver it is, which mesh
    prepare collapses (red team helper-68: the fold check refused it, where mesh
    prepare repaired it before)."""
    V, ids = _bump()
    a, b, c, d = _quad(ids, 0, 0)  # (a-b on the rim: j = 0)
    inward = (V[c] + V[d]) / 2 - (V[a] + V[b]) / 2
    m = (V[a] + V[b]) / 2 + 1e-7 * inward / np.linalg.norm(inward)
    quads = [_quad(ids, i, j) for i in range(N) for j in range(N) if (i, j) != (0, 0)]
    W = np.vstack([V, m])
    path = _obj(tmp_path / "p.obj", W, [[a, len(V), b, c, d], *quads])
    assert "fold over" not in _refused(capsys, path, "sliver", "mesh prepare collapses")
    out = tmp_path / "out.obj"
    assert main(["mesh", "prepare", str(path), "--out", str(out)]) == 0, capsys.readouterr().err


def test_a_binary_ply_of_quads_with_a_colour_per_face_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """MeshLab writes a colour per face; on quads trimesh's forced copy of the mesh
    spread the quads' colours over their triangles and failed ('shapes (..., 200) and
    (100, 4) are not aligned'): refused, a valid scan (red team helper-68). Fails
    before."""
    V, ids = _bump()
    quads = [_quad(ids, i, j) for i in range(N) for j in range(N)]
    head = (
        f"ply\nformat binary_little_endian 1.0\ncomment Exported by MeshLab\nelement vertex "
        f"{len(V)}\nproperty float x\nproperty float y\nproperty float z\nelement face "
        f"{len(quads)}\nproperty list uchar int vertex_indices\nproperty uchar red\n"
        "property uchar green\nproperty uchar blue\nend_header\n"
    ).encode()
    body = b"".join(struct.pack("<3f", *v) for v in V.tolist())
    body += b"".join(struct.pack("<B4i3B", 4, *q, 200, 120, 90) for q in quads)
    path = tmp_path / "coloured.ply"
    path.write_bytes(head + body)
    assert f"faces           {2 * len(quads)}" in _taken(capsys, path)


# -- PLY faces ---------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [False, True])
def test_a_fractional_ply_vertex_index_is_refused_not_cut(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], binary: bool
) -> None:
    V, ids = _bump()
    faces: list[list[float]] = [[float(i) for i in f] for f in _triangles(ids)]
    faces[7][1] += 0.5  # (trimesh made it the vertex below: another face)
    write = _ply_binary if binary else _ply_ascii
    path = write(tmp_path / "frac.ply", V, faces, index="float")
    _refused(capsys, path, "face 7", "not an integer")


def test_integral_float_ply_indices_are_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    V, ids = _bump()
    faces = [[float(i) for i in f] for f in _triangles(ids)]
    assert "faces           200" in _taken(
        capsys, _ply_ascii(tmp_path / "f.ply", V, faces, index="float")
    )


@pytest.mark.parametrize("corners", [0, 1, 2])
def test_a_ply_face_of_fewer_than_three_corners_is_refused_not_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], corners: int
) -> None:
    V, ids = _bump()
    faces: list[list[float]] = list(_triangles(ids))
    faces.insert(5, [0, 1][:corners] if corners < 2 else [12, 13])
    path = _ply_ascii(tmp_path / "short.ply", V, faces)
    _refused(capsys, path, "face 5", f"{corners} corners")


def test_ascii_ply_rows_past_the_header_count_are_refused_not_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A header that declares 150 faces of 200: trimesh read the first 150 and left the
    rest, a hole in the surface, without a word."""
    V, ids = _bump()
    path = _ply_ascii(tmp_path / "more.ply", V, _triangles(ids), declared=150)
    _refused(capsys, path, "150", "rows")


def test_ascii_ply_with_blank_lines_after_its_rows_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    V, ids = _bump()
    path = _ply_ascii(tmp_path / "blank.ply", V, _triangles(ids))
    path.write_text(path.read_text() + "\n\n")
    assert "faces           200" in _taken(capsys, path)


@pytest.mark.parametrize(
    ("row", "what"),
    [("0.01 0.02", "2 values"), ("0.01 abc 0.02", "'abc' is not a number")],
)
def test_an_ascii_ply_row_trimesh_fails_on_names_its_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], row: str, what: str
) -> None:
    """trimesh said "setting an array element with a sequence" or "could not be read to
    its end", naming no row."""
    V, ids = _bump()
    path = _ply_ascii(tmp_path / "row.ply", V, _triangles(ids))
    lines = path.read_text().split("\n")
    lines[9 + 6] = row  # (9 header lines: vertex 6 on line 16)
    path.write_text("\n".join(lines))
    _refused(capsys, path, ":16:", "vertex 6", what)


def test_a_binary_ply_of_triangles_and_quads_says_what_it_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """trimesh reads a binary PLY's faces only if each has the first one's corners; it
    said "PLY is unexpected length!", the same as for a file cut short."""
    V, ids = _bump()
    tris = _triangles(ids)
    faces: list[list[float]] = [*tris[2:], [int(i) for i in _quad(ids, 0, 0)]]
    faces = [faces[-1], *faces[:-1]]
    path = _ply_binary(tmp_path / "mixed.ply", V, faces)
    _refused(capsys, path, "face 1", "3 corners", "4")


def test_a_binary_ply_cut_short_names_its_size(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    V, ids = _bump()
    path = _ply_binary(tmp_path / "cut.ply", V, _triangles(ids))
    path.write_bytes(path.read_bytes()[:-7])
    _refused(capsys, path, "bytes")


def test_a_ply_format_no_reader_knows_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """trimesh read 'binary_middle_endian' (or any word but ascii and big-endian) as
    little-endian."""
    V, ids = _bump()
    path = _ply_binary(tmp_path / "fmt.ply", V, _triangles(ids), fmt=">")
    path.write_bytes(path.read_bytes().replace(b"binary_big_endian", b"binary_bigendian"))
    _refused(capsys, path, ":2:", "binary_bigendian")


def test_a_ply_element_of_a_negative_count_is_refused_by_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """trimesh took 'element vertex -5' for a count, and the bytes then for faces."""
    V, ids = _bump()
    path = _ply_binary(tmp_path / "neg.ply", V, _triangles(ids))
    path.write_bytes(path.read_bytes().replace(f"vertex {len(V)}".encode(), b"vertex -5"))
    _refused(capsys, path, ":3:", "-5")


# -- ASCII STL ---------------------------------------------------------------------------


def _stl_ascii(path: Path, V: Float, faces: list[list[int]]) -> Path:
    out = ["solid patch"]
    for f in faces:
        out += [" facet normal 0 0 1", "  outer loop"]
        out += [f"   vertex {x!r} {y!r} {z!r}" for x, y, z in V[f].tolist()]
        out += ["  endloop", " endfacet"]
    path.write_text("\n".join([*out, "endsolid patch"]) + "\n")
    return path


@pytest.mark.parametrize(
    ("edit", "where", "what"),
    [  # (line 9 is facet 2's 'facet normal', line 11 its first vertex)
        (lambda ls: ls.pop(10), ":9:", "2 vertices"),
        (lambda ls: ls.insert(10, "   vertex 0 0 0"), ":9:", "4 vertices"),
        (lambda ls: ls.__setitem__(10, "   vertex 0.01 0x10 0"), ":11:", "'0x10'"),
        (lambda ls: ls.__setitem__(10, "   vertex 0.01 0.02"), ":11:", "3 coordinates"),
        # a vertex moved from facet 3 to facet 2: as many in all, each triangle after
        # facet 2 read from the corners of two (trimesh counts them in threes)
        (lambda ls: ls.insert(10, ls.pop(18)), ":9:", "4 vertices"),
        # a number moved from a vertex line to the one before it, as many in all
        (
            lambda ls: (ls.__setitem__(10, ls[10] + " 0.01"), ls.__setitem__(11, "   vertex 1 2")),
            ":11:",
            "got 4",
        ),
    ],
)
def test_a_broken_ascii_stl_facet_names_its_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit, where: str, what: str
) -> None:
    V, ids = _bump()
    path = _stl_ascii(tmp_path / "a.stl", V, _triangles(ids))
    lines = path.read_text().splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n")
    _refused(capsys, path, where, what)


@pytest.mark.parametrize("name", ["VERTEX scan endloop", "patch vertex 3"])
def test_an_ascii_stl_in_capitals_with_tabs_crlf_and_any_solid_name_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    """Exporters write the keywords in capitals, indent with tabs, end lines with CRLF,
    and name the solid anything: a name holding "vertex" was refused as unmatched data
    (trimesh splits a solid at each "vertex", its name's too; red team helper-68).
    Fails before."""
    V, ids = _bump()
    faces = _triangles(ids)
    text = _stl_ascii(tmp_path / "a.stl", V, faces).read_text()
    text = text.replace("solid patch", f"solid {name}").upper().replace(" ", "\t")
    path = tmp_path / "caps.stl"
    path.write_bytes(text.replace("\n", "\r\n").encode())
    assert f"faces           {len(faces)}" in _taken(capsys, path)


# -- owned elsewhere ---------------------------------------------------------------------


def test_mesh_prepare_of_one_triangle_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """prepare's "before" curvature of a mesh the fit cannot start on raised a
    ValueError out of differential.fill_from_neighbours (mesh inspect refused it by
    name): now refused naming the mesh (prepare.surface_stats)."""
    path = tmp_path / "one.obj"
    path.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n")
    code = main(["mesh", "prepare", str(path), "--out", str(tmp_path / "out.obj")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1, err


# -- register --write-config --------------------------------------------------------------


@pytest.mark.parametrize(
    ("declared", "given"), [("  units: cm\n", "mm"), ("", "mm"), ("  units: mm\n", "cm")]
)
def test_register_refuses_a_config_whose_mesh_units_are_not_the_fits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], declared: str, given: str
) -> None:
    """The pose fitted to the mesh read in --units was written into a config that reads
    its mesh in other units: a 20 cm patch in mm is 2 m in cm, a size the config takes,
    so the service ran with the fitted pose on a surface ten times too large. Refused
    before the fit, the config as it was."""
    V, ids = _bump()
    mesh = _obj(tmp_path / "mm.obj", V * 2e3, _triangles(ids))  # (a 20 cm patch in mm)
    config = tmp_path / "site.yaml"
    text = f"surface:\n  mesh: {mesh}\n{declared}  position: [0, 0, 0]\n"
    config.write_text(text)
    points = tmp_path / "p.csv"
    points.write_text("x,y,z\n" + "0.5,0,0.1\n" * 6)
    argv = ["register", "--mesh", str(mesh), "--units", given, "--points", str(points)]
    argv += ["--init", *"000000", "--write-config", str(config)]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(config) in lines[0] and "surface.units" in lines[0], err
    assert f"--units {given}" in lines[0], err
    assert config.read_text() == text


def _config(tmp_path: Path, mesh: Path) -> Path:
    """The shipped hands-on config with its mesh ``mesh`` and a key of its own."""
    from meshimp.bridge.udp import write_key
    from meshimp.config import path as shipped

    key = tmp_path / "udp.key"
    write_key(key)
    text = shipped("hands_on.yaml").read_text()
    text = text.replace("phantoms/torso.obj", str(mesh))
    text = text.replace("robots/miro.xml", str(shipped("robots/miro.xml")))
    text = text.replace("~/.config/meshimp/udp.key", str(key))
    config = tmp_path / "far.yaml"
    config.write_text(text)
    return config


def test_config_check_refuses_a_surface_out_of_the_arms_reach(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A mesh in a scanner's frame 1 km off its origin: only surface.position was held
    to the reach (3 m), so config check OK'd it and run pulled the probe towards it at
    the torque limits. Fails before 5f33def (build._out_of_reach)."""
    V, ids = _bump()
    mesh = _obj(tmp_path / "far.obj", V + [1e3, 0.0, 0.0], _triangles(ids))
    code = main(["config", "check", str(_config(tmp_path, mesh))])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "surface: " in err and "beyond the tool's reach" in err, err


def test_a_coarse_surface_within_reach_between_its_far_corners_is_taken() -> None:
    """Two triangles 6 m square 0.3 m above MIRO's first joint: every vertex 4.25 m away,
    the faces within reach (red team helper-68: the check looked at vertices only and
    refused it); 500 m along x, refused."""
    from types import SimpleNamespace

    from meshimp.build import _out_of_reach
    from meshimp.control.robot import RobotModel

    robot = RobotModel(Path(__file__).resolve().parent.parent / "config" / "robots" / "miro.xml")
    V = np.array([[-3.0, -3.0, 0.4], [3.0, -3.0, 0.4], [3.0, 3.0, 0.4], [-3.0, 3.0, 0.4]])
    patch = SimpleNamespace(V=V, F=np.array([[0, 1, 2], [0, 2, 3]]))
    assert _out_of_reach(patch, np.eye(4), robot) == []  # type: ignore[arg-type]
    far = np.eye(4)
    far[0, 3] = 500.0
    (line,) = _out_of_reach(patch, far, robot)  # type: ignore[arg-type]
    assert line.startswith("surface: ") and "beyond the tool's reach" in line, line


@pytest.mark.parametrize("init", [["nan", *"00000"], [*"00000", "inf"], [*"000", "1e300", *"00"]])
def test_register_names_an_initial_guess_that_is_no_pose(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], init: list[str]
) -> None:
    """--init nan said "points and initial pose must be finite" (the touches were, and
    which of the six not); an angle of 1e300 degrees is no guess (a rotation of
    whatever sin and cos make of it)."""
    points = tmp_path / "p.csv"
    points.write_text("x,y,z\n" + "0.5,0,0.1\n" * 6)
    code = main(["register", "--points", str(points), "--init", *init])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--init" in lines[0] and "finite" in lines[0], err
