"""Red team, session 14 (late): the mesh reader's new checks and register's new refusal
attacked as a scanner's export and a careless operator would. Each test failed on the
code before its fix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from meshimp.geometry.errors import MeshFileError
from meshimp.geometry.io import read_mesh
from tests.surfaces import grid_mesh


def _bump() -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(-0.05, 0.05, 12)
    return grid_mesh(
        lambda u, v: np.stack([u, v, 0.02 * np.exp(-(u * u + v * v) / 0.002)], axis=-1), t, t
    )


def _obj(path: Path, v: str, f: str) -> Path:
    """The bump as an OBJ, each vertex and face line formatted by ``v`` and ``f``."""
    V, F = _bump()
    lines = [v.format(*p) for p in np.asarray(V, float).tolist()]
    lines += [f.format(*(i + 1 for i in t)) for t in np.asarray(F).tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize(
    ("v", "f"),
    [
        ("v\t{!r}\t{!r}\t{!r}", "f\t{}\t{}\t{}"),  # tabs between values: read as no mesh
        ("v {!r} {!r} {!r} # scan", "f {} {} {} # tri"),  # a comment after the values
        ("v {!r} {!r} {!r}", "f {} {} {}  # 0 -1"),  # a comment holding what looks a defect
    ],
    ids=["tabs", "comment", "comment-0"],
)
def test_an_obj_with_tabs_or_comments_after_values_is_read(tmp_path: Path, v: str, f: str) -> None:
    """Legal OBJ (whitespace is any blank; '#' starts a comment anywhere): tabs gave
    'empty mesh (0 vertices, 0 faces)' (trimesh reads no 'v\\t' line), a comment after a
    face's indices "face vertex '#' is not a vertex index" (trimesh fails on it)."""
    V, F = _bump()
    V2, F2 = read_mesh(_obj(tmp_path / "m.obj", v, f))
    np.testing.assert_allclose(V2, V)
    np.testing.assert_array_equal(F2, F)


def test_an_ascii_stl_without_endsolid_is_named(tmp_path: Path) -> None:
    """An ASCII STL whose 'endsolid' is missing (cut short, or an exporter that forgot
    it): trimesh reads no facet, and the error said 'empty mesh (0 vertices, 0 faces)'
    of a file that holds facets. Now it says what is missing, with the last line."""
    facet = (
        "facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 0.1 0 0\nvertex 0 0.1 0\n"
        "endloop\nendfacet\n"
    )
    p = tmp_path / "s.stl"
    p.write_text("solid x\n" + facet * 2)
    with pytest.raises(MeshFileError, match=r"s\.stl:15: .*'endsolid'"):
        read_mesh(p)


def test_relative_indices_interleaved_with_vertices_are_read(tmp_path: Path) -> None:
    """Legal OBJ: each face's three vertices, then 'f -3 -2 -1'. Refused ('counts back
    from this line, and vertices follow it: not read'), trimesh counting them from the
    file's end; now each is counted back from its line."""
    V, F = _bump()
    lines = []
    for t in np.asarray(F).tolist():
        lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in V[t].tolist()] + ["f -3 -2 -1"]
    p = tmp_path / "rel.obj"
    p.write_text("\n".join(lines) + "\n")
    V2, F2 = read_mesh(p)
    assert len(F2) == len(F)
    np.testing.assert_allclose(V2[F2], V[F])


@pytest.mark.parametrize("rows", [0, 3])
def test_too_few_touches_name_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rows: int
) -> None:
    """A touches CSV of fewer than six rows said '3 points; a pose needs at least 6
    touches', naming no file (the one error of register's that named none)."""
    from meshimp.cli import main

    p = tmp_path / "few.csv"
    p.write_text("x,y,z\n" + "".join(f"0.5,{0.01 * i},0.1\n" for i in range(rows)))
    assert main(["register", "--points", str(p), "--init", "0.55", "0", "0", "0", "0", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "few.csv" in err and "at least 6" in err, err


def test_an_obj_with_cr_line_ends_is_read(tmp_path: Path) -> None:
    """Lines ended by CR alone (classic Mac OS; a touches CSV's are read so): 'cannot
    read as OBJ: string or file could not be read to its end', naming no line."""
    V, F = _bump()
    p = _obj(tmp_path / "m.obj", "v {!r} {!r} {!r}", "f {} {} {}")
    p.write_bytes(p.read_bytes().replace(b"\n", b"\r"))
    V2, F2 = read_mesh(p)
    np.testing.assert_allclose(V2, V)
    np.testing.assert_array_equal(F2, F)


def test_write_config_keeps_a_crlf_configs_line_ends(tmp_path: Path) -> None:
    """A config saved on Windows (CRLF): --write-config rewrote every line of it with LF,
    where write_pose keeps every other line as it is."""
    from meshimp.cli.register import write_pose

    text = "# c\r\nsurface:\r\n  mesh: x.obj\r\n  position: [0, 0, 0]  # m\r\n"
    text += "  rpy: [0, 0, 0]\r\nb: 1\r\n"
    p = tmp_path / "c.yaml"
    p.write_bytes(text.encode())
    write_pose(p, [0.5, 0.0, 0.1], [0.0, 0.1, 0.0])
    out = p.read_bytes().decode()
    assert out.count("\r\n") == 6 and out.count("\n") == 6, repr(out)
    assert "position: [0.500000, 0.000000, 0.100000]   # m\r\n" in out, repr(out)
