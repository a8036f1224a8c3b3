"""``meshimp demo`` when one of its two real processes dies early (killed, as a crash or
the OOM killer would): one line naming which, with the end of its log, not a
JSONDecodeError or a wait for ever. And ``--out`` where nothing can be written."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest

from meshimp import demo
from tests.test_user_errors import _meshimp, _one_clear_line


@pytest.mark.parametrize(("victim", "name"), [("run", "service"), ("sim", "emulator")])
def test_a_demo_process_that_dies_early_is_named_with_its_log(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, victim: str, name: str
) -> None:
    spawn = demo._spawn

    def spawn_then_kill(*args: str, log: Path) -> subprocess.Popen[bytes]:
        proc = spawn(*args, log=log)
        if args[0] == victim:
            threading.Timer(2.0, os.kill, (proc.pid, signal.SIGKILL)).start()
        return proc

    monkeypatch.setattr(demo, "_spawn", spawn_then_kill)
    result: dict[str, Any] = {}

    def go() -> None:
        try:
            demo.run(tmp_path / "out", 5.0, lambda done, wall: None)
        except Exception as exc:  # noqa: BLE001 - what it raised is the result
            result["exc"] = exc

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(120.0)
    assert not t.is_alive(), "the demo kept waiting after its process died"
    exc = result.get("exc")
    assert isinstance(exc, demo.DemoError), repr(exc)
    first = str(exc).splitlines()[0]
    assert f"the {name} (meshimp {victim})" in first and "SIGKILL" in first, str(exc)
    assert f"{victim if victim == 'sim' else 'service'}.log" in first


def test_demo_out_where_nothing_can_be_written_is_one_line_exit_2(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile, afile / "sub"):
        _one_clear_line(_meshimp("demo", "--out", str(out)), "--out", str(out))
    assert afile.read_text() == "x"
