"""A hostile file name (a newline, a carriage return, a terminal's escape sequence)
given to a command that reads or writes it: its error is one line naming the file
escaped (``shown``: its repr), never raw, so it can neither split nor forge a line of
the CLI's error or of the service's log, nor send a control sequence to a terminal."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshimp.cli import main
from meshimp.geometry.phantom import DEFAULT_PATH as PHANTOM
from tests.test_output_symlinks import STRANGER, _plant, _sticky, _stranger_file

HOSTILE = ["new\nline", "carriage\rreturn", "red\x1b[31mtext"]


def _one_escaped_line(text: str, path: Path, *words: str) -> None:
    """``text`` is one line of printable characters naming ``path`` escaped."""
    lines = text.strip().splitlines()  # (splits at \r too)
    assert len(lines) == 1 and "Traceback" not in text, text
    assert lines[0].isprintable(), lines[0]  # no \x1b reaches the terminal
    for w in (repr(str(path)), *words):
        assert w in lines[0], lines[0]


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], path: Path, *words: str) -> None:
    assert main(argv) == 2
    _one_escaped_line(capsys.readouterr().err, path, *words)


@pytest.fixture(params=HOSTILE, ids=["newline", "return", "escape"])
def bad(request: pytest.FixtureRequest) -> str:
    return str(request.param)


# a mesh prepare refuses, as (suffix, its bytes, None for no file, or "sphere": a closed
# surface 0.2 m across; the options; words of the error)
MESHES = {
    "missing": (".stl", None, [], "mesh file not found"),
    "unsupported": (".txt", b"x", [], "unsupported mesh format"),
    "unreadable": (".ply", b"garbage\x00\x01", [], "cannot read as PLY"),
    "units": (".stl", "sphere", ["--units", "mm"], "declare units: m"),  # (0.2 mm across)
    "closed": (".stl", "sphere", [], "closed surface"),  # (prepare needs a region of interest)
}


@pytest.mark.parametrize("case", MESHES)
def test_a_mesh_refused(
    tmp_path: Path, bad: str, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    suffix, content, options, words = MESHES[case]
    mesh = tmp_path / f"{bad}{suffix}"
    if content == "sphere":
        trimesh.creation.icosphere(subdivisions=2, radius=0.1).export(mesh)
    elif isinstance(content, bytes):
        mesh.write_bytes(content)
    argv = ["mesh", "prepare", str(mesh), *options, "--out", str(tmp_path / "o.stl")]
    _refused(capsys, argv, mesh, words)


def test_prepare_output_format(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{bad}.txt"
    _refused(capsys, ["mesh", "prepare", str(PHANTOM), "--out", str(out)], out, "output format")


# -- register: geometry.register and the config it writes ---------------------------------

INIT = ["--init", *"000000"]


def test_register_mesh_not_found(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    mesh = tmp_path / f"{bad}.obj"
    points = tmp_path / "p.csv"
    points.write_text("x,y,z\n")
    _refused(
        capsys, ["register", "--mesh", str(mesh), "--points", str(points), *INIT], mesh, "not found"
    )


def test_register_points_not_found(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    points = tmp_path / f"{bad}.csv"
    _refused(capsys, ["register", "--points", str(points), *INIT], points, "cannot read points")


def test_register_points_without_their_header(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    points = tmp_path / f"{bad}.csv"
    points.write_text("a,b,c\n")
    _refused(capsys, ["register", "--points", str(points), *INIT], points, ":1: the header")


# a config register --write-config refuses, as (its text, words of the error); PyYAML's own
# message spans lines (the problem, its mark, the line quoted)
CONFIGS = {
    "no surface": ("robot: {}\n", ["no 'surface' section"]),
    "not YAML": ("surface: [\n  a: b\n", ["not YAML", "line 3, column 1"]),
}


@pytest.mark.parametrize("case", CONFIGS)
def test_register_config_refused(
    tmp_path: Path, bad: str, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    text, words = CONFIGS[case]
    points = tmp_path / "p.csv"
    points.write_text("x,y,z\n")
    config = tmp_path / f"{bad}.yaml"
    config.write_text(text)
    argv = ["register", "--points", str(points), *INIT, "--write-config", str(config)]
    _refused(capsys, argv, config, *words)
    assert config.read_text() == text


# -- output paths: geometry.io's symlink and sticky-directory rules ------------------------


def test_a_strangers_symlink_with_a_hostile_name_higher_up_the_path(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """A directory of the output path is another user's symlink in /tmp whose name holds
    the control characters: the refusal names that symlink escaped."""
    target = tmp_path / "etc"
    target.mkdir()
    link = _plant(_sticky(tmp_path / "shared") / bad, target)
    out = link / "x.json"
    _refused(capsys, ["config", "schema", "--out", str(out)], link, "follows the symlink")
    assert list(target.iterdir()) == []


def test_a_strangers_file_in_a_sticky_directory_with_a_hostile_name(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    shared = _sticky(tmp_path / bad)
    planted = _stranger_file(shared, "x.json")
    _refused(capsys, ["config", "schema", "--out", str(planted)], shared, str(STRANGER))


def test_ctl_no_service_at_a_hostile_socket(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    sock = tmp_path / f"{bad}.sock"
    _refused(capsys, ["ctl", "--socket", str(sock), "status"], sock, "no service at")


# -- what a command prints when it succeeds ------------------------------------------------


def _summary_names(capsys: pytest.CaptureFixture[str], argv: list[str], *paths: Path) -> None:
    """The command succeeds; its summary names each of ``paths`` escaped, in lines of
    printable characters."""
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert all(line.isprintable() for line in out.splitlines()), out
    for path in paths:
        assert repr(str(path)) in out, out


def test_mesh_inspect_names_the_mesh_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    mesh = tmp_path / f"{bad}.obj"
    shutil.copy(PHANTOM, mesh)
    _summary_names(capsys, ["mesh", "inspect", str(mesh)], mesh)


def test_mesh_prepare_names_its_output_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{bad}.stl"
    _summary_names(capsys, ["mesh", "prepare", str(PHANTOM), "--out", str(out)], out)
    assert out.stat().st_size > 0


def test_config_schema_names_its_output_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{bad}.json"
    _summary_names(capsys, ["config", "schema", "--out", str(out)], out)


def test_register_names_its_files_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Touches exactly on the phantom where it is (the pose: the identity)."""
    from meshimp.geometry.io import read_mesh

    V, _ = read_mesh(PHANTOM)
    touched = V[np.random.default_rng(0).choice(len(V), 30, replace=False)]
    points = tmp_path / f"{bad}.csv"
    points.write_text("x,y,z\n" + "".join(f"{x},{y},{z}\n" for x, y, z in touched))
    config = tmp_path / f"{bad}.yaml"
    config.write_text("surface:\n  position: [0, 0, 0]\n  rpy: [0, 0, 0]\n")
    argv = ["register", "--points", str(points), *INIT, "--write-config", str(config)]
    _summary_names(capsys, argv, points, config)


# -- the caches' warnings (the service's log) ----------------------------------------------


def _one_warning(caplog: pytest.LogCaptureFixture, path: Path, *words: str) -> None:
    records = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(records) == 1, [r.getMessage() for r in records]
    _one_escaped_line(records[0].getMessage(), path, *words)


def test_an_untrusted_cache_directory(
    tmp_path: Path, bad: str, caplog: pytest.LogCaptureFixture
) -> None:
    from meshimp.geometry import cache

    directory = tmp_path / bad
    directory.mkdir()
    directory.chmod(0o777)
    assert cache.load(directory, "0" * 64) is None
    _one_warning(caplog, directory, "not used", "writable by others")


def test_a_symlink_for_a_cache_entry(
    tmp_path: Path, bad: str, caplog: pytest.LogCaptureFixture
) -> None:
    from meshimp.geometry import cache

    directory = tmp_path / bad
    directory.mkdir(mode=0o755)
    digest = "1" * 64
    (directory / f"{digest}.npz").symlink_to(tmp_path / "elsewhere.npz")
    np.savez(tmp_path / "elsewhere.npz", a=np.zeros(1))
    assert cache.load(directory, digest) is None
    _one_warning(caplog, directory / f"{digest}.npz", "ignoring cache entry", "symlink")


def test_an_untrusted_kernel_cache_named_by_the_environment(
    tmp_path: Path, bad: str, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from meshimp.geometry import kernel_cache

    root = tmp_path / bad
    root.mkdir()
    root.chmod(0o777)
    monkeypatch.setenv("MESHIMP_CACHE_DIR", str(root))
    assert kernel_cache.configure() is None
    _one_warning(caplog, root, "kernel cache", "not used")
