"""``meshimp demo``: emulator and service as two processes over UDP loopback (lockstep),
the seed's Lissajous scan (eq. 23) at a negative distance, a summary, plots and a Rerun
recording."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from meshimp.bridge.udp import write_key
from meshimp.config import path as data_path
from meshimp.geometry.errors import shown
from meshimp.geometry.io import create
from meshimp.loopback import free_port

DEMO_CONFIG = data_path("demo.yaml")
CONTACT_N = 0.2  # force above which the probe counts as in contact
SETTLE_S = 3.0  # the probe's landing and the mode's approach: not scored


class DemoError(RuntimeError):
    """The demo ran, but produced nothing to score (the message says why)."""


def loopback_config(tmp: Path, source: Path = DEMO_CONFIG) -> Path:
    """The config ``source`` (the demo's, or an experiment's) written into ``tmp`` with a
    fresh key and free loopback ports, its robot and mesh paths made absolute."""
    cfg = yaml.safe_load(source.read_text())
    key = tmp / "udp.key"
    write_key(key)
    for section, field in (("robot", "model"), ("surface", "mesh")):
        cfg[section][field] = str(source.parent / cfg[section][field])  # relative to the file
    cfg["bus"].update(
        local=["127.0.0.1", free_port()], peer=["127.0.0.1", free_port()], key_file=str(key)
    )
    p = tmp / source.name
    p.write_text(yaml.safe_dump(cfg))
    return p


def _spawn(*args: str, log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "meshimp", *args],
        stdout=create(log, "wb"),
        stderr=subprocess.STDOUT,
    )


def _log_tail(log: Path, lines: int = 5) -> str:
    try:
        text = log.read_text(errors="replace").strip().splitlines()
    except OSError:
        return "    (no log)"
    return "\n".join(f"    {line}" for line in text[-lines:]) or "    (the log is empty)"


def _exit_reason(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def _died(name: str, command: str, proc: subprocess.Popen[bytes], log: Path) -> DemoError:
    code = proc.wait()
    return DemoError(
        f"the {name} (meshimp {command}) {_exit_reason(code)} before the scan ended; "
        f"the end of {shown(log)}:\n{_log_tail(log)}"
    )


def _last_json(log: Path) -> dict[str, Any] | None:
    """The status a process printed last, None if its log does not end with one."""
    try:
        lines = log.read_text(errors="replace").strip().splitlines()
        last = json.loads(lines[-1]) if lines else None
    except (OSError, ValueError):
        return None
    return last if isinstance(last, dict) else None


def contact_losses(force: NDArray[np.float64]) -> int:
    """How often the contact force (N, a time series) fell from above ``CONTACT_N``."""
    touching = force > CONTACT_N
    return int(np.sum(touching[:-1] & ~touching[1:]))


def summarize(
    telemetry: list[dict[str, Any]],
    truth: dict[str, Any],
    approach_s: float,
    service: dict[str, Any],
    emulator: dict[str, Any],
) -> dict[str, Any]:
    t = np.array([r["t"] for r in telemetry])
    if not np.any(t > approach_s):
        ran = f"ends at {t[-1]:.1f} s" if len(t) else "is empty"
        raise DemoError(
            f"nothing to score: the service's telemetry {ran}, the scan is scored after "
            f"{approach_s:g} s (service: {service['faults']} faults, last: "
            f"{service.get('last_fault')})"
        )
    rho = np.array([r["rho"] for r in telemetry])
    rho_d = np.array([r["rho_d"] for r in telemetry])
    scan = t > approach_s
    err = (rho - rho_d)[scan]
    force = np.array(truth["contact_force"])
    ft = np.array(truth["t"])
    f_scan = force[(ft > approach_s) & (ft <= t[-1])]
    return {
        "rmse_s1_mm": float(np.sqrt(np.mean(err[:, 0] ** 2)) * 1e3),
        "rmse_s2_mm": float(np.sqrt(np.mean(err[:, 1] ** 2)) * 1e3),
        "rmse_d_mm": float(np.sqrt(np.mean(err[:, 2] ** 2)) * 1e3),
        "force_mean_N": float(f_scan.mean()),
        "force_std_N": float(f_scan.std()),
        "contact_loss_events": contact_losses(f_scan),
        "cycles": int(service["cycles"]),
        "deadline_misses": int(service["missed"] + emulator.get("missed", 0)),
        "faults": int(service["faults"]),
    }


def plots(out: Path, telemetry: list[dict[str, Any]], truth: dict[str, Any]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["t"] for r in telemetry])
    rho = np.array([r["rho"] for r in telemetry]) * 1e3
    rho_d = np.array([r["rho_d"] for r in telemetry]) * 1e3
    tip = np.array(truth["tip"])
    files = []
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
    ax[0].plot(rho_d[:, 0], rho_d[:, 1], "k--", lw=1, label="desired")
    ax[0].plot(rho[:, 0], rho[:, 1], "C0", lw=1, label="actual")
    ax[0].set(xlabel="s1 (mm)", ylabel="s2 (mm)", title="Lissajous in s (eq. 23)", aspect="equal")
    ax[0].legend()
    sc = ax[1].scatter(
        tip[::20, 0] * 1e3, tip[::20, 1] * 1e3, c=tip[::20, 2] * 1e3, s=2, cmap="viridis"
    )
    ax[1].set(
        xlabel="x (mm)",
        ylabel="y (mm)",
        title="tool tip on the phantom (base frame)",
        aspect="equal",
    )
    fig.colorbar(sc, ax=ax[1], label="z (mm)")
    fig.tight_layout()
    files.append(out / "trajectory.png")
    save_figure(fig, files[-1])
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, rho_d[:, 2], "k--", lw=1, label="d desired")
    ax[0].plot(t, rho[:, 2], "C0", lw=1, label="d")
    ax[0].set(ylabel="d (mm)")
    ax[0].legend()
    ft = np.array(truth["t"])
    ax[1].plot(ft, truth["contact_force"], "C3", lw=1)
    ax[1].set(xlabel="t (s)", ylabel="contact force (N)", title="emulator ground truth")
    fig.tight_layout()
    files.append(out / "distance_force.png")
    save_figure(fig, files[-1])
    plt.close(fig)
    return files


def run_pair(
    config: Path,
    out: Path,
    duration: float,
    progress: Callable[[float, float], None],
    recording: bool = True,
) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Emulator and service on ``config`` (``loopback_config``'s) for ``duration`` s of
    arm time, their logs, ground truth and telemetry (JSON lines, and a Rerun recording
    if ``recording``) written into ``out``; ``progress(arm_seconds_done, wall_seconds)``
    is called every second. Returns the telemetry records, the emulator's ground truth
    and the last status of service and emulator."""
    truth_path, tele_path = out / "truth.json", out / "telemetry.jsonl"
    tele_path.unlink(missing_ok=True)  # a last run's: the progress would count its lines
    sim = _spawn("sim", "--config", str(config), "--truth", str(truth_path), log=out / "sim.log")
    sinks = ["--telemetry", str(tele_path)]
    if recording:
        sinks += ["--telemetry", str(out / "telemetry.rrd")]
    svc = _spawn(
        "run",
        "--config",
        str(config),
        "--enable",
        "--duration",
        str(duration),
        *sinks,
        log=out / "service.log",
    )
    rate = yaml.safe_load(config.read_text())["control"]["rate_hz"]
    t0 = time.monotonic()
    try:
        while svc.poll() is None:
            if sim.poll() is not None:  # the service would wait for states for ever
                raise _died("emulator", "sim", sim, out / "sim.log")
            time.sleep(1.0)
            done = sum(1 for _ in open(tele_path)) / rate if tele_path.exists() else 0.0
            progress(done, time.monotonic() - t0)
        service = _last_json(out / "service.log")
        if service is None:
            raise _died("service", "run", svc, out / "service.log")
        sim.send_signal(signal.SIGTERM)
        sim.wait(timeout=120)
        emulator = _last_json(out / "sim.log")
        if emulator is None:
            raise _died("emulator", "sim", sim, out / "sim.log")
    finally:
        for proc in (svc, sim):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    telemetry = [json.loads(line) for line in open(tele_path)]
    return telemetry, json.loads(truth_path.read_text()), service, emulator


def run(out: Path, duration: float, progress: Callable[[float, float], None]) -> dict[str, Any]:
    """Run the demo; ``progress(arm_seconds_done, wall_seconds)`` is called every second."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmpdir:
        cfg = loopback_config(Path(tmpdir))
        telemetry, truth, service, emulator = run_pair(cfg, out, duration, progress)
    summary = summarize(telemetry, truth, SETTLE_S, service, emulator)
    summary["plots"] = [p.name for p in plots(out, telemetry, truth)]
    with create(out / "summary.json") as fh:
        json.dump(summary, fh, indent=2)
    return summary


def save_figure(fig: Any, path: Path) -> None:
    """``fig`` as a PNG at ``path``, opened by ``create`` (matplotlib would follow a
    symlink planted there)."""
    with create(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=120)
