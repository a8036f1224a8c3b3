"""``meshimp bench hil``: the emulator in realtime timing and the service over UDP, beside
a bare reference: two processes exchanging the same datagrams, with no work.

A cycle is on time when its answer arrives within the period of its state (the
emulator's realtime deadline). Both pairs run the same authenticated UDP transport,
the same absolute schedule and the same deadline; the reference's controller answers
each state with a torque frame it encoded before the run, its arm steps no physics.
What the reference misses, this machine took away; what ours misses beyond that, our
start-up or our cycle did.

Run under ``chrt -f P`` (as ``meshimp bench bridge`` is for the deployed set-up), each of
the four processes gets SCHED_FIFO priority P for its loop, not for its start-up (the
service's takes minutes of CPU while its kernels load, which at a real-time priority
would starve everything else on the machine): the service through its
``realtime.priority``, the emulator once the service is built, the reference's two
after opening their links. Without it all run at the normal priority.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from meshimp.loopback import hands_on_config

WARM_S = 0.5  # after the drives enable: the start-up share, reported apart
T_WD = 0.003  # the drive's watchdog: this long without an answer trips it


def _priority() -> int | None:
    """The SCHED_FIFO priority this process runs at (``chrt -f P``), else None."""
    if os.sched_getscheduler(0) != os.SCHED_FIFO:
        return None
    return int(os.sched_getparam(0).sched_priority)


def _normal() -> None:  # pragma: no cover - runs in the child before exec
    """A child's start-up at the normal priority, whatever this process runs at."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _realtime(priority: int | None, pid: int = 0) -> None:
    if priority is not None:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))


def _config(tmp: Path, rate_hz: float, wait_factor: float, priority: int | None) -> Path:
    cfg = hands_on_config(tmp, rate_hz)
    cfg |= {
        # the deployed limits (deploy/service.yaml), not the lockstep tests' long waits
        "watchdog": {"wait_factor": wait_factor},
        "emulator": {"timing": "realtime", "t_wd": T_WD, "k_object": 3000},
        "realtime": {"cpu_latency_us": 0, "priority": priority},
        "control_socket": str(tmp / "ctl.sock"),  # (there once the service is built)
    }
    p = tmp / "hil.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _trips(answered: np.ndarray, rate_hz: float) -> int:
    """Runs of unanswered cycles long enough to trip the drive's watchdog."""
    need = int(T_WD * rate_hz) + 1
    trips = run = 0
    for a in answered:
        run = 0 if a else run + 1
        trips += run == need
    return trips


def _ours(
    config: Path, tmp: Path, rate_hz: float, seconds: float, priority: int | None
) -> dict[str, Any]:
    truth = tmp / "truth.json"
    py = [sys.executable, "-m", "meshimp"]
    sim = subprocess.Popen(
        [*py, "sim", "--config", str(config), "--truth", str(truth)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_normal,
    )
    service = subprocess.Popen(
        [*py, "run", "--config", str(config), "--enable", "--duration", repr(seconds + WARM_S)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_normal,
    )
    if priority is not None:  # the emulator's start-up is over by the time the service's is
        end = time.monotonic() + 600
        while not (tmp / "ctl.sock").exists() and service.poll() is None:
            if time.monotonic() > end:
                break
            time.sleep(0.1)
        _realtime(priority, sim.pid)
    out, err = service.communicate(timeout=600)
    run = subprocess.CompletedProcess(service.args, service.returncode, out, err)
    sim.send_signal(signal.SIGTERM)
    emu = json.loads(sim.communicate(timeout=60)[0])
    try:
        status = json.loads(run.stdout)
    except ValueError:
        status = {"faults": 1, "last_fault": run.stderr.strip()[-300:]}
    tr = json.loads(truth.read_text())
    enabled = np.array(tr["enabled"], bool)
    answered = np.array(tr["answered"], bool)[enabled]
    warm = int(WARM_S * rate_hz)
    return {
        "on_time": float(answered[warm:].mean()) if answered.size > warm else 0.0,
        "startup_on_time": float(answered[:warm].mean()) if answered.size else 0.0,
        "cycles": int(answered.size),
        "faults": int(status["faults"]) + int(bool(emu["watchdog"])),
        "last_fault": status.get("last_fault"),
        "watchdog_trips": _trips(answered, rate_hz),
        "resyncs": emu["resyncs"],
    }


def _reference(config: Path, tmp: Path, rate_hz: float, seconds: float) -> dict[str, Any]:
    out = tmp / "reference.json"
    me = [sys.executable, "-m", "meshimp.bench.hil"]
    ctl = subprocess.Popen([*me, "ref-controller", str(config)], preexec_fn=_normal)
    time.sleep(0.5)  # (it binds its socket; a state before that is the arm's start-up)
    arm = subprocess.run(
        [*me, "ref-arm", str(config), repr(seconds + WARM_S), str(out)],
        timeout=600,
        preexec_fn=_normal,
    )
    ctl.send_signal(signal.SIGTERM)
    ctl.wait(10)
    if arm.returncode != 0:
        raise RuntimeError("the reference arm failed")
    answered = np.array(json.loads(out.read_text())["answered"], bool)
    warm = int(WARM_S * rate_hz)
    return {
        "on_time": float(answered[warm:].mean()),
        "startup_on_time": float(answered[:warm].mean()),
        "cycles": int(answered.size),
        "watchdog_trips": _trips(answered, rate_hz),
    }


def run(rate_hz: float, seconds: float, wait_factor: float = 1.0) -> dict[str, Any]:
    """The reference first, then ours, on the same config and ports; ``wait_factor``:
    the service's ``watchdog.wait_factor`` (the deployed 1.0 by default). ``priority``
    (in the result): the SCHED_FIFO priority of the loops, this process's own."""
    from meshimp.schema import load

    priority = _priority()
    with tempfile.TemporaryDirectory(prefix="meshimp-bench-hil-") as scratch:
        tmp = Path(scratch)
        config = _config(tmp, rate_hz, wait_factor, priority)
        load(config)  # refused here in a line (a --wait-factor too wide), not in each child
        ref = _reference(config, tmp, rate_hz, seconds)
        ours = _ours(config, tmp, rate_hz, seconds, priority)
    return {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "wait_factor": wait_factor,
        "priority": priority,
        "on_time": ours["on_time"],
        "reference_on_time": ref["on_time"],
        "faults": ours["faults"],
        "last_fault": ours["last_fault"],
        "startup_on_time": ours["startup_on_time"],
        "reference_startup_on_time": ref["startup_on_time"],
        "watchdog_trips": ours["watchdog_trips"],
        "reference_watchdog_trips": ref["watchdog_trips"],
        "cycles": ours["cycles"],
        "reference_cycles": ref["cycles"],
        "resyncs": ours["resyncs"],
    }


# -- the reference's two processes -------------------------------------------------------


def _ref_controller(config: Path) -> None:
    from meshimp.bridge import protocol as P
    from meshimp.bridge.transport import open_link
    from meshimp.schema import load

    cfg = load(config)
    link = open_link(cfg.bus, "controller")
    _realtime(cfg.realtime.priority)
    answers = [P.encode_torque(P.TorqueFrame(s, 0, np.zeros(P.N_JOINTS))) for s in range(256)]
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    while not stop:
        frame = link.recv(0.1)
        if frame is not None and frame[0] == P.STATE_ID:
            link.send(P.TORQUE_ID, answers[frame[1][0]])
    link.close()


def _ref_arm(config: Path, seconds: float, out: Path) -> None:
    from meshimp.bridge import protocol as P
    from meshimp.bridge.transport import open_link
    from meshimp.schema import load

    cfg = load(config)
    link = open_link(cfg.bus, "arm")
    _realtime(cfg.realtime.priority)
    dt = 1.0 / cfg.control.rate_hz
    z = np.zeros(P.N_JOINTS)
    states = [P.encode_state(P.ArmState(s, 0, z, z, z, np.zeros(6))) for s in range(256)]
    n = int(seconds * cfg.control.rate_hz)
    answered = np.zeros(n, bool)
    seq, i, tick = 0, -1, -float("inf")
    while i < n - 1:
        tick += dt  # the emulator's realtime schedule, resynchronized when behind
        now = time.monotonic()
        if now - tick >= dt:
            tick = now
        link.send(P.STATE_ID, states[seq])
        deadline, got = tick + dt, False
        while (left := deadline - time.monotonic()) > 0:
            frame = link.recv(left)
            if frame is None:
                break
            if frame[0] == P.TORQUE_ID and frame[1][0] == seq:
                got = True
                break
        if i >= 0 or got:  # counting from the controller's first answer
            i += 1
            answered[i] = got
        seq = (seq + 1) % 256
        time.sleep(max(deadline - time.monotonic(), 0.0))
    link.close()
    out.write_text(json.dumps({"answered": answered.tolist()}))


if __name__ == "__main__":
    if sys.argv[1] == "ref-controller":
        _ref_controller(Path(sys.argv[2]))
    else:
        _ref_arm(Path(sys.argv[2]), float(sys.argv[3]), Path(sys.argv[4]))
