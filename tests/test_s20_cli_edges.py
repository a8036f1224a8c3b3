"""Two edges the CLI fuzz left: a value the flag took that a child of the command, or its
arithmetic, could not; each is refused by its flag, exit 2, before any work."""

from __future__ import annotations

import subprocess
from typing import Any

import pytest

from meshimp.bench import hil
from meshimp.cli import args as args_
from tests.test_s19_cli_fuzz import _refused

HIL_MAX_S = 3600.0  # the bench's children keep every cycle's record


@pytest.mark.parametrize("seconds", [HIL_MAX_S + 0.25, args_.MAX_DURATION_S - hil.WARM_S / 2])
def test_bench_hil_seconds_its_children_could_not_hold_are_refused_by_its_flag(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, seconds: float
) -> None:
    """The bench's children keep a record of every cycle: a value beyond an hour was
    taken, the reference arm tried to hold a cycle count it could not (30 GB at 1e7 s),
    and within the bench's warm-up of the duration's bound the service refused its own
    --duration (the child's error, after the reference pair had run). Refused by the
    flag, no child started."""
    started: list[Any] = []

    def no_child(argv: Any, *args: Any, **kwargs: Any) -> None:
        started.append(argv)
        raise AssertionError(f"a child was started: {argv}")

    monkeypatch.setattr(subprocess, "Popen", no_child)
    text = repr(seconds)
    _refused(capsys, ["bench", "hil", "--seconds", text], "--seconds", text, "3600")
    assert started == []


BUS_FLAGS = ("--rate", "--bitrate-nominal", "--bitrate-data")


@pytest.mark.parametrize("flag", BUS_FLAGS)
@pytest.mark.parametrize("bad", ["1e308", "1e-320", "0", "-1", "nan"])
def test_busload_beyond_what_a_bus_or_the_service_runs_is_refused_by_its_flag(
    capsys: pytest.CaptureFixture[str], flag: str, bad: str
) -> None:
    """1e308 Hz printed a load of 300 digits, 1e-320 Hz (or bit/s) a load of inf% (the
    low-rate frames' share of a cycle overflowed, or a frame's time), each exit 1 as if
    it were a bus over its limit."""
    _refused(capsys, ["busload", flag, bad], flag, bad)


@pytest.mark.parametrize(
    ("flag", "over", "high"),
    [
        ("--rate", "4001", "100 to 4000"),
        ("--bitrate-nominal", "2e6", "10000 to 1e+06"),
        ("--bitrate-data", "9e6", "10000 to 8e+06"),
    ],
)
def test_busload_names_the_bound_it_refuses_beyond(
    capsys: pytest.CaptureFixture[str], flag: str, over: str, high: str
) -> None:
    """The bounds are the schema's: control.rate_hz (the service runs no faster), and
    ISO 11898-1's 1 Mbit/s arbitration and the CAN FD transceivers' 8 Mbit/s data phase
    (bus.bitrate_nominal, bus.bitrate_data)."""
    _refused(capsys, ["busload", flag, over], flag, over, high)


@pytest.mark.parametrize(
    "argv",
    [
        ["--rate", "100", "--bitrate-nominal", "10000", "--bitrate-data", "10000"],
        ["--rate", "4000", "--bitrate-nominal", "1e6", "--bitrate-data", "8e6"],
    ],
)
def test_busload_takes_its_bounds(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    """The bounds themselves are a bus (the first far over its limit: exit 1, a load)."""
    from meshimp.cli import main

    code = main(["busload", "--json", *argv])
    out = capsys.readouterr().out
    assert code in (0, 1) and '"load"' in out, (code, out)
