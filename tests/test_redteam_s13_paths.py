"""Red team, session 13: the user-facing lines that still named a user's file raw (a
config's success line, the files a config names, the demo's dead-process message). A
hostile name must neither split nor forge a line, nor reach the terminal as an escape."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from meshimp.cli import main
from meshimp.geometry.phantom import DEFAULT_PATH as PHANTOM
from tests.test_config_schema import _file, _with, installed  # noqa: F401 (a fixture)
from tests.test_path_escaping import HOSTILE, _one_escaped_line


@pytest.fixture(params=HOSTILE, ids=["newline", "return", "escape"])
def bad(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def test_config_check_ok_names_the_config_and_the_mesh_escaped(
    installed: Path,  # noqa: F811
    bad: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    mesh = installed / f"{bad}.obj"
    shutil.copy(PHANTOM, mesh)
    data = yaml.safe_load((installed / "autonomous.yaml").read_text())
    config = _file(installed, _with(data, "surface.mesh", str(mesh)), f"{bad}.yaml")
    assert main(["config", "check", str(config)]) == 0
    out = capsys.readouterr().out
    _one_escaped_line(out, config, repr(mesh.name), ": OK: ")


@pytest.mark.parametrize("kind", ["file not found", "not a regular file"])
def test_a_file_a_config_names_is_named_escaped(
    installed: Path,  # noqa: F811
    bad: str,
    kind: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    mesh = (installed / f"{bad}.obj").resolve()
    if kind == "not a regular file":
        mesh.mkdir()
    data = yaml.safe_load((installed / "autonomous.yaml").read_text())
    config = _file(installed, _with(data, "surface.mesh", str(mesh)), "c.yaml")
    assert main(["config", "check", str(config)]) == 2
    _one_escaped_line(capsys.readouterr().err, mesh, "surface.mesh", kind)


def test_a_dead_demo_process_names_its_log_escaped(tmp_path: Path, bad: str) -> None:
    from meshimp.demo import _died

    log = tmp_path / bad / "arm.log"
    log.parent.mkdir()
    log.write_text("the last words\n")
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    first, *tail = str(_died("emulated arm", "sim", proc, log)).split("\n")
    _one_escaped_line(first, log, "exited with code 3")
    assert tail == ["    the last words"]


def test_the_udp_key_refusal_names_the_key_escaped(tmp_path: Path, bad: str) -> None:
    from meshimp.bridge.transport import TransportError
    from meshimp.bridge.udp import read_key

    key = tmp_path / f"{bad}.key"
    key.write_bytes(b"k" * 64)
    key.chmod(0o644)
    with pytest.raises(TransportError) as info:
        read_key(key)
    _one_escaped_line(str(info.value), key, "has mode 644")


def test_the_control_socket_refusal_names_the_path_escaped(tmp_path: Path, bad: str) -> None:
    from meshimp.bridge.ctl import ControlServer, ControlSocketError

    taken = tmp_path / f"{bad}.sock"
    taken.write_text("a file")
    with pytest.raises(ControlSocketError) as info:
        ControlServer(taken, dict)
    _one_escaped_line(str(info.value), taken, "a file is there")


def test_a_telemetry_sink_refusal_names_the_destination_escaped(tmp_path: Path, bad: str) -> None:
    from meshimp.bridge.telemetry_writer import open_sink

    dest = tmp_path / f"{bad}.rrd"
    with pytest.raises(ValueError) as info:
        open_sink(str(dest), None)
    _one_escaped_line(str(info.value), dest, "needs the scene")
