"""Red team, session 14: inputs a careless operator, a clinic's odd export or a hostile
local user give the commands (meshes, configs, waypoint and touch CSVs). Each must end in
one line naming what is wrong and where, exit 2: no traceback, no hang, no memory
without bound, no silent wrong answer. Each test failed on the code before its fix."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshimp.cli import main
from tests.surfaces import grid_mesh

Float = np.ndarray


def _bump() -> tuple[Float, np.ndarray]:
    """A 10 cm disk-like patch in metres (a Gaussian bump), 722 faces."""
    t = np.linspace(-0.05, 0.05, 20)
    return grid_mesh(
        lambda u, v: np.stack([u, v, 0.02 * np.exp(-(u * u + v * v) / 0.002)], axis=-1), t, t
    )


def _obj(path: Path, V: Float, F: np.ndarray, prefix: bytes = b"") -> Path:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(V, float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(F).tolist()]
    path.write_bytes(prefix + ("\n".join(lines) + "\n").encode())
    return path


def _ply(path: Path, V: Float, faces: list[str]) -> Path:
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
        f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\n"
        "end_header\n"
    )
    rows = [f"{x!r} {y!r} {z!r}" for x, y, z in np.asarray(V, float).tolist()]
    path.write_text(head + "\n".join(rows + faces) + "\n")
    return path


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    """Run the real command line in this process: exit code and stderr (a traceback
    would propagate and fail the test)."""
    code = main(list(argv))
    return code, capsys.readouterr().err


def _cli_process(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """The command line in its own process: for what could hang or crash it."""
    return subprocess.run(
        [sys.executable, "-m", "meshimp", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "MESHIMP_CACHE_DIR": ""},
    )


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("meshimp"), err
    return lines[0]


@pytest.fixture
def bump(tmp_path: Path) -> Path:
    return _obj(tmp_path / "bump.obj", *_bump())


# ---- meshes: mesh prepare ------------------------------------------------------------


def test_prepare_of_an_all_degenerate_mesh_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every face of zero area (the vertices on one line): was a std::bad_alloc
    MemoryError traceback out of libigl once all faces were dropped."""
    V, F = _bump()
    V = np.column_stack([np.arange(len(V)) * 1e-3, np.zeros(len(V)), np.zeros(len(V))])
    src = _obj(tmp_path / "flat.obj", V, F)
    code, err = _cli(capsys, "mesh", "prepare", str(src), "--out", str(tmp_path / "o.obj"))
    line = _one_error_line(err)
    assert code == 2 and "flat.obj" in line and "degenerate" in line, line


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--roi-center", "nan", "0", "0.02", "--roi-radius", "0.03"], "--roi-center"),
        (["--roi-center", "0", "0", "0.02", "--roi-radius", "inf"], "--roi-radius"),
        (["--tolerance", "nan"], "--tolerance"),
        (["--max-hole", "nan"], "--max-hole"),
        (["--smooth", "-5"], "--smooth"),
        (["--smooth", "100000000"], "--smooth"),
        (["--edge", "0.001"], "--edge"),
    ],
)
def test_prepare_refuses_an_option_out_of_range_by_name(
    bump: Path, tmp_path: Path, flags: list[str], words: str
) -> None:
    """Before: a NaN ROI centre was an IndexError traceback; NaN tolerance and max-hole
    and a negative smoothing were accepted without a word (exit 0); 10^8 smoothing steps
    and a 1 um target edge (10^10 faces) ran for ever; an infinite radius was tried."""
    out = _cli_process("mesh", "prepare", str(bump), "--out", str(tmp_path / "o.obj"), *flags)
    line = _one_error_line(out.stderr)
    assert out.returncode == 2 and words in line, line
    assert not (tmp_path / "o.obj").exists()


def test_prepare_names_few_of_many_components_in_one_short_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A scan in a hundred pieces (200 triangles, some welded where they meet): the line
    listed every piece's area (a thousand characters)."""
    V, F = _bump()
    tiles = [(V[F[k]], np.arange(3) + 3 * i) for i, k in enumerate(range(0, 400, 2))]
    src = _obj(
        tmp_path / "pieces.obj",
        np.vstack([t[0] for t in tiles]),
        np.vstack([t[1] for t in tiles]),
    )
    code, err = _cli(capsys, "mesh", "prepare", str(src), "--out", str(tmp_path / "o.obj"))
    line = _one_error_line(err)
    assert code == 2 and "connected components" in line and len(line) < 400, line


# ---- meshes: reading (geometry/io.py) ----------------------------------------------


def _stl_with_count(path: Path, count: int, keep: float = 1.0) -> Path:
    V, F = _bump()
    data = trimesh.Trimesh(V, F, process=False).export(file_type="stl")
    assert isinstance(data, bytes)
    body = data[84 : 84 + int((len(data) - 84) * keep)]
    path.write_bytes(data[:80] + struct.pack("<I", count) + body)
    return path


@pytest.mark.parametrize(
    "count, keep, words",
    [
        (7220, 1.0, "declares 7220 triangles, the file holds room for 722"),
        (2**31, 1.0, f"declares {2**31} triangles"),
        (2**32 - 1, 1.0, f"declares {2**32 - 1} triangles"),
        (722, 0.5, "declares 722 triangles, the file holds room for 361"),
    ],
)
def test_a_truncated_binary_stl_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], count: int, keep: float, words: str
) -> None:
    """Was 'No module named charset_normalizer' (trimesh falls back to decoding the
    bytes as an ASCII STL)."""
    src = _stl_with_count(tmp_path / "scan.stl", count, keep)
    code, err = _cli(capsys, "mesh", "inspect", "--no-cache", str(src))
    line = _one_error_line(err)
    assert code == 2 and "scan.stl" in line and words in line, line


def test_a_whole_binary_stl_still_loads(tmp_path: Path) -> None:
    from meshimp.geometry.io import read_mesh

    V, F = read_mesh(_stl_with_count(tmp_path / "scan.stl", 722))
    assert (len(V), len(F)) == (400, 722)


@pytest.mark.parametrize(
    "name, content, words",
    [
        ("noise.stl", bytes(np.random.default_rng(0).integers(0, 256, 5000, np.uint8)), "room"),
        ("tiny.stl", b"\x00" * 40, "40 bytes, shorter than a binary STL's 84-byte header"),
        ("wide.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n".encode("utf-16"), "wide.obj:1"),
        ("noise.obj", b"v 0 0 0\nv 1 0 0\n" + bytes(range(128, 256)), "noise.obj:3"),
        ("noise.stl", b"solid x\nfacet \xff\xfe", "noise.stl:2"),
    ],
)
def test_a_mesh_file_that_is_not_a_mesh_says_what_it_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, content: bytes, words: str
) -> None:
    """Random bytes, a file shorter than a binary STL's header, an OBJ saved as UTF-16
    and one with binary garbage, an ASCII STL that is not text: all were 'No module named
    charset_normalizer'."""
    src = tmp_path / name
    src.write_bytes(content)
    code, err = _cli(capsys, "mesh", "inspect", "--no-cache", str(src))
    line = _one_error_line(err)
    assert code == 2 and words in line and "charset" not in line, line


def test_an_obj_face_past_the_vertices_names_its_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Was trimesh's 'index 404 is out of bounds for axis 0 with size 400': no face, no
    line."""
    V, F = _bump()
    src = _obj(tmp_path / "past.obj", V, np.vstack([F, [[0, 1, len(V) + 4]]]))
    code, err = _cli(capsys, "mesh", "inspect", "--no-cache", str(src))
    line = _one_error_line(err)
    # the face is the file's last line (vertices, then the faces), vertex 405 of 400
    assert code == 2 and f"past.obj:{len(V) + len(F) + 1}:" in line and "405" in line, line


def test_an_obj_face_before_the_first_vertex_names_its_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A relative (negative) index reaching before the first vertex: was trimesh's
    'index -500 is out of bounds'."""
    V, F = _bump()
    src = _obj(tmp_path / "before.obj", V, F)
    src.write_text(src.read_text() + "f -1 -2 -500\n")
    code, err = _cli(capsys, "mesh", "inspect", "--no-cache", str(src))
    line = _one_error_line(err)
    assert code == 2 and f"before.obj:{len(V) + len(F) + 1}:" in line and "-500" in line, line


def test_relative_indices_are_read_or_refused_never_misread(tmp_path: Path) -> None:
    """'f -3 -2 -1' means the last three vertices so far; trimesh counts back from the
    file's last vertex, which is the same only if no vertex follows the face (was read
    as other vertices without a word): read as OBJ means it, or, counting back past the
    first vertex, refused by line."""
    from meshimp.geometry.errors import MeshFileError
    from meshimp.geometry.io import read_mesh

    src = tmp_path / "rel.obj"
    src.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf -3 -1 -2\nf 1 2 3\n")
    V, F = read_mesh(src)
    np.testing.assert_array_equal(V[F[0]], [[1, 0, 0], [1, 1, 0], [0, 1, 0]])
    src.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 1 1 0\nf 2 4 3\n")
    V, F = read_mesh(src)
    np.testing.assert_array_equal(F, [[0, 1, 2], [1, 3, 2]])
    src.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -4 -2 -1\nv 1 1 0\nf 2 4 3\n")
    with pytest.raises(MeshFileError, match=r"rel.obj:4: face vertex -4 counts back past"):
        read_mesh(src)


def test_an_obj_with_a_byte_order_mark_loads(tmp_path: Path) -> None:
    """An OBJ with a UTF-8 byte-order mark (Windows exporters) lost its first vertex
    without a word, then failed on 'index 399 is out of bounds'."""
    from meshimp.geometry.io import read_mesh

    V, F = _bump()
    got, faces = read_mesh(_obj(tmp_path / "bom.obj", V, F, prefix=b"\xef\xbb\xbf"))
    np.testing.assert_array_equal(got[faces], V[F])


def test_an_obj_face_index_zero_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """OBJ indices start at 1; 'f 0 1 2' was read as a face the file never had and mesh
    prepare exited 0."""
    V, F = _bump()
    src = _obj(tmp_path / "zero.obj", V, F)
    src.write_text(src.read_text() + "f 0 1 2\n")
    code, err = _cli(capsys, "mesh", "prepare", str(src), "--out", str(tmp_path / "o.obj"))
    line = _one_error_line(err)
    assert code == 2 and f"zero.obj:{len(V) + len(F) + 1}:" in line and "from 1" in line, line


@pytest.mark.parametrize(
    "bad, words",
    [("v 1 2", "3 coordinates"), ("v 1 2 x", "'x'"), ("f 1 2", "3 vertices"), ("f 1 2 a", "'a'")],
)
def test_an_obj_line_short_or_not_numbers_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bad: str, words: str
) -> None:
    """'v 1 2' was 'shape (400, 2)' without its line; a face of two corners among
    triangles was dropped without a word."""
    V, F = _bump()
    text = _obj(tmp_path / "short.obj", V, F).read_text().splitlines()
    at = 7 if bad.startswith("v") else len(V) + 7
    text[at - 1] = bad
    (tmp_path / "short.obj").write_text("\n".join(text) + "\n")
    code, err = _cli(capsys, "mesh", "inspect", "--no-cache", str(tmp_path / "short.obj"))
    line = _one_error_line(err)
    assert code == 2 and f"short.obj:{at}:" in line and words in line, line


@pytest.mark.parametrize("kind", ["directory", "FIFO"])
def test_a_directory_named_like_a_mesh_is_not_called_missing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    """A directory or FIFO named x.obj was 'mesh file not found'."""
    src = tmp_path / "scan.obj"
    src.mkdir() if kind == "directory" else os.mkfifo(src)
    code, err = _cli(capsys, "mesh", "inspect", str(src))
    line = _one_error_line(err)
    assert code == 2 and "not found" not in line and f"a {kind}, not a regular file" in line


@pytest.mark.parametrize(
    "scale, units, hint",
    [(100.0, "m", "units: cm"), (1000.0, "m", "units: mm"), (1.0, "mm", "units: m")],
)
def test_a_mesh_read_in_the_wrong_units_is_told_the_right_ones(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], scale: float, units: str, hint: str
) -> None:
    """A 10 cm patch written in cm and read as m (extent 10 'm') was told 'probably in
    millimetres: declare units: mm', which then loads it as a 1 cm patch."""
    V, F = _bump()
    src = _obj(tmp_path / "cm.obj", V * scale, F)
    code, err = _cli(capsys, "mesh", "inspect", "--no-cache", "--units", units, str(src))
    line = _one_error_line(err)
    assert code == 2 and hint in line, line


# ---- waypoint CSVs (control/trajectory.py, through meshimp.build) -------------------


def _waypoints(tmp_path: Path, text: str | bytes) -> Path:
    p = tmp_path / "wp.csv"
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def _refused(tmp_path: Path, text: str | bytes) -> str:
    """The one-line ConfigError the service's build gives for this waypoint file."""
    from meshimp.build import trajectory
    from meshimp.schema import ConfigError, WaypointsConfig

    spec = WaypointsConfig(type="waypoints", file=_waypoints(tmp_path, text))
    with pytest.raises(ConfigError) as info:
        trajectory(spec, "control.modes.autonomous")
    message = str(info.value)
    assert "\n" not in message and "wp.csv" in message, message
    return message


@pytest.mark.parametrize(
    "text, where",
    [
        ("s1,s2,d\n0,0,-0.003\nnan,0,-0.003\n", "wp.csv:3"),
        ("s1,s2,d\n0,0,-0.003\n0,0,-0.003\n0,inf,-0.003\n", "wp.csv:4"),
        ("s1,s2,d\n0,0,-0.003\n1e300,0,-0.003\n", "wp.csv:3"),
        ("s1,s2,d\n0,0,-0.003\n100,0,-0.003\n", "wp.csv:3"),
        ("s1,s2,d\n0,0,-0.003,5\n", "wp.csv:2"),
        ("s1,s2,d\n1_0,0,-0.003\n", "wp.csv:2"),
    ],
)
def test_a_bad_waypoint_names_its_line(tmp_path: Path, text: str, where: str) -> None:
    """Before: NaN and inf were 'waypoints must be finite rows, got shape (2, 3)' (no
    line); s1 = 1e300 m or 100 m (no surface is that large) and a fourth value on a row
    were taken without a word; '1_0' read as 10 (Python's float, not CSV)."""
    message = _refused(tmp_path, text)
    assert where in message, message


@pytest.mark.parametrize(
    "text, words",
    [
        ("t,s1,s2,d\n1,0,0,-0.003\n0,0.01,0,-0.003\n", "['t']"),
        ("s1,s2,d,d\n0,0,-0.003,0.01\n", "d given twice"),
        ("s1;s2;d\n0;0;-0.003\n", "'s1;s2;d'"),
    ],
)
def test_a_waypoint_header_that_is_not_s1_s2_d_is_named(
    tmp_path: Path, text: str, words: str
) -> None:
    """A time column (the format has none: the speed sets the timing) and a column given
    twice were ignored without a word (the last d won); semicolons were 'missing columns'
    without what the header was."""
    message = _refused(tmp_path, text)
    assert words in message, message


@pytest.mark.parametrize(
    "text",
    [
        b"\xef\xbb\xbfs1,s2,d\n0,0,-0.003\n0.01,0,-0.003\n",  # Excel's UTF-8 export
        b"s1, s2, d\n0, 0, -0.003\n0.01, 0, -0.003\n",  # spaces after the commas
    ],
)
def test_waypoints_as_spreadsheets_write_them_load(tmp_path: Path, text: bytes) -> None:
    """Were 'missing columns ['s1']' (the BOM glued to s1) and ['d', 's2']."""
    from meshimp.control.trajectory import waypoints_csv

    path = _waypoints(tmp_path, text)
    np.testing.assert_array_equal(
        waypoints_csv(path, 0.02).W, [[0.0, 0.0, -0.003], [0.01, 0.0, -0.003]]
    )


@pytest.mark.parametrize(
    "text, words",
    [
        ("s1,s2,d\n" + "1" * 200_000 + ",0,0\n", "wp.csv:2"),  # was a _csv.Error traceback
        ("s1,s2,d\n0,0,0\n".encode("utf-16"), "wp.csv"),  # was 'utf-8' codec ... (no file)
        (bytes(range(256)) * 8, "wp.csv"),
    ],
)
def test_a_waypoint_file_that_is_not_text_is_one_line(
    tmp_path: Path, text: str | bytes, words: str
) -> None:
    assert words in _refused(tmp_path, text)


def test_a_huge_waypoint_file_is_refused_before_it_is_read(tmp_path: Path) -> None:
    """10^7 rows (160 MB) took 55 s and 5.4 GB to load; a sparse file of a gigabyte
    stands for it here (nothing written, nothing read)."""
    p = tmp_path / "wp.csv"
    with open(p, "wb") as fh:
        fh.write(b"s1,s2,d\n0,0,0\n")
        fh.truncate(1 << 30)
    from meshimp.build import trajectory
    from meshimp.schema import ConfigError, WaypointsConfig

    with pytest.raises(ConfigError, match=r"wp.csv: 1073741824 bytes, larger than"):
        trajectory(WaypointsConfig(type="waypoints", file=p), "control.modes.autonomous")


def test_too_many_waypoints_are_refused_by_count(tmp_path: Path) -> None:
    """Within the byte limit, rows beyond the count are refused at the line past it,
    without reading on."""
    from meshimp.control import trajectory

    rows = trajectory.MAX_WAYPOINTS + 1
    message = _refused(tmp_path, "s1,s2,d\n" + "0,0,0\n" * rows)
    assert f"wp.csv:{rows + 1}: more than {trajectory.MAX_WAYPOINTS}" in message, message


# ---- YAML configs (meshimp/schema.py) -------------------------------------------------


def _config(tmp_path: Path, extra: str) -> Path:
    from meshimp.config import path

    p = tmp_path / "c.yaml"
    p.write_text(
        f"robot: {{model: {path('robots/miro.xml')}}}\n"
        f"surface: {{mesh: {path('phantoms/torso.obj')}}}\n"
        "bus: {transport: inproc}\n" + extra
    )
    return p


def test_an_integer_of_thousands_of_digits_is_one_line(tmp_path: Path) -> None:
    """Was Python's ValueError (int_max_str_digits) as a traceback out of the loader."""
    from meshimp.schema import ConfigError, load

    p = _config(tmp_path, "control:\n  rate_hz: 1" + "0" * 5000 + "\n")
    with pytest.raises(ConfigError) as info:
        load(p)
    assert "c.yaml:5" in str(info.value) and "digits" in str(info.value), info.value


def test_a_base_60_number_is_refused_not_read_as_its_value(tmp_path: Path) -> None:
    """YAML 1.1 reads 50:00 as 3000 (sexagesimal) and 0:20 as 20: a time or ratio typed
    with a colon became another number without a word."""
    from meshimp.schema import ConfigError, load

    p = _config(tmp_path, "control:\n  rate_hz: 50:00\n")
    with pytest.raises(ConfigError, match=r"c.yaml:5: 50:00 .*base 60"):
        load(p)


# ---- register: touched points and the fit (geometry/register.py) ---------------------


def _touches(path: Path, P: Float) -> Path:
    path.write_text("x,y,z\n" + "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in P.tolist()))
    return path


def _on_bump(k: int = 12) -> Float:
    V, _ = _bump()
    return V[np.random.default_rng(0).choice(len(V), k, replace=False)] + [0.55, 0.0, 0.0]


INIT = ("--init", "0.55", "0", "0", "0", "0", "0")


@pytest.mark.parametrize(
    "content",
    [
        "x,y,z\n0.55,0,0\n".encode("utf-16"),
        bytes(range(256)) * 8,
        b"x,y,z\n" + b"1" * 200_000 + b",0,0\n",
    ],
)
def test_touches_that_are_not_text_are_one_line(
    bump: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes
) -> None:
    """Were UnicodeDecodeError and _csv.Error tracebacks."""
    points = tmp_path / "p.csv"
    points.write_bytes(content)
    code, err = _cli(capsys, "register", "--mesh", str(bump), "--points", str(points), *INIT)
    line = _one_error_line(err)
    assert code == 2 and "p.csv" in line, line


def test_touches_from_a_fifo_or_a_device_do_not_hang(bump: Path, tmp_path: Path) -> None:
    """A FIFO without a writer blocked the read for ever; /dev/zero read without end."""
    os.mkfifo(tmp_path / "fifo.csv")
    (tmp_path / "zero.csv").symlink_to("/dev/zero")
    for name in ("fifo.csv", "zero.csv"):
        out = _cli_process("register", "--mesh", str(bump), "--points", str(tmp_path / name), *INIT)
        line = _one_error_line(out.stderr)
        assert out.returncode == 2 and name in line and "regular file" in line, line


def test_a_huge_touch_file_is_refused(
    bump: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two million rows ran the fit for minutes; touches are placed by hand."""
    from meshimp.geometry import register

    p = tmp_path / "p.csv"
    p.write_text("x,y,z\n" + "0.55,0,0.001\n" * (register.MAX_POINTS + 1))
    code, err = _cli(capsys, "register", "--mesh", str(bump), "--points", str(p), *INIT)
    line = _one_error_line(err)
    assert code == 2 and f"more than {register.MAX_POINTS}" in line, line


def test_register_refuses_faces_past_the_vertices(
    tmp_path: Path,
) -> None:
    """A PLY face naming vertex 99999 of 400 crashed the process (SIGSEGV in libigl's
    tree); one naming -3 was read as the third from last."""
    V, F = _bump()
    faces = [f"3 {a} {b} {c}" for a, b, c in F.tolist()]
    points = _touches(tmp_path / "p.csv", _on_bump())
    for bad in ("3 0 1 99999", "3 0 1 -3"):
        mesh = _ply(tmp_path / "bad.ply", V, faces[:-1] + [bad])
        out = _cli_process("register", "--mesh", str(mesh), "--points", str(points), *INIT)
        line = _one_error_line(out.stderr)
        assert out.returncode == 2 and "bad.ply" in line and f"[{len(F) - 1}]" in line, line


@pytest.mark.parametrize(
    "scale, offset, init",
    [
        (1000.0, 0.0, INIT),  # touches written in mm
        (1.0, 1e6, INIT),  # a km away: every touch an outlier, rms nan
        (1.0, 0.0, ("--init", "1e308", "0", "0", "0", "0", "0")),  # an IndexError traceback
    ],
)
def test_a_fit_that_does_not_reach_the_surface_is_refused(
    bump: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    scale: float,
    offset: float,
    init: tuple[str, ...],
) -> None:
    """Touches in mm (or a guess a km off) were 'fitted' with exit 0: rms 45,724 mm
    (or nan) and a pose --write-config would have written."""
    points = _touches(tmp_path / "p.csv", _on_bump() * scale + offset)
    code, err = _cli(capsys, "register", "--mesh", str(bump), "--points", str(points), *init)
    line = _one_error_line(err)
    assert code == 2 and "--init" in line and "m" in line, line


def test_touches_off_the_surface_are_not_a_pose(
    bump: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A fit that left the touches far off the surface (RMS ~ 30 mm, every touch an
    inlier) exited 0, and --write-config wrote its pose."""
    P = _on_bump(12)
    P[:, 2] += np.random.default_rng(1).uniform(-0.05, 0.05, len(P))
    points = _touches(tmp_path / "p.csv", P)
    code, err = _cli(capsys, "register", "--mesh", str(bump), "--points", str(points), *INIT)
    assert code == 2, (code, err)
