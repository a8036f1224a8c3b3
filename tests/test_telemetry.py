"""Telemetry: the shared-memory ring (bounded, ordered, wraps) and its writer process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main
from bridge.telemetry import TelemetryRing, TelemetryWriter


def _put(ring: TelemetryRing, i: int, n_task: int = 5, wrench: bool = True) -> bool:
    return ring.put(
        0.001 * i,
        i % 256,
        np.full(7, i, float),
        np.full(7, -i, float),
        np.arange(n_task) + i,
        np.arange(n_task) - i,
        np.full(6, 0.5 * i) if wrench else None,
    )


def test_ring_keeps_order_wraps_and_refuses_when_full() -> None:
    ring = TelemetryRing(4)
    try:
        assert all(_put(ring, i) for i in range(4))
        assert not _put(ring, 4)  # full: dropped, nothing overwritten
        assert [r["seq"] for r in ring.take()] == [0, 1, 2, 3]
        for i in range(5, 11):  # across the end of the buffer, emptied as it goes
            assert _put(ring, i, n_task=6 if i % 2 else 5, wrench=i % 3 != 0)
            (rec,) = ring.take()
            assert rec["seq"] == i and rec["t"] == pytest.approx(0.001 * i)
            assert rec["q"] == [float(i)] * 7 and rec["tau"] == [float(-i)] * 7
            n = 6 if i % 2 else 5
            assert rec["rho"] == list(np.arange(n) + float(i))
            assert rec["rho_d"] == list(np.arange(n) - float(i))
            assert rec["wrench"] == ([0.5 * i] * 6 if i % 3 else None)
        assert ring.take() == []
        with pytest.raises(ValueError, match="7 task coordinates; a record holds 6"):
            _put(ring, 11, n_task=7)
        assert ring.take() == []  # nothing half-written
    finally:
        ring.close()
    assert not os.path.exists(ring.path)


def test_writer_process_writes_every_record_by_close(tmp_path: Path) -> None:
    out = tmp_path / "telemetry.jsonl"
    writer = TelemetryWriter(out, capacity=64)
    cpus = os.sched_getaffinity(0)
    writer.keep_off({min(cpus)})
    if len(cpus) > 1:  # (with one CPU it stays where it is)
        assert min(cpus) not in os.sched_getaffinity(writer.pid)
    sent = 0
    for i in range(500):  # more than the ring holds: the writer empties it meanwhile
        while not _put(writer.ring, i):
            pass
        sent += 1
    writer.close()
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(recs) == sent == 500
    assert [r["seq"] for r in recs] == [i % 256 for i in range(500)]
    assert recs[-1]["wrench"] == [249.5] * 6


def test_writer_of_a_dead_service_finishes_and_removes_the_ring(tmp_path: Path) -> None:
    """A service killed without closing (SIGKILL, os._exit): its writer still writes
    what was in the ring, removes the ring's file and ends."""
    out = tmp_path / "telemetry.jsonl"
    service = textwrap.dedent(
        f"""
        import os, numpy as np
        from pathlib import Path
        from bridge.telemetry import TelemetryWriter
        w = TelemetryWriter(Path({str(out)!r}), 16)
        for i in range(3):
            w.ring.put(i, i, np.zeros(7), np.zeros(7), np.zeros(5), np.zeros(5), None)
        print(w.ring.path, w.pid, flush=True)
        os._exit(0)
        """
    )
    done = subprocess.run([sys.executable, "-c", service], capture_output=True, text=True)
    ring_path, pid = done.stdout.split()
    deadline = time.monotonic() + 30  # (a hang guard: the writer polls every 2 ms)
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{pid}").exists(), "the orphaned writer did not end"
    assert not Path(ring_path).exists()
    assert [json.loads(line)["seq"] for line in out.read_text().splitlines()] == [0, 1, 2]


def test_a_writer_that_fails_is_reported(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    writer = TelemetryWriter(tmp_path, capacity=4)  # a directory: the writer cannot open it
    writer.close()
    assert f"telemetry writer ended with exit code 1: {tmp_path} is incomplete" in caplog.text


def test_run_refuses_a_telemetry_path_it_cannot_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "missing-dir" / "t.jsonl"
    assert main(["run", "--config", "config/hands_on.yaml", "--telemetry", str(bad)]) == 2
    assert f"--telemetry {bad}: No such file or directory" in capsys.readouterr().err
