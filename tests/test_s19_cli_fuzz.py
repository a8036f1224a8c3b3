"""Hostile values a fuzz of every subcommand and option found ending in a traceback (or
taken, a run that never ends): each is refused by its flag, exit 2, before any work."""

from __future__ import annotations

from pathlib import Path

import pytest

from meshimp.cli import main

ROOT = Path(__file__).resolve().parent.parent
TORSO = str(ROOT / "config" / "phantoms" / "torso.obj")


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], *words: str) -> None:
    """Exit 2 with the last stderr line naming ``words``: argparse's usage and error, or
    the command's one line; no traceback either way (one would propagate out of main)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, (code, err[-2000:])
    last = err.strip().splitlines()[-1]
    for w in words:
        assert w in last, last


@pytest.mark.parametrize("slot", [0, 1, 2])
@pytest.mark.parametrize("huge", ["1e308", "1e200", "1e155"])
def test_mesh_prepare_refuses_a_roi_centre_too_far_to_measure(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, slot: int, huge: str
) -> None:
    """A coordinate whose square overflows: the nearest-face search returned an index
    past the faces (IndexError deep in repair); a far but measurable centre already
    gets its distance from the surface named."""
    centre = ["0", "0", "0"]
    centre[slot] = huge
    argv = ["mesh", "prepare", TORSO, "--roi-center", *centre, "--roi-radius", "0.03"]
    _refused(capsys, [*argv, "--out", str(tmp_path / "p.obj")], "--roi-center", "at most")
    assert not (tmp_path / "p.obj").exists()


@pytest.mark.parametrize(("cmd", "flag"), [("sim", "--duration"), ("run", "--duration")])
@pytest.mark.parametrize("huge", ["1e308", "1e30"])
def test_a_duration_beyond_any_run_is_refused_by_its_flag(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cmd: str, flag: str, huge: str
) -> None:
    """1e308 s times the control rate overflowed to infinity (sim: OverflowError
    converting the step count), 1e30 s ran until killed: no arm runs for a lifetime,
    so the flag names its bound, before the config is even read."""
    argv = [cmd, "--config", str(tmp_path / "nope.yaml"), flag, huge]
    _refused(capsys, argv, flag, huge, "at most")


@pytest.mark.parametrize(("cmd", "flag"), [("demo", "--duration"), ("experiment", "--seconds")])
def test_a_demo_or_experiment_of_no_end_is_refused(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, cmd: str, flag: str
) -> None:
    """1e308 s was taken and the scan ran until killed."""
    extra = ["III-A"] if cmd == "experiment" else []
    _refused(capsys, [cmd, *extra, "--out", str(tmp_path / "o"), flag, "1e308"], flag, "at most")
    assert not (tmp_path / "o").exists()


HUGE = "1" + "0" * 30


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["bench", "geometry", "--sizes", "100", "--points", HUGE], "--points"),
        (["bench", "geometry", "--points", "10", "--sizes", HUGE], "--sizes"),
        (["bench", "geometry", "--points", "10", "--sizes", "1"], "--sizes"),
        (["bench", "controller", "--cycles", HUGE], "--cycles"),
        (["bench", "bridge", "--cycles", HUGE], "--cycles"),
        (["bench", "collision", "--calls", HUGE], "--calls"),
        (["bench", "socketcan", "--channel", "nope0", "--frames", HUGE], "--frames"),
        (["bench", "telemetry", "--seconds", "1e308"], "--seconds"),
        (["bench", "telemetry", "--seconds", HUGE], "--seconds"),
        (["bench", "host", "--seconds", "1e308"], "--seconds"),
        (["bench", "hil", "--seconds", "1e308"], "--seconds"),
        (["soak", "--cycles", HUGE], "--cycles"),
    ],
)
def test_a_bench_or_soak_count_beyond_memory_or_a_lifetime_is_refused(
    capsys: pytest.CaptureFixture[str], argv: list[str], flag: str
) -> None:
    """Each was a traceback (numpy's "Maximum allowed dimension exceeded", a
    MemoryError, an OverflowError of seconds * rate, qhull's error on a one-face
    torso, bench hil's "the reference arm failed" from its child's refused duration)
    or, the soak, a run that never ends."""
    _refused(capsys, argv, flag, argv[-1], "1e+07" if flag == "--sizes" else "at most")
