"""A lockstep pair whose service never reaches its ``--duration`` (the sim stopped, here
for good: SIGSTOP before its first state) fails with the service's own status, not a
bare ``TimeoutExpired``: ``meshimp run --enable`` waits for the arm's first state however
late (no FAULT, no arm time), and a pair that crawls under stalls looked the same."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import pytest

from tests.services import ended, hil_config, meshimp, reaped, ride_out_stalls

START_S = 600.0  # (a lower bound: its build, cold caches on a loaded machine)


@pytest.fixture()
def pair(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], subprocess.Popen[str]]]:
    """A sim stopped (SIGSTOP) before it sent anything, and its service up (INACTIVE)."""
    config = ride_out_stalls(hil_config(tmp_path))
    sim = meshimp("sim", "--config", str(config))
    os.kill(sim.pid, signal.SIGSTOP)
    run = meshimp("-v", "run", "--config", str(config), "--enable", "--duration", "1.0")
    try:
        assert run.stderr is not None
        said: list[str] = []
        started = threading.Event()

        def read(stream: IO[str]) -> None:  # (a thread: a service hung says nothing)
            for line in stream:
                said.append(line)
                if "-> inactive" in line:
                    started.set()
                    return

        threading.Thread(target=read, args=(run.stderr,), daemon=True).start()
        if not started.wait(START_S):
            raise AssertionError(
                f"the service did not start in {START_S:g} s: {''.join(said)[-2000:]}"
            )
        yield run, sim
    finally:
        with reaped(run, sim):
            pass


def test_a_service_that_does_not_end_fails_with_its_status_and_the_sims(
    pair: tuple[subprocess.Popen[str], subprocess.Popen[str]],
) -> None:
    run, sim = pair
    with pytest.raises(AssertionError) as failed:
        ended(run, sim, timeout=5.0)  # (a lower bound: the service never ends here)
    said = str(failed.value)
    print(f"\n{said}")
    assert "did not end within 5 s" in said
    # the service's status: it never took a state, nor left INACTIVE but at its end
    assert '"cycles": 0' in said and "inactive -> finalized" in said
    assert "sim:" in said  # and the sim's summary, or why there is none
    assert run.poll() is not None and sim.poll() is not None  # neither left running
