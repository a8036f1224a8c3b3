"""The benchmark commands run end to end and print what docs/benchmarks.md records
(their numbers are not asserted: timing belongs in benchmarks, not tests)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from meshimp import realtime
from meshimp.bench.reference import l2_bytes
from meshimp.cli import main


def _row(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict[str, Any]:
    assert main(argv) == 0
    row: dict[str, Any] = json.loads(capsys.readouterr().out)
    for key, value in row.items():
        if key.endswith("_us") and key != "cpu_latency_us":  # times (that one: a setting)
            assert math.isfinite(value) and value > 0, key
    return row


def test_bench_controller_json(capsys: pytest.CaptureFixture[str]) -> None:
    row = _row(capsys, ["bench", "controller", "--cycles", "300", "--json"])
    assert row["cycles"] == 300 and row["tracking"] is False and row["tracking_active"] is False
    assert {"median_us", "p99_us", "geometry_share", "reference_median_us"} <= set(row)
    assert {"cold_median_us", "geometry_cold_median_us", "reference_cold_median_us"} <= set(row)
    # twice the L2 cache this machine's kernel reports (2 MiB per core here)
    assert row["evict_bytes"] == 2 * l2_bytes() and l2_bytes() % 1024 == 0
    assert isinstance(row["memory_locked"], bool)
    assert row["cpu"] == (
        max(os.sched_getaffinity(0)) if len(os.sched_getaffinity(0)) > 1 else None
    )


def test_bench_controller_with_the_tracking_feedforward(capsys: pytest.CaptureFixture[str]) -> None:
    row = _row(capsys, ["bench", "controller", "--cycles", "300", "--tracking", "--json"])
    assert row["cycles"] == 300 and row["tracking"] is True and row["tracking_active"] is True


def test_bench_bridge_json(capsys: pytest.CaptureFixture[str]) -> None:
    """Two processes over UDP, state blocks interleaved with bare round trips: every
    state answered (the blocks stay paired), no fault."""
    affinity = os.sched_getaffinity(0)
    row = _row(capsys, ["bench", "bridge", "--cycles", "300", "--busy-poll", "--json"])
    assert row["cycles"] == 300 and row["faults"] == 0
    assert {"median_us", "p99_us", "reference_median_us", "reference_p99_us"} <= set(row)
    assert isinstance(row["memory_locked"], bool)
    # held as the deployed service holds it, where this user may (root here)
    if os.access(realtime.CPU_LATENCY_DEVICE, os.W_OK):
        assert row["cpu_latency_us"] == 0
    if len(os.sched_getaffinity(0)) >= 2:  # one CPU each, and this process's set restored
        assert row["cpus"]["service"] != row["cpus"]["arm"]
    assert os.sched_getaffinity(0) == affinity


def test_bench_bridge_allow_idle_makes_no_request(capsys: pytest.CaptureFixture[str]) -> None:
    before = realtime.cpu_latency_in_force()
    if before is None:
        pytest.skip(f"{realtime.CPU_LATENCY_DEVICE} not readable here; CI runs as root")
    row = _row(capsys, ["bench", "bridge", "--cycles", "300", "--allow-idle", "--json"])
    assert row["faults"] == 0 and row["cpu_latency_us"] == before


def test_bench_bridge_under_sched_fifo() -> None:
    """`chrt -f N meshimp bench bridge --busy-poll` (how deploy/README.md says to measure
    a real-time service) completes: the arm, spawned by a SCHED_FIFO spinner, takes none
    of its priority (it did, and the two spun each other out of the CPUs)."""
    if subprocess.run(["chrt", "-f", "10", "true"], capture_output=True).returncode != 0:
        pytest.skip("SCHED_FIFO not permitted to this user; CI runs as root, where it is")
    cmd = ["chrt", "-f", "10", sys.executable, "-m", "meshimp", "bench", "bridge"]
    out = subprocess.run(
        [*cmd, "--cycles", "300", "--busy-poll", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["faults"] == 0


def _arm_bound(pid: int) -> bool:
    """Whether ``pid``'s multiprocessing child holds its two UDP sockets (the arm's link
    and its bare reference: the harness's pipes are pipes, not sockets)."""
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            if b"spawn_main" not in Path(f"/proc/{child}/cmdline").read_bytes():
                continue
            fds = list(Path(f"/proc/{child}/fd").iterdir())
            return sum(os.readlink(fd).startswith("socket:") for fd in fds) >= 2
        except FileNotFoundError:
            continue
    return False


def test_bench_bridge_rides_out_a_stalled_service() -> None:
    """The service process stopped for 1.5 s once its arm process has bound its link (a
    real-time throttle takes 50 ms a second from a SCHED_FIFO spinner, a loaded host more):
    the arm waits for its session, where it sent its first state one hello interval after
    the service's last word and gave up (CI: "state 1: not sent")."""
    cmd = [sys.executable, "-m", "meshimp", "bench", "bridge", "--cycles", "300", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        give_up = time.monotonic() + 240.0
        while not _arm_bound(proc.pid):
            assert proc.poll() is None and time.monotonic() < give_up, "no arm process"
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(proc.pid, signal.SIGCONT)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:  # (a failed wait: not left running, nor stopped)
            os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert json.loads(out)["cycles"] == 300


def _locked_kb() -> int:
    status = Path("/proc/self/status").read_text()
    return int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("VmLck:")))


def test_locked_memory_locks_for_the_duration_only() -> None:
    """The benchmarks lock memory as the deployed service does, and give it back."""
    with realtime.locked_memory() as refused:
        locked = _locked_kb()
    if refused is not None:
        pytest.skip(f"mlockall refused here ({refused}); CI runs as root, where it is not")
    assert locked > 10_000 and _locked_kb() == 0


def test_pinned_for_the_duration_only() -> None:
    here = os.sched_getaffinity(0)
    with realtime.pinned() as cpu:
        inside = os.sched_getaffinity(0)
    assert os.sched_getaffinity(0) == here
    assert inside == ({cpu} if len(here) > 1 else here)


def test_cpu_latency_request_holds_for_the_duration_only() -> None:
    before = realtime.cpu_latency_in_force()
    if before is None or not os.access(realtime.CPU_LATENCY_DEVICE, os.W_OK):
        pytest.skip(f"no access to {realtime.CPU_LATENCY_DEVICE}; CI runs as root, with it")
    with realtime.cpu_latency(7) as refused:
        inside = realtime.cpu_latency_in_force()
    assert refused is None and inside == min(before, 7)
    assert realtime.cpu_latency_in_force() == before
    with realtime.cpu_latency(None) as refused:
        assert refused is None and realtime.cpu_latency_in_force() == before


def test_cpu_latency_refused_names_the_setting_and_the_device() -> None:
    """As the unit's unprivileged user without the udev rule (deploy/README.md)."""
    if os.geteuid() != 0:
        pytest.skip("acting as another user needs root; CI runs as root")
    os.seteuid(65534)  # nobody; the real uid stays root, so this is undone below
    try:
        with realtime.cpu_latency(0) as refused:
            pass
    finally:
        os.seteuid(0)
    assert refused == (
        "realtime.cpu_latency_us 0: /dev/cpu_dma_latency: Permission denied; "
        "the service's user needs write access to it (deploy/README.md)"
    )


def test_bench_host_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "host", "--seconds", "0.2", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["seconds"] == 0.2 and row["gaps_per_s"] >= 0 and 0 <= row["lost_share"] < 1


def test_bench_telemetry_json(capsys: pytest.CaptureFixture[str]) -> None:
    """Both sinks, JSON lines (the reference) and Rerun, fed the same records."""
    assert main(["bench", "telemetry", "--seconds", "0.2", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["seconds"] == 0.2 and row["rate_hz"] == 3000 and row["read_every"] == 6
    for sink in ("json_lines", "rerun"):
        r = row[sink]
        assert r["cpu_share"] > 0 and r["cpu_us_per_record"] > 0, sink
        assert 0 < r["read_median_us"] <= r["read_p99_us"], sink


@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["bench", "host", "--seconds", "0"], "--seconds: 0 is not a finite number > 0"),
        (["bench", "telemetry", "--seconds", "0"], "--seconds: 0 is not a finite number > 0"),
        (["bench", "controller", "--cycles", "-1"], "--cycles: -1 is not > 0"),
        (["bench", "bridge", "--cycles", "0"], "--cycles: 0 is not > 0"),
        (["bench", "geometry", "--points", "0"], "--points: 0 is not > 0"),
        (["bench", "socketcan", "--frames", "x"], "--frames: invalid"),
        (["demo", "--duration", "nan"], "--duration: nan is not a finite number > 0"),
        (["demo", "--duration", "inf"], "--duration: inf is not a finite number > 0"),
        (["run", "--config", "x.yaml", "--duration", "1e309"], "--duration: 1e309 is not a"),
        (["experiment", "III-A", "--seconds", "inf"], "--seconds: inf is not a finite"),
    ],
)
def test_bad_counts_are_usage_errors(
    capsys: pytest.CaptureFixture[str], argv: list[str], why: str
) -> None:
    """Not a traceback from an empty sample: argparse names the flag and exits 2."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and why in capsys.readouterr().err
