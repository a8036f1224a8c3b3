"""``meshimp config key``: the UDP link's key file, made the way the link reads it.
Before, README's ``meshimp run --config config/hands_on.yaml`` on a fresh clone failed on
the missing key (``bus.key_file: ... not found``) and nothing said how to make one
(helper-86's walkthrough)."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from meshimp.bridge.udp import MIN_KEY_BYTES, read_key
from meshimp.cli import main
from meshimp.schema import ConfigError, load


def test_config_key_writes_a_key_the_link_reads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "new" / "udp.key"
    assert main(["config", "key", str(path)]) == 0
    assert f"wrote {path} (mode 600)" in capsys.readouterr().out
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert len(read_key(path)) >= MIN_KEY_BYTES
    before = path.read_bytes()
    assert main(["config", "key", str(path)]) == 2  # (a key in use is not replaced)
    err = capsys.readouterr().err
    assert err == f"meshimp config key: error: {path}: exists (a key in use is not replaced)\n"
    assert path.read_bytes() == before


def test_the_readme_s_run_config_needs_a_key_and_says_how_to_make_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """config/hands_on.yaml's key is ~/.config/meshimp/udp.key: missing, the one line
    says the command; made with it, the config loads."""
    monkeypatch.setenv("HOME", str(tmp_path))
    config = Path(__file__).resolve().parents[1] / "config" / "hands_on.yaml"
    key = tmp_path / ".config" / "meshimp" / "udp.key"
    with pytest.raises(ConfigError) as refused:
        load(config)
    assert refused.value.problems == [
        f"bus.key_file: file not found: {key} (make one: meshimp config key {key})"
    ]
    assert main(["config", "key", "~/.config/meshimp/udp.key"]) == 0
    assert load(config).bus.key_file == key
