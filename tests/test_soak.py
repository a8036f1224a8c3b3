"""The soak (``meshimp soak``, meshimp/soak.py): the emulator and the service as two
processes in lockstep with every fault kind injected; every state frame accounted for,
memory flat, telemetry complete. The CI variant is short; the million-cycle run is the
command's (docs/benchmarks.md, "Soak")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from meshimp import soak
from meshimp.hw_sim.faults import Injection

# the soak's faults thirty times as often and its gap every 1000 cycles, so that a short
# run injects each kind several times; the gap stays the soak's, below the 3-cycle limit
RATES = ("drop_rate", "corrupt_rate", "duplicate_rate", "delay_rate")
FAULTS = Injection.model_validate(
    soak.LOW_RATES.model_dump()
    | {"gap_every": 1000}
    | {k: 30 * getattr(soak.LOW_RATES, k) for k in RATES}
)


def test_a_short_soak_accounts_for_every_state_and_keeps_memory_and_telemetry(
    tmp_path: Path,
) -> None:
    """The soak's checks on every fault kind. Its time is mostly the two processes
    starting (the service loads its numba kernels) and the arm waiting out its wait for
    the answer to each corrupted state (a dropped state has no answer to wait for)."""
    result = soak.run(3000, faults=FAULTS, out=tmp_path, rss_every_s=0.25)
    s = result.summary
    print(f"\n{json.dumps(s)}")
    assert result.ok, result.problems
    inj = s["injected"]
    assert min(inj["dropped"], inj["corrupted"], inj["duplicated"], inj["delayed"]) > 0
    assert s["service"]["missed"] >= inj["dropped"] + inj["corrupted"] > 0
    assert s["telemetry"]["records"] > 2500
    assert s["rss_kb"]["service"]["samples"] > 10 and s["rss_kb"]["arm"]["samples"] > 10


def test_the_telemetry_check_finds_records_out_of_step(tmp_path: Path) -> None:
    period = 1 / 3000
    lines = [json.dumps({"t": (i + 1) * period, "seq": (i + 1) % 256}) for i in range(600)]
    good = tmp_path / "good.jsonl"
    good.write_text("\n".join(lines) + "\n")
    assert soak._telemetry(good, period) == {"records": 600, "discontinuities": 0}
    gap = tmp_path / "gap.jsonl"  # a seq that is not its arm time's
    gap.write_text("\n".join(lines[:10] + [lines[10].replace('"seq": 11', '"seq": 12')]) + "\n")
    assert soak._telemetry(gap, period)["discontinuities"] == 1
    swapped = tmp_path / "swapped.jsonl"
    swapped.write_text("\n".join(lines[:5] + [lines[6], lines[5]] + lines[7:]) + "\n")
    assert soak._telemetry(swapped, period)["discontinuities"] == 1  # time ran backwards
    missing = tmp_path / "missing.jsonl"  # a missed cycle: time and seq skip together
    missing.write_text("\n".join(lines[:5] + lines[6:]) + "\n")
    assert soak._telemetry(missing, period) == {"records": 599, "discontinuities": 0}


def test_soak_refuses_a_bad_cycle_count_in_one_line() -> None:
    run = subprocess.run(
        [sys.executable, "-m", "meshimp", "soak", "--cycles", "0"], capture_output=True, text=True
    )
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert "--cycles" in run.stderr.strip().splitlines()[-1]


def _million_run(
    stale: int, late: int = 0, missed: int = 221
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The service status and arm summary of the million-cycle run at 93963da
    (docs/benchmarks-log.md), with the service's stale, late and missed counts given."""
    svc = {
        "faults": 0,
        "last_fault": None,
        "cycles": 999_779,
        "missed": missed,
        "bad_frames": 109,
        "duplicates": 99,
        "stale": stale,
        "late": late,
        "telemetry_drops": 0,
    }
    emu = {
        "watchdog": False,
        "answered": 999_779,
        "late": 0,
        "missed": 222,
        "enable_edge": 1,
        "unexplained": 1,
        "torque_answers": 999_779,
        "injected_while_answered": {
            "dropped": 111,
            "corrupted": 109,
            "duplicated": 99,
            "delayed": 125,
        },
    }
    return svc, emu


def test_a_state_the_service_found_stale_explains_one_the_arm_saw_unanswered() -> None:
    """A state queued behind a newer one is never answered (the newer is): the arm
    counts it unanswered, the service stale and missed. Only as many unexplained as
    stale pass."""
    tel = {"records": 999_779, "discontinuities": 0}
    svc, emu = _million_run(stale=1)
    assert soak._accounting(svc, emu, tel, 1_000_000) == []
    svc, emu = _million_run(stale=0)
    problems = soak._accounting(svc, emu, tel, 1_000_000)
    assert any("1 unexplained" in p for p in problems), problems


def test_the_service_s_misses_beyond_the_lost_states_are_its_waits_that_ran_out() -> None:
    """A wait that ran out before a state that then came is a miss to the service (its
    watchdog counted it) and an answered state to the lockstep arm: the service counts
    those (``late``), and only as many extra misses as that pass."""
    tel = {"records": 999_779, "discontinuities": 0}
    svc, emu = _million_run(stale=1, late=3, missed=224)
    assert soak._accounting(svc, emu, tel, 1_000_000) == []
    svc, emu = _million_run(stale=1, late=0, missed=224)
    problems = soak._accounting(svc, emu, tel, 1_000_000)
    assert any(p.startswith("service: 224 missed") for p in problems), problems
