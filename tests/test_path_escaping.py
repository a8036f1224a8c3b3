"""A hostile file name (a newline, a carriage return, a terminal's escape sequence)
given to a command that reads or writes it: its error is one line naming the file
escaped (``shown``: its repr), never raw, so it can neither split nor forge a line of
the CLI's error or of the service's log, nor send a control sequence to a terminal."""

from __future__ import annotations

import logging
import os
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


def _refused(
    capsys: pytest.CaptureFixture[str], argv: list[str], path: Path, *words: str, code: int = 2
) -> None:
    assert main(argv) == code
    _one_escaped_line(capsys.readouterr().err, path, *words)


@pytest.fixture(params=HOSTILE, ids=["newline", "return", "escape"])
def bad(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def _sphere(path: Path, flipped: int = 0) -> Path:
    """A closed surface 0.2 m across at ``path``, its first ``flipped`` faces wound the
    other way (a repair to note)."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    sphere.faces[:flipped] = sphere.faces[:flipped, ::-1]
    sphere.export(path)
    return path


# a mesh prepare and inspect refuse, as (suffix, its bytes, None for no file, or "sphere":
# ``_sphere``; the options; words of the error)
MESHES = {
    "missing": (".stl", None, [], "mesh file not found"),
    "unsupported": (".txt", b"x", [], "unsupported mesh format"),
    "unreadable": (".ply", b"garbage\x00\x01", [], "cannot read as PLY"),
    "units": (".stl", "sphere", ["--units", "mm"], "declare units: m"),  # (0.2 mm across)
    "closed": (".stl", "sphere", [], "closed surface"),  # (prepare needs a region of interest)
}


@pytest.mark.parametrize("command", ["prepare", "inspect"])
@pytest.mark.parametrize("case", MESHES)
def test_a_mesh_refused(
    tmp_path: Path, bad: str, case: str, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """prepare reads with geometry.prepare, inspect with SurfaceModel.from_file (as run,
    sim and the service load a config's mesh)."""
    suffix, content, options, words = MESHES[case]
    mesh = tmp_path / f"{bad}{suffix}"
    if content == "sphere":
        _sphere(mesh)
    elif isinstance(content, bytes):
        mesh.write_bytes(content)
    out = ["--out", str(tmp_path / "o.stl")] if command == "prepare" else ["--no-cache"]
    _refused(capsys, ["mesh", command, str(mesh), *options, *out], mesh, words)


def test_a_d_max_beyond_r_min_names_the_mesh_escaped(tmp_path: Path, bad: str) -> None:
    from meshimp.geometry import SurfaceModel

    mesh = _sphere(tmp_path / f"{bad}.stl")
    with pytest.raises(ValueError, match="must be in") as exc:
        SurfaceModel.from_file(mesh, parametrize=False, d_max=1.0, use_cache=False)
    _one_escaped_line(str(exc.value), mesh, "d_max=1.0 m")


def test_a_repair_noted_in_the_log_names_the_mesh_escaped(
    tmp_path: Path, bad: str, caplog: pytest.LogCaptureFixture
) -> None:
    from meshimp.geometry import SurfaceModel

    mesh = _sphere(tmp_path / f"{bad}.stl", flipped=40)
    caplog.set_level(logging.INFO, logger="meshimp.geometry")
    SurfaceModel.from_file(mesh, parametrize=False, use_cache=False)
    notes = [r.getMessage() for r in caplog.records if "re-oriented" in r.getMessage()]
    assert len(notes) == 1, notes
    _one_escaped_line(notes[0], mesh, "re-oriented 40 faces")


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
    points = tmp_path / "p.csv"  # (as many as a pose needs: the config is checked next)
    points.write_text("x,y,z\n" + "0.5,0,0.1\n" * 6)
    config = tmp_path / f"{bad}.yaml"
    config.write_text(text)
    argv = ["register", "--points", str(points), *INIT, "--write-config", str(config)]
    _refused(capsys, argv, config, *words)
    assert config.read_text() == text


# -- config check: the config file (schema.load) and its control socket -------------------

# a config file config check refuses, as (its bytes, None for no file, or "fifo"; words of
# the error)
CONFIG_FILES = {
    "missing": (None, "cannot read"),
    "a FIFO": ("fifo", "not a regular file"),
    "too large": (b"#" * (1 << 20) + b"\n", "larger than"),
    "not YAML": (b"a: [\n", "not valid YAML"),
    "too deep": (b"[" * 5000 + b"]" * 5000, "nested too deeply"),
    "a key twice": (b"a: 1\na: 2\n", "given twice"),
    "not a mapping": (b"[1]\n", "expected a mapping"),
}


@pytest.mark.parametrize("case", CONFIG_FILES)
def test_a_config_file_refused(
    tmp_path: Path, bad: str, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    content, words = CONFIG_FILES[case]
    config = tmp_path / f"{bad}.yaml"
    if content == "fifo":
        os.mkfifo(config)
    elif isinstance(content, bytes):
        config.write_bytes(content)
    _refused(capsys, ["config", "check", str(config)], config, words)


# a control socket the schema refuses, as (where: in /dev, in tmp_path with no directory
# or a file for its directory; words)
SOCKETS = {
    "the kernel's": ("/dev", "under /dev"),
    "no directory": ("none", "no such directory"),
    "in a file": ("file", "not a directory"),
}


@pytest.mark.parametrize("case", SOCKETS)
def test_a_control_socket_refused(tmp_path: Path, bad: str, case: str) -> None:
    """The socket and the directory it would be in, each named escaped."""
    from meshimp.schema import ConfigError, validate

    where, words = SOCKETS[case]
    sock = Path("/dev") / bad if where == "/dev" else tmp_path / bad / "x.sock"
    if where == "file":
        sock.parent.write_text("x")
    with pytest.raises(ConfigError) as exc:
        validate({"control_socket": str(sock)})
    lines = [line for line in exc.value.problems if line.startswith("control_socket")]
    assert len(lines) == 1, exc.value.problems
    _one_escaped_line(lines[0], sock, words, *([] if where == "/dev" else [repr(str(sock.parent))]))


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


def _summary_names(
    capsys: pytest.CaptureFixture[str], argv: list[str], *paths: Path, code: int = 0
) -> str:
    """The command ends with ``code``; its summary names each of ``paths`` escaped, in
    lines of printable characters. Returns what it wrote to stderr."""
    assert main(argv) == code
    out, err = capsys.readouterr()
    assert all(line.isprintable() for line in out.splitlines()), out
    for path in paths:
        assert repr(str(path)) in out, out
    return err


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


# the demo's and the experiments' runs stand in for (they take minutes): what the commands
# print of their --out once a run ended

DEMO_SUMMARY = {
    **dict.fromkeys(["rmse_s1_mm", "rmse_s2_mm", "rmse_d_mm", "force_mean_N", "force_std_N"], 1.0),
    **dict.fromkeys(["contact_loss_events", "cycles", "deadline_misses", "faults"], 0),
    "plots": ["trajectory.png"],
}


def test_demo_names_its_output_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from meshimp import demo

    monkeypatch.setattr(demo, "run", lambda out, duration, progress: DEMO_SUMMARY)
    out = tmp_path / bad
    _summary_names(capsys, ["demo", "--out", str(out)], out / "summary.json", out / "telemetry.rrd")


def test_a_demo_that_failed_names_its_logs_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from meshimp import demo

    def run(out: Path, duration: float, progress: object) -> None:
        raise demo.DemoError("nothing to score: the service's telemetry is empty")

    monkeypatch.setattr(demo, "run", run)
    out = tmp_path / bad
    _refused(capsys, ["demo", "--out", str(out)], out, "nothing to score", "logs in", code=1)


def test_an_experiment_with_faults_names_its_output_and_log_escaped(
    tmp_path: Path, bad: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from meshimp import experiment

    def run(names: tuple[str, ...], out: Path, *_: object) -> dict[str, dict[str, int]]:
        out.mkdir(exist_ok=True)
        (out / "table.md").write_text("| experiment |\n")
        return {name: {"faults": 2} for name in names}

    monkeypatch.setattr(experiment, "run", run)
    out = tmp_path / bad
    argv = ["experiment", "III-A", "--out", str(out)]
    err = _summary_names(capsys, argv, out / "table.md", code=1)
    _one_escaped_line(err, out / "III-A" / "service.log", "III-A: 2 faults")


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
