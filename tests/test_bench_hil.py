"""``meshimp bench hil``'s bookkeeping (the timing itself is the benchmark's to print,
docs/benchmarks.md, "Realtime HIL")."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from meshimp.bench import hil


def test_a_drive_watchdog_run_is_counted_once_when_it_is_long_enough() -> None:
    need = int(hil.T_WD * 3000) + 1  # unanswered cycles that exceed T_wd at 3 kHz
    answered = np.ones(100, bool)
    answered[10 : 10 + need - 1] = False  # one short of a trip
    assert hil._trips(answered, 3000) == 0
    answered[40 : 40 + need + 20] = False  # a trip, however long it lasts
    answered[80 : 80 + need] = False
    assert hil._trips(answered, 3000) == 2


def test_bench_hil_refuses_a_bad_rate_in_one_line() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "meshimp", "bench", "hil", "--rate", "nan"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert "--rate" in run.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize(
    ("factor", "words"), [("300", "1 + missed_cycles * wait_factor <= 128"), ("5000", "<= 1 s")]
)
def test_bench_hil_refuses_a_wait_factor_its_streaming_arm_cannot_have(
    factor: str, words: str
) -> None:
    """Refused before any child starts, in one line (each child's traceback, then the
    bench's own "the reference arm failed", before)."""
    run = subprocess.run(
        [sys.executable, "-m", "meshimp", "bench", "hil", "--wait-factor", factor],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    (line,) = run.stderr.strip().splitlines()
    assert line.startswith("meshimp: error: watchdog.wait_factor:") and words in line


def test_under_chrt_the_loops_get_the_priority_and_the_start_ups_do_not(tmp_path: Path) -> None:
    """``chrt -f P meshimp bench hil``: P goes into the service's realtime.priority (its
    loop) and to the reference's loops; every child starts at the normal priority (the
    service's start-up takes minutes of CPU)."""
    probe = (
        "import os, subprocess, sys, yaml; from pathlib import Path; "
        "from meshimp.bench import hil; p = hil._priority(); "
        "cfg = yaml.safe_load(hil._config(Path(sys.argv[1]), 1000.0, 1.0, p).read_text()); "
        "child = subprocess.run([sys.executable, '-c', "
        "'import os; print(os.sched_getscheduler(0))'], preexec_fn=hil._normal, "
        "capture_output=True, text=True); "
        "print(p, cfg['realtime']['priority'], child.stdout.strip(), os.SCHED_OTHER)"
    )
    (tmp_path / "plain").mkdir()
    (tmp_path / "rt").mkdir()
    plain = subprocess.run(
        [sys.executable, "-c", probe, str(tmp_path / "plain")], capture_output=True, text=True
    )
    assert plain.stdout.split() == ["None", "None", "0", "0"], plain.stderr
    if shutil.which("chrt") is None:
        pytest.skip("no chrt here")
    rt = subprocess.run(
        ["chrt", "-f", "7", sys.executable, "-c", probe, str(tmp_path / "rt")],
        capture_output=True,
        text=True,
    )
    if rt.returncode != 0 and "Operation not permitted" in rt.stderr:
        pytest.skip("SCHED_FIFO not permitted to this user (no CAP_SYS_NICE, rtprio 0)")
    assert rt.stdout.split() == ["7", "7", "0", "0"], rt.stderr
