"""Red team, session 15: a careless operator's service configs, through the real loader
and ``meshimp config check`` / ``meshimp run``. Each must refuse to start with one line
naming the field (and the line where it can), exit 2, no traceback. The tests under
"Found" failed on the code before their fix, and so did the two holes found in
bridge/transport.py (strict xfails until the lead fixed them there); the catalogue after
them held already (kept: it is the list
of slips the schema is meant to catch)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from meshimp.cli import main
from meshimp.schema import ConfigError, load
from tests.test_config_schema import NOISE, installed  # noqa: F401 (a fixture)

BOMB = "\n".join(
    ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    + [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
)  # 9**9 leaves if anything expanded them


@pytest.fixture()
def shipped(installed: Path) -> Path:  # noqa: F811
    """config/ as it ships, with its keys (test_config_schema's ``installed``)."""
    return installed


def _config(shipped: Path, old: str = "", new: str = "", tail: str = "") -> Path:
    """autonomous.yaml as it ships, with ``old`` replaced by ``new`` once and ``tail``
    appended."""
    text = (shipped / "autonomous.yaml").read_text()
    assert old in text, old
    p = shipped / "careless.yaml"
    p.write_text(text.replace(old, new, 1) + tail)
    return p


def _check(capsys: pytest.CaptureFixture[str], p: Path) -> list[str]:
    """``meshimp config check`` on ``p`` in this process: it must refuse (exit 2) with
    lines that are each one problem, none pydantic's; a traceback would propagate and
    fail the test."""
    assert main(["config", "check", str(p)]) == 2
    out = capsys.readouterr()
    lines = out.err.splitlines()
    assert out.out == "" and lines, out
    for line in lines:
        assert line.startswith("meshimp: error: "), line
        assert not any(n in line for n in NOISE), line
    return [line.removeprefix("meshimp: error: ") for line in lines]


# ---- Found (each failed before its fix in meshimp/schema.py) -------------------------


def test_a_controller_torque_rate_below_one_quantum_a_cycle_is_refused(
    shipped: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """0.001 Nm/s (a slip for 1000) loaded: the wire moves a torque by whole quanta
    (0.01 Nm), each in one cycle, so the arm would get 30 Nm/s steps, not the limit."""
    p = _config(
        shipped,
        "rate_hz: 3000",
        "rate_hz: 3000\n  tau_rate_max: [0.001, 1000, 1000, 1000, 1000, 1000, 1000]",
    )
    (line,) = _check(capsys, p)
    assert line.startswith("control.tau_rate_max: [0.001, 1000.0, ")
    assert "below one torque quantum (0.01 Nm) a cycle at 3000 Hz at joint index(es) [0]" in line
    assert line.endswith("allowed: >= 30 Nm/s on every joint")
    # at the edge: one quantum a cycle passes
    p = _config(
        shipped, "rate_hz: 3000", "rate_hz: 3000\n  tau_rate_max: [30, 30, 30, 30, 30, 30, 30]"
    )
    assert main(["config", "check", str(p)]) == 0


def test_many_unknown_keys_are_one_short_line(
    shipped: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """20,000 unknown keys (a file pasted into the config) were listed whole: a line of
    190 kB."""
    keys = "".join(f"  k{i:05}: 1\n" for i in range(20_000))
    (line,) = _check(capsys, _config(shipped, "rate_hz: 3000\n", f"rate_hz: 3000\n{keys}"))
    assert line.startswith("control: unknown field(s) ['k00000', 'k00001', ")
    assert "and 19992 more" in line and len(line) < 1000, line[:2000]


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("initial_mode: autonomous", "initial_mode: " + "a" * 100_000, "control.initial_mode"),
        (
            "    hands_on: {d: -0.003}",
            '    ? "' + "h" * 100_000 + '"\n    : {d: -0.003}',
            "control.modes",
        ),
        ("  rate_hz: 3000", '  rate_hz: 3000\n  ? "' + "x" * 100_000 + '"\n  : 1', "control"),
        ("    hands_on: {d: -0.003}", '    "hands\\non": {d: -0.003}', "control.modes.hands\\non"),
        (
            "    hands_on: {d: -0.003}",
            "    ~: {d: -0.003}",
            "control.modes.None: unknown mode None",
        ),
    ],
    ids=["initial-mode", "mode-name", "key", "line-break", "null"],
)
def test_a_long_word_is_cut_short_in_its_message(
    shipped: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, field: str
) -> None:
    """A 100 kB value or key was repeated whole in its line; a key with a line break
    split it."""
    (line,) = _check(capsys, _config(shipped, old, new))
    assert line.startswith(f"{field}") and len(line) < 1000, line[:300]


@pytest.mark.parametrize(
    ("old", "new", "tail", "field"),
    [
        ("mesh: phantoms/torso.obj", 'mesh: "phantoms/torso\\0.obj"', "", "surface.mesh"),
        ("", "", 'control_socket: "/tmp/ctl\\0.sock"\n', "control_socket"),
    ],
)
def test_a_path_with_a_nul_character_says_so_without_pydantic_words(
    shipped: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, tail: str, field: str
) -> None:
    """("surface.mesh: Value error, embedded null byte": pydantic's wording)"""
    (line,) = _check(capsys, _config(shipped, old, new, tail))
    assert re.fullmatch(rf"{field}: '.*\\x00.*': embedded null byte", line), line
    assert "Value error" not in line


@pytest.mark.parametrize(
    ("key", "kind"),
    [("[1, 2]", "a list"), ("{a: 1}", "a mapping"), ("? [1, 2]\n  ", "a list")],
)
def test_a_key_that_is_a_list_or_a_mapping_is_refused_by_line_and_field(
    shipped: Path, capsys: pytest.CaptureFixture[str], key: str, kind: str
) -> None:
    """It was 'not valid YAML: while constructing a mapping in "<byte string>" ...
    found unhashable key', PyYAML's words, which name no field."""
    p = _config(shipped, "  rate_hz: 3000", f"  rate_hz: 3000\n  {key}: 1")
    (line,) = _check(capsys, p)
    assert line == f"{p}:9: control: a key that is {kind}; keys are field names (strings)"


# ---- Holes found in bridge/transport.py --------------------------------------------


def test_a_path_with_a_name_longer_than_the_system_takes_is_one_line(shipped: Path) -> None:
    p = _config(shipped, "mesh: phantoms/torso.obj", "mesh: " + "p" * 300 + "/torso.obj")
    with pytest.raises(ConfigError, match=r"^surface\.mesh: .*too long"):
        load(p)


def test_an_alias_bomb_in_the_bus_options_is_refused_briefly(shipped: Path) -> None:
    options = "\n".join("    " + line for line in BOMB.splitlines())
    p = _config(
        shipped,
        "  transport: udp",
        f"  transport: python-can\n  interface: virtual\n  options:\n{options}",
    )
    with pytest.raises(ConfigError) as exc:
        load(p)
    assert sum(map(len, exc.value.problems)) < 10_000


# ---- The catalogue: what held already -------------------------------------------------

RATE = "rate_hz: 3000"
GAINS = "stiffness: [2500, 2500, 1000, 50, 50]"
# the slips as data (old replaced by new once, tail appended, what the first line says)
SLIPS = yaml.safe_load((Path(__file__).parent / "data" / "careless_configs.yaml").read_text())
CARELESS = [
    pytest.param(x.get("old", ""), x.get("new", ""), x.get("tail", ""), x["says"], id=x["id"])
    for x in SLIPS
] + [
    pytest.param(
        "", "", BOMB + "\n", r"careless\.yaml: unknown field\(s\) \['a0', 'a1'", id="bomb"
    ),
    pytest.param(
        GAINS,
        "stiffness: [" + ", ".join(line.split(": ", 1)[1] for line in BOMB.splitlines()) + "]",
        "",
        r"^control\.stiffness: \[\[.{,500} must be a list of 5 numbers",
        id="bomb-in-a-field",
    ),
]


@pytest.mark.parametrize(("old", "new", "tail", "match"), CARELESS)
def test_a_careless_config_is_refused_in_one_line_naming_the_field(
    shipped: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, tail: str, match: str
) -> None:
    lines = _check(capsys, _config(shipped, old, new, tail))
    assert re.search(match, lines[0]), lines[0][:500]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (b"", r"^robot: missing$"),
        (b"# nothing here\n", r"^robot: missing"),
        (b"~\n", r"^robot: missing"),
        (b"- robot\n- surface\n", r"careless\.yaml: \['robot', 'surface'\]; expected a mapping$"),
        (b"robot:\n  model: " + b"{" * 5000, r"careless\.yaml: not valid YAML"),
        (
            b"control: " + b"{a: " * 3000 + b"1" + b"}" * 3000,
            r"careless\.yaml: not valid YAML: nested too deeply$",
        ),
    ],
    ids=["empty", "comment", "null", "list", "unclosed", "deep"],
)
def test_a_file_that_is_no_config_is_refused_in_one_line(
    shipped: Path, capsys: pytest.CaptureFixture[str], text: bytes, match: str
) -> None:
    p = shipped / "careless.yaml"
    p.write_bytes(text)
    assert re.search(match, _check(capsys, p)[0])


def test_a_100_mb_file_is_refused_without_reading_it(
    shipped: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = shipped / "careless.yaml"
    with open(p, "wb") as fh:
        fh.truncate(100 << 20)  # sparse: nothing written, nothing to read
    (line,) = _check(capsys, p)
    assert line == f"{p}: 104857600 bytes, larger than 1048576 (a config is a page of YAML)"


def _process(shipped: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    """The command line in its own process, as the operator runs it: a traceback shows,
    and a command that starts (``run`` waits for an arm) times out instead of hanging."""
    return subprocess.run(
        [sys.executable, "-m", "meshimp", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "HOME": str(shipped.parent / "home")},
    )


@pytest.mark.parametrize(
    ("old", "new", "says"),
    [
        (RATE, "rate_hz: 3e6", "control.rate_hz: '3e6' is a string, not a number"),
        ("  rate_hz: 3000", "  rate_hz: 3000\n  [1]: 2", "careless.yaml:9: control: a key that"),
        (
            RATE,
            f"{RATE}\n  tau_rate_max: [1, 1, 1, 1, 1, 1, 1]",
            "control.tau_rate_max: [1.0, 1.0, ",
        ),
    ],
)
@pytest.mark.parametrize("command", ["check", "run"])
def test_run_and_check_refuse_in_their_own_process_before_anything_starts(
    shipped: Path, old: str, new: str, says: str, command: str
) -> None:
    p = _config(shipped, old, new)
    argv = ("config", "check", str(p)) if command == "check" else ("run", "--config", str(p))
    r = _process(shipped, *argv, *(("--duration", "0.1") if command == "run" else ()))
    assert r.returncode == 2 and r.stdout == "", r
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(f"meshimp: error: {says}") or says in r.stderr, r.stderr
