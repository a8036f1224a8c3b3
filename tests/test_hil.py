"""Hardware-in-the-loop: the emulator and the service as separate OS processes over UDP
loopback (lockstep), each started with its own `meshimp` command."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from meshimp import demo, realtime
from meshimp.bridge import ctl
from meshimp.hw_sim.emulator import Emulator, EmulatorConfig
from meshimp.hw_sim.faults import Injection, Injector
from tests.recordings import columns
from tests.services import (
    demo_rides_out_stalls,
    ended,
    hil_config,
    meshimp,
    reaped,
    ride_out_stalls,
    stop,
)
from tests.test_emulator_timing import Clock, ScriptedController, clock  # noqa: F401 - the fixture

ROOT = Path(__file__).resolve().parent.parent
FORCE = 3.0


@pytest.fixture(autouse=True)
def _none_left_running(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every process a test here starts is killed and reaped when the test ends, however
    it ends: a sim runs until it is stopped (``stop``), and a failure before that left
    it stepping for good."""
    started: list[subprocess.Popen[str]] = []
    start = meshimp

    def spawn(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
        started.append(start(*args, env=env))
        return started[-1]

    monkeypatch.setitem(globals(), "meshimp", spawn)
    yield
    with reaped(*started):
        pass


@pytest.fixture()
def config(tmp_path: Path) -> Path:
    """The lockstep pair's config, its waits as deployed: 0.3 s without either process
    FAULTs (the fixture other files import). Tests here that are not about timing or
    the watchdogs take ``patient``."""
    return hil_config(tmp_path, force=FORCE)


@pytest.fixture()
def patient(config: Path) -> Path:
    """The lockstep pair's config with the waits that ride out a second without either
    process (``tests.services.RIDE_OUT_S``)."""
    return ride_out_stalls(config)


def _start_service(config: Path, *args: str) -> subprocess.Popen[str]:
    """``meshimp run --enable``, returned once it listens (lifecycle -> inactive)."""
    run = meshimp("-v", "run", "--config", str(config), "--enable", *args)
    assert run.stderr is not None
    said = []
    for line in run.stderr:
        said.append(line)
        if "-> inactive" in line:
            return run
    raise AssertionError(f"the service did not start: {''.join(said)[-2000:]}{run.communicate()}")


def _with(config: Path, **sections: dict[str, object]) -> Path:
    cfg = yaml.safe_load(config.read_text())
    for name, values in sections.items():
        cfg[name] = {**cfg.get(name, {}), **values}
    config.write_text(yaml.safe_dump(cfg))
    return config


def _truth(path: Path) -> dict[str, np.ndarray]:
    return {k: np.array(v) for k, v in json.loads(path.read_text()).items()}


def test_hands_on_holds_the_force_and_a_hand_slides_the_probe(
    patient: Path, tmp_path: Path
) -> None:
    config = patient
    push = {"start": 2.0, "end": 2.5, "force": [0.0, 10.0, 0.0]}  # a hand, 10 N sideways
    _with(config, emulator={"hand": [push]})
    truth = tmp_path / "truth.json"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    run = meshimp("run", "--config", str(config), "--enable", "--duration", "3.4")
    out, err, _ = ended(run, sim)
    status = json.loads(out)
    assert status["faults"] == 0, err
    tr = _truth(truth)
    t, tip, pen = tr["t"], tr["tip"], tr["penetration"]
    settled = (t > 1.5) & (t < 2.0)
    assert np.abs(tr["contact_force"][settled] - FORCE).max() < 0.1 * FORCE
    assert pen[settled].mean() == pytest.approx(FORCE / 3000, rel=0.1)
    pushed = (t > 2.0) & (t < 3.3)
    slid = tip[pushed, 1].max() - tip[settled, 1].mean()
    print(
        f"\nslid {slid * 1e3:.1f} mm, penetration {pen[pushed].min() * 1e3:.2f}"
        f"..{pen[pushed].max() * 1e3:.2f} mm"
    )
    assert slid > 0.01  # s is free in hands-on: the hand moves the probe along
    assert np.abs(pen[pushed] - FORCE / 3000).max() < 0.002  # d held within 2 mm


def test_a_rerun_recording_draws_the_probe_where_the_emulator_has_it(
    patient: Path, tmp_path: Path
) -> None:
    """``meshimp run --telemetry F.rrd``: the service's recording (tool poses from the
    measured q through its own robot model) against the emulator's MuJoCo truth of the
    tip, at the same arm times."""
    config, truth, rrd = patient, tmp_path / "truth.json", tmp_path / "telemetry.rrd"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    run = _start_service(config, "--duration", "2.0", "--telemetry", str(rrd))
    out, err, _ = ended(run, sim)
    status = json.loads(out)
    assert status["faults"] == 0 and status["telemetry_drops"] == 0, err
    tr = _truth(truth)
    tip = columns(rrd, "/world/tip")
    step = np.rint(np.array([x.total_seconds() for x in tip["time"]]) * 3000).astype(int)
    p = np.array([row[0] for row in tip["positions"]])
    # every ACTIVE cycle, 3 kHz: a state the service skipped (stale behind a newer one
    # after a stall of the service) is a missed cycle, not a record
    skipped = np.diff(step) - 1
    assert skipped.min() >= 0 and skipped.sum() <= status["missed"] and len(step) > 5000
    # The service counts arm time from the first state it reads; the emulator had been
    # stepping (braked) before that: find the emulator step of the service's first cycle.
    truth_tip = tr["tip"]
    errors = [
        np.abs(p - truth_tip[step + m]).max() for m in range(-step[0], len(truth_tip) - step[-1])
    ]
    assert min(errors) < 1e-5, f"{min(errors)} m at best"  # (float32 in the recording)
    d = np.array(columns(rrd, "/task/d")["scalars"])
    # settled: d at the force's penetration f / k_O, d_d deeper by the spring's f / k_d
    assert d[-1] == pytest.approx([-FORCE / 3000, -FORCE / 3000 - FORCE / 1000], abs=2e-4)


def _voluntary_switches(pid: int) -> int:
    """Times the process's main thread (the loop) gave up the CPU by blocking."""
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(ln for ln in status.splitlines() if ln.startswith("voluntary_ctxt")).split()[1])


def test_a_busy_polling_service_never_sleeps_and_holds_the_force(
    patient: Path, tmp_path: Path
) -> None:
    """``realtime.busy_poll`` on the last CPU: while states arrive, the loop never blocks
    (a waiting loop blocks once a cycle, some hundreds in the window here), and the
    probe reaches the force as with a waiting loop. ``realtime.cpu_latency_us`` holds
    while the service runs, and ends with it."""
    config, cpu = patient, max(os.sched_getaffinity(0))
    _with(config, realtime={"busy_poll": True, "cpus": [cpu], "cpu_latency_us": 3})
    before = realtime.cpu_latency_in_force()  # None: not readable by this user
    truth = tmp_path / "truth.json"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    run = _start_service(config, "--duration", "2.0")
    assert run.stderr is not None
    for line in run.stderr:
        if "-> active" in line:
            break
    else:
        raise AssertionError(f"the service never went active: {run.communicate()}")
    switches = _voluntary_switches(run.pid)
    time.sleep(0.5)
    slept = _voluntary_switches(run.pid) - switches
    held = realtime.cpu_latency_in_force()
    out, err, _ = ended(run, sim)
    status = json.loads(out)
    assert status["faults"] == 0 and status["cycles"] > 5000, err
    assert slept < 20, f"the loop blocked {slept} times in 0.5 s while busy-polling"
    if before is not None:
        assert held == min(before, 3) and realtime.cpu_latency_in_force() == before
    else:
        print(f"\n{realtime.CPU_LATENCY_DEVICE} not readable here: the request not checked")
    tr = _truth(truth)
    settled = (tr["t"] > 1.5) & (tr["t"] < 2.0)
    assert np.abs(tr["contact_force"][settled] - FORCE).max() < 0.1 * FORCE


LISSAJOUS = {"type": "lissajous", "amplitude": 0.02, "omega0": 0.12, "d0": -0.004}


def _until(proc: subprocess.Popen[str], text: str, timeout: float = 600.0) -> str:
    """A process's stderr up to and with the first line holding ``text``; none within
    ``timeout`` (a lower bound: the process is killed then) or before it ends fails."""
    assert proc.stderr is not None
    seen = []
    killer = threading.Timer(timeout, proc.kill)
    killer.start()
    try:
        for line in proc.stderr:
            seen.append(line)
            if text in line:
                return "".join(seen)
    finally:
        killer.cancel()
    raise AssertionError(f"no {text!r} from the process: {''.join(seen)[-2000:]}")


def _states_to(peer: tuple[str, int], n: int) -> None:
    """Returns once ``n`` datagrams came to the address (a dead service's): the arm
    stepped that many cycles since (its states, and a heartbeat every 30)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(peer)
        s.settimeout(60.0)
        for _ in range(n):
            s.recv(4096)


def test_kill_the_service_mid_scan_brakes_within_t_wd(patient: Path, tmp_path: Path) -> None:
    """The drives' watchdog counts arm time; the waits ride out stalls, which would
    brake the arm before the kill (a FAULT's brake request) and leave nothing to test."""
    config, sock = patient, tmp_path / "ctl.sock"
    cfg = yaml.safe_load(config.read_text())
    cfg["control"].update(
        stiffness=[2500, 2500, 1000, 50, 50],
        initial_mode="autonomous",
        modes={"autonomous": {"trajectory": LISSAJOUS}},
    )
    cfg["control_socket"] = str(sock)
    config.write_text(yaml.safe_dump(cfg))
    truth = tmp_path / "truth.json"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    run = _start_service(config)
    with reaped(sim, run):
        # the approach and a second of the scan in contact, in arm time (a loaded
        # machine took longer than the 10 s of wall time once given to get there)
        _wait_arm_time(sock, 3.0, timeout=600.0)
        assert run.poll() is None, run.stderr.read() if run.stderr else ""
        alive = ctl.send(sock, {"cmd": "status"}, 60.0)["status"]
        assert alive["state"] == "active", alive  # scanning, not braked by a FAULT
        os.kill(run.pid, signal.SIGKILL)
        run.wait(timeout=30)
        # the arm steps on unanswered (a wait a cycle in lockstep) and brakes after
        # t_wd, 9 cycles: 15 of its datagrams to the dead service's address (states,
        # and a heartbeat every 30), not a time
        _states_to(tuple(cfg["bus"]["local"]), 15)
        stop(sim)
    tr = _truth(truth)
    answered = tr["answered"].astype(bool)
    last = int(np.flatnonzero(answered)[-1])  # the last cycle the service answered
    braked = np.flatnonzero(tr["braked"].astype(bool) & (np.arange(len(answered)) > last))
    assert braked.size, "the emulator never braked after the service died"
    dt = tr["t"][1] - tr["t"][0]
    assert (braked[0] - last) * dt <= 0.003 + 2 * dt  # within T_wd
    before = tr["contact_force"][max(last - 300, 0) : last + 1]
    after = tr["contact_force"][last + 1 :]
    assert after.max() <= max(before.max(), 0.5) * 1.5  # no force spike while braking


def test_kill_the_emulator_faults_the_service_and_it_sends_nothing_more(patient: Path) -> None:
    """The state watchdog's limit of 3 missed cycles, each a wait as long as it is."""
    config = patient
    sim = meshimp("sim", "--config", str(config))
    run = meshimp("-v", "run", "--config", str(config), "--enable")
    with reaped(sim, run):
        # active, then killed; the FAULT awaited: not 8 s and 2 s of wall time, which a
        # loaded machine may spend starting up or not running the service at all
        said = _until(run, "-> active")
        os.kill(sim.pid, signal.SIGKILL)
        sim.wait(timeout=30)
        said += _until(run, "FAULT:")
        run.send_signal(signal.SIGTERM)
        out, err = run.communicate(timeout=60)
    err = said + err
    status = json.loads(out)
    assert status["faults"] == 1, err
    # (3 cycles, or more when the service itself was not scheduled for a while)
    assert re.search(
        r"\d+ consecutive cycles without a valid state \(limit 3\)", status["last_fault"]
    )
    c = status["counters"]
    # one torque frame per state received, plus lifecycle frames: enable, brake on
    # FAULT, brake on shutdown; nothing after the states stopped
    assert c["sent"] <= c["received"] + 3


# 2 ms gap at 1.5 s. The arm sends the state after a dropped one at once (it has no
# answer to wait for), so the waits that ride out stalls cost the loss nothing, and the
# service counts the loss by the seq, not by its clock
LOSSY = {"drop_rate": 0.05, "gap_every": 4500, "gap_cycles": 6, "seed": 3}


def test_loss_and_2ms_gaps_fault_cleanly_with_the_default_3_cycle_limit(
    patient: Path, tmp_path: Path
) -> None:
    """A 2 ms gap is 6 cycles at 3 kHz, twice the default limit: the service FAULTs at
    the gap (brake request, zero torque), and the probe stays put with no force spike."""
    config = _with(patient, emulator={"faults": LOSSY})
    truth = tmp_path / "truth.json"
    run = _start_service(config, "--duration", "2.5")
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    out, err, _ = ended(run, sim)
    status = json.loads(out)
    assert status["faults"] == 1 and "6 state frames missing" in status["last_fault"], err
    tr = _truth(truth)
    braked = np.flatnonzero(tr["braked"].astype(bool) & (tr["t"] > 1.0))
    assert braked.size and tr["t"][braked[0]] == pytest.approx(1.5, abs=0.01)  # at the gap
    before = tr["contact_force"][(tr["t"] > 1.2) & (tr["t"] < 1.5)]
    after = tr["contact_force"][braked[0] :]
    assert before.min() > 0.5 * FORCE  # it was in contact when the gap came
    assert after.max() < 1.5 * FORCE  # braking: no spike


def test_loss_gaps_duplicates_and_corruption_within_a_10_cycle_limit_hold_the_force(
    patient: Path, tmp_path: Path
) -> None:
    """With the state timeout at 10 cycles (3.3 ms) the same loss rides through: the
    force stays within +-50% of the set-point, and every injected fault is counted."""
    faults = {**LOSSY, "duplicate_rate": 0.01, "corrupt_rate": 0.01}
    faults.update(delay_rate=0.01, delay_s=0.002)  # lockstep: late, but waited for
    # (a corrupted state is sent: the arm waits out wait_s for an answer that does not
    # come, for one state in a hundred here)
    config = _with(patient, emulator={"faults": faults}, watchdog={"missed_cycles": 10})
    truth = tmp_path / "truth.json"
    run = _start_service(config, "--duration", "2.5")
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    out, err, sim_out = ended(run, sim)
    status, injected = json.loads(out), json.loads(sim_out)["injected"]
    assert status["faults"] == 0, (status, err)
    # the emulator ran on until stopped: replay its (seeded) injection up to the service's
    # last cycle for what reached the service
    replay = Injector(Injection(**faults))  # type: ignore[arg-type]
    for cycle in range(status["cycles"] + status["missed"]):
        replay.outgoing(bytes(64))
        assert cycle or replay.counts.dropped == 0  # the service saw the first state
    assert injected["duplicated"] >= replay.counts.duplicated
    assert injected["delayed"] >= replay.counts.delayed > 0
    assert status["duplicates"] == replay.counts.duplicated > 0
    assert status["bad_frames"] == replay.counts.corrupted > 0
    lost = replay.counts.dropped + replay.counts.corrupted
    # a skipped stale state is a miss too; a wait that timed out counts once even when the
    # state then arrives (the emulator process was not scheduled for a second, say)
    assert lost + status["stale"] <= status["missed"] <= lost + status["stale"] + status["timeouts"]
    tr = _truth(truth)
    contact = tr["contact_force"][(tr["t"] > 1.2) & (tr["t"] < 2.4)]
    assert np.abs(contact - FORCE).max() < 0.5 * FORCE


def test_the_lockstep_arm_waits_for_no_answer_to_a_state_it_dropped(
    clock: Clock,  # noqa: F811 - the fixture
) -> None:
    """A state the emulator's own injection dropped never reached the controller: no
    answer can come, and a lockstep arm that waited ``wait_s`` for one turned a lossy
    link into a silent arm (the service's wall-clock watchdog timed out during a gap,
    FAULTing on silence rather than on the frames missing). The cycle is missed at
    once, on the emulator's clock; the drives' watchdog still counts it in arm time."""
    robot = ROOT / "config/robots/miro.xml"
    rate, wait_s = 1000.0, 10.0

    def arm(gap_cycles: int) -> Emulator:
        cfg = EmulatorConfig(
            robot=robot,
            rate_hz=rate,
            phantom_position=(0.55, 0.0, 0.0),
            timing="lockstep",
            wait_s=wait_s,
            t_wd=0.003,
            faults={"gap_every": 10, "gap_cycles": gap_cycles},  # states 10 - n .. 9
        )
        controller = ScriptedController(clock, {})
        emu = Emulator(cfg, controller)
        controller.hold = emu.d.qfrc_bias.copy()
        return emu

    emu, start = arm(2), clock.now
    for _ in range(12):
        emu.step()
    assert emu.injector.counts.dropped == 2
    answered = np.array(emu.truth.answered)
    assert list(np.flatnonzero(~answered)) == [8, 9] and emu.missed == 2
    assert not emu.watchdog  # 2 ms without torque < t_wd = 3 ms
    waited = clock.now - start
    assert waited < 1.0, f"the arm waited {waited:.1f} s of its clock for the dropped states"
    emu = arm(5)
    for _ in range(12):
        emu.step()
    assert emu.watchdog and emu.braked  # 5 cycles of arm time without torque: braked


def _arm_time(sock: Path) -> float:
    # (a generous wait for the answer: the service's server thread stops with the
    # service when the machine does not run it)
    return float(ctl.send(sock, {"cmd": "status"}, 60.0)["status"]["cycles"]) / 3000.0


def _tip(sock: Path) -> list[float]:
    tip = ctl.send(sock, {"cmd": "status"}, 60.0)["status"]["tip"]
    assert tip is not None, "no tip: the service has no valid state"
    return list(tip)


def _wait_arm_time(sock: Path, t: float, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while _arm_time(sock) < t:
        assert time.monotonic() < deadline, f"arm time did not reach {t} s"
        time.sleep(0.05)


def test_teleop_through_the_control_socket_moves_along_s_and_holds_on_deadman(
    patient: Path, tmp_path: Path
) -> None:
    config, sock, tele = patient, tmp_path / "ctl.sock", tmp_path / "telemetry.jsonl"
    cfg = yaml.safe_load(config.read_text())
    cfg["control"]["stiffness"] = [2500, 2500, 1000, 50, 50]
    # the commands below are paced by the wall clock, the deadman counts arm time, and the
    # lockstep arm runs faster than real time: with a 0.2 s deadman, s_d once moved at 0.56
    # of the commanded speed on average (CI, 2026-12-14), the deadman tripping between
    # commands when this process stalled
    cfg["control"]["modes"]["teleop"] = {"force_n": FORCE, "k_object": 3000, "deadman": 0.5}
    cfg["control_socket"] = str(sock)
    config.write_text(yaml.safe_dump(cfg))
    run = _start_service(config, "--telemetry", str(tele))
    sim = meshimp("sim", "--config", str(config))
    try:
        _wait_arm_time(sock, 2.0)  # in contact, hands-on
        refused = ctl.send(sock, {"cmd": "teleop", "v": [0.01, 0.0]})
        assert refused == {"ok": False, "error": "teleop commands need mode teleop; now hands_on"}
        switched = meshimp("ctl", "--socket", str(sock), "mode", "teleop").communicate()[0]
        assert json.loads(switched)["ok"]
        _wait_arm_time(sock, 2.8)  # past the 0.5 s torque blend
        start, tip0 = _arm_time(sock), np.array(_tip(sock))
        # commands until the tip has slid 15 mm, not for a fixed time: this process is
        # paced by the wall clock and the deadman counts arm time, so a stall here longer
        # than the deadman holds s_d (as it should) and a fixed time slid less under load
        while np.linalg.norm(np.array(_tip(sock)) - tip0) < 0.015:
            assert _arm_time(sock) < start + 10.0, "the tip did not slide 15 mm in 10 s"
            assert ctl.send(sock, {"cmd": "teleop", "v": [0.01, 0.0]})["ok"]
            time.sleep(0.02)  # well inside the 0.5 s deadman, in arm time too
        _wait_arm_time(sock, _arm_time(sock) + 1.3)  # released: the deadman holds s_d
    finally:
        run.send_signal(signal.SIGTERM)
        out, err = run.communicate(timeout=60)
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=60)
    assert json.loads(out)["faults"] == 0, err
    recs = [json.loads(line) for line in tele.read_text().splitlines()]
    t = np.array([r["t"] for r in recs])
    rho, rho_d = np.array([r["rho"] for r in recs]), np.array([r["rho_d"] for r in recs])
    after = t[1:] > start - 0.1  # (in hands-on s_d follows s; teleop started at ~start)
    moving = np.flatnonzero((np.abs(np.diff(rho_d[:, 0])) > 1e-9) & after)
    t0, t1 = t[moving[0]], t[moving[-1]]
    # s_d at the commanded speed while it moves (a record to the next: the rate, not the
    # mean over [t0, t1], which counts the deadman's holds when this process stalled)
    rate = np.diff(rho_d[:, 0])[moving] / np.diff(t)[moving]
    assert np.median(rate) == pytest.approx(0.01, rel=0.05)
    assert rho_d[moving[-1], 0] - rho_d[moving[0], 0] > 0.012
    held = t > t1 + 0.3
    assert np.ptp(rho_d[held, 0]) < 1e-9  # deadman: s_d holds once commands stop
    assert abs(rho[-1, 0] - rho_d[-1, 0]) < 0.002  # the probe followed along s
    teleop = t > t0
    # the penetration of the force set-point (d_d is deeper by the controller spring's
    # share, f / k_d) holds while sliding
    assert np.abs(rho[teleop, 2] + FORCE / 3000).max() < 0.0005


DROP = [[4.0, 0.0], [4.03, -0.03], [4.8, -0.03], [5.6, 0.0]]  # the phantom drops 30 mm


@pytest.mark.parametrize("mode", ["autonomous", "mesh_ff", "cartesian_ff"])
def test_contact_loss_impact_with_feedforward_baselines_and_none_with_impedance(
    patient: Path, tmp_path: Path, mode: str
) -> None:
    """Seed Sec. III-B: the phantom drops away by 30 mm mid-scan and comes back. The
    feed-forward baselines push on into the void and hit it; the impedance at a negative
    distance holds the probe where the surface was (contact lost, nothing pushes) and
    the returning phantom finds it at the nominal force."""
    spec: dict[str, object] = {"trajectory": LISSAJOUS}
    if mode != "autonomous":
        spec["feedforward_n"] = FORCE
    config, cfg = patient, yaml.safe_load(patient.read_text())
    cfg["control"].update(
        stiffness=[2500, 2500, 1000, 50, 50], initial_mode=mode, modes={mode: spec}
    )
    cfg["emulator"]["phantom_motion"] = DROP
    # the seed's comparison of the controllers themselves: the force reflex would stop a
    # baseline before it hits (tests/test_reflexes.py and the push test cover it)
    cfg["reflex"] = {"enabled": False}
    config.write_text(yaml.safe_dump(cfg))
    truth = tmp_path / "truth.json"
    run = _start_service(config, "--duration", "6.5")
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    out, err, _ = ended(run, sim, 600)
    assert json.loads(out)["faults"] == 0, err
    tr = _truth(truth)
    t, f = tr["t"], tr["contact_force"]
    steady = f[(t > 3.0) & (t < 4.0)]
    lost = f[(t > 4.1) & (t < 4.8)]
    after = f[t > 4.0]
    print(f"\n{mode}: steady {steady.mean():.2f}, lost {lost.max():.2f}, max {after.max():.2f} N")
    assert steady.mean() == pytest.approx(FORCE, rel=0.2)  # the same scan before the drop
    if mode == "autonomous":
        assert lost.max() < 0.1  # contact lost: nothing follows the phantom down
        # no impact when it comes back: the returning phantom (37 mm/s) presses into the
        # 1000 N/m distance spring plus its own damping, measured 5.1 N here
        assert after.max() < 2 * FORCE
    else:
        assert lost.max() > 4 * FORCE  # the push follows it down and hits: 18-21 N here


class Loopback:
    """Root's view of the loopback wire: capture the datagrams to a port (AF_PACKET) and
    inject IPv4 packets with any source address (a raw socket), as an attacker on the
    robot network would."""

    def __init__(self, port: int):
        self.port = port
        self.sniff = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(0x0003))
        self.sniff.bind(("lo", 0))
        self.sniff.settimeout(5.0)
        self.raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)

    def capture(self, n: int) -> list[bytes]:
        """The next n IPv4/UDP packets to the port (each seen once: incoming only)."""
        out = []
        while len(out) < n:
            pkt, addr = self.sniff.recvfrom(4096)
            ip = pkt[14:]
            if addr[2] != socket.PACKET_HOST or pkt[12:14] != b"\x08\x00" or ip[9] != 17:
                continue
            ihl = (ip[0] & 15) * 4
            if struct.unpack("!H", ip[ihl + 2 : ihl + 4])[0] == self.port:
                out.append(ip)
        return out

    def inject(self, ip: bytes) -> None:
        self.raw.sendto(ip, ("127.0.0.1", 0))

    @staticmethod
    def with_payload(ip: bytes, payload: bytes) -> bytes:
        """The same addresses and ports, another UDP payload (UDP checksum 0: none)."""
        ihl = (ip[0] & 15) * 4
        head = bytearray(ip[: ihl + 8])
        struct.pack_into("!H", head, 2, ihl + 8 + len(payload))  # IP total length
        struct.pack_into("!HH", head, ihl + 4, 8 + len(payload), 0)  # UDP length, checksum
        return bytes(head) + payload

    @staticmethod
    def payload(ip: bytes) -> bytes:
        return ip[(ip[0] & 15) * 4 + 8 :]

    def close(self) -> None:
        self.sniff.close()
        self.raw.close()


@pytest.mark.skipif(os.geteuid() != 0, reason="capturing and spoofing loopback needs root")
def test_replayed_forged_foreign_and_truncated_datagrams_are_dropped_and_counted(
    patient: Path, tmp_path: Path
) -> None:
    config = patient
    port = yaml.safe_load(config.read_text())["bus"]["local"][1]  # the service's
    sock = tmp_path / "ctl.sock"
    config.write_text(config.read_text() + f"control_socket: {sock}\n")
    wire = Loopback(port)
    truth = tmp_path / "truth.json"
    # both run until stopped, past 3 s of arm time and the last datagram below: with a
    # --duration the service could end before this process (stopped a while) sent them
    run = _start_service(config)
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    try:
        real = wire.capture(200)[-20:]  # the emulator's own datagrams, authentic
        wire.capture(2 * 64)  # they are old now: behind the 64-wide replay window
        for ip in real:  # replay: the right source, a valid MAC, a used counter
            # (re-packed: loopback leaves the UDP checksum to an offload that never runs)
            wire.inject(wire.with_payload(ip, wire.payload(ip)))
        for ip in real[:10]:  # forgery: a fresh counter, but no key for the MAC
            body = bytearray(wire.payload(ip))
            struct.pack_into("<Q", body, 5, struct.unpack_from("<Q", body, 5)[0] + 10**9)
            wire.inject(wire.with_payload(ip, bytes(body)))
        for ip in real[:5]:  # truncated
            wire.inject(wire.with_payload(ip, wire.payload(ip)[:12]))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            for ip in real[:5]:  # an authentic datagram from a foreign address
                stranger.sendto(wire.payload(ip), ("127.0.0.1", port))
        _wait_arm_time(sock, 3.0, timeout=600.0)
    finally:
        wire.close()
        run.send_signal(signal.SIGTERM)
        out, err = run.communicate(timeout=300)
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=300)
    status = json.loads(out)
    assert status["faults"] == 0, err
    assert status["counters"]["dropped_auth"] == 20 + 10 + 5 + 5  # every one, nothing else
    assert status["duplicates"] == 0  # none of the replays reached the loop
    tr = _truth(truth)
    late = (tr["t"] > 1.5) & (tr["t"] < 2.9)
    assert np.abs(tr["contact_force"][late] - FORCE).max() < 0.1 * FORCE


def test_autonomous_lissajous_reaches_its_targets(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The demo's scan (the README's main job), shortened: s tracked, force at the
    set-point of the negative distance, no contact loss, no fault."""
    demo_rides_out_stalls(monkeypatch)
    s = demo.run(tmp_path, 12.0, lambda done, wall: None)
    assert s["faults"] == 0 and s["contact_loss_events"] == 0
    assert s["rmse_s1_mm"] < 2.0 and s["rmse_s2_mm"] < 2.0
    assert s["force_mean_N"] == pytest.approx(FORCE, rel=0.1)  # d0 = -4 mm: 3 N in series
    assert s["force_std_N"] < 0.3


def test_realtime_timing_runs_the_scan_over_udp(config: Path, tmp_path: Path) -> None:
    """The emulator as a real arm over UDP: states every period of wall time whether or
    not the answer came. Its pacing, late answers and resyncs are checked on a simulated
    clock (tests/test_emulator_timing.py); this is the real pair of processes, and it
    asserts outcomes and bookkeeping, not this machine's timing. 100 Hz: this
    shared 2-core VM deschedules a process for 4 ms or more a few times a second, and at
    1 kHz or 250 Hz such stretches of late answers tripped the drive watchdog (as they
    should: docs/benchmarks.md)."""
    cfg = yaml.safe_load(config.read_text())
    cfg["control"]["rate_hz"] = 100
    cfg["watchdog"] = {"missed_cycles": 5, "wait_factor": 2, "overrun_budget": 0.01}
    cfg["emulator"].update(timing="realtime", t_wd=0.05)
    config.write_text(yaml.safe_dump(cfg))
    truth = tmp_path / "truth.json"
    run = _start_service(config, "--duration", "3.9")  # stops before the arm does
    sim = meshimp("sim", "--config", str(config), "--duration", "4.0", "--truth", str(truth))
    out, err = run.communicate(timeout=300)
    sim_out, _ = sim.communicate(timeout=300)
    status, emu = json.loads(out), json.loads(sim_out)
    tr = _truth(truth)
    print(f"\nrealtime: {emu['missed']} missed, {emu['resyncs']} resyncs")
    assert status["faults"] == 0, (err, emu)
    answered, enabled = tr["answered"].astype(bool), tr["enabled"].astype(bool)
    assert emu["missed"] == np.sum(~answered & enabled)  # every late answer counted
    late = (tr["t"] > 2.5) & (tr["t"] < 3.8)
    assert np.abs(tr["contact_force"][late] - FORCE).max() < 0.2 * FORCE


def test_hands_on_with_a_wrong_k_object_prior_estimates_it_and_reaches_the_force(
    patient: Path, tmp_path: Path
) -> None:
    """k_O configured as 1500 N/m on a 3000 N/m phantom would rest at 3.75 N; estimated
    online from the F/T force and the penetration it converges to the 3 N set-point."""
    config, cfg = patient, yaml.safe_load(patient.read_text())
    cfg["robot"]["tool_mass"] = 0.3  # the probe beyond the F/T sensor (miro.xml)
    cfg["control"]["modes"]["hands_on"] = {
        "force_n": FORCE,
        "k_object": 1500,
        "estimate_k_object": True,
    }
    config.write_text(yaml.safe_dump(cfg))
    truth = tmp_path / "truth.json"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    run = meshimp("run", "--config", str(config), "--enable", "--duration", "2.9")
    out, err, _ = ended(run, sim)
    assert json.loads(out)["faults"] == 0, err
    tr = _truth(truth)
    late = (tr["t"] > 2.3) & (tr["t"] < 2.85)
    f = tr["contact_force"][late]
    print(f"\nforce with k_O estimated: {f.mean():.3f} N (3.75 N with the prior)")
    assert f.mean() == pytest.approx(FORCE, rel=0.05)


def test_sim_fault_flags_override_the_config_and_bad_ones_are_refused(config: Path) -> None:
    out, _ = meshimp(
        "sim", "--config", str(config), "--duration", "0.02", "--drop-rate", "1", "--seed", "1"
    ).communicate(timeout=120)
    assert json.loads(out)["injected"]["dropped"] == 60  # every state of 0.02 s at 3 kHz
    bad = meshimp("sim", "--config", str(config), "--corrupt-rate", "2")
    _, err = bad.communicate(timeout=60)
    assert bad.returncode == 2 and "--corrupt-rate: 2 is not in [0, 1]" in err
    assert "Traceback" not in err


def test_sim_refuses_a_watchdog_clamp_above_the_model_as_run_does(config: Path) -> None:
    """The emulated drives fault beyond watchdog.tau_max (the bridge's clamp is their
    limit): above the model's effort limit they would take a torque the joint cannot,
    and MuJoCo would clip it unsaid. Refused as ``meshimp run`` refuses it, in its line."""
    _with(config, watchdog={"tau_max": [80.0, 80.0, 60.0, 60.0, 30.0, 30.0, 20.5]})
    said = []
    for command in ("run", "sim"):
        proc = meshimp(command, "--config", str(config), "--duration", "0.1")
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2 and out == "" and "Traceback" not in err, (command, err)
        said.append(err)
    assert said[1] == said[0]
    assert said[0].startswith("meshimp: error: watchdog.tau_max[6]: 20.5 Nm is above the ")


def test_a_40_n_hand_push_into_the_patient_trips_the_force_reflex_and_the_brakes_hold(
    patient: Path, tmp_path: Path
) -> None:
    """A hand presses the probe into the patient with 40 N (below the F/T sensor, which
    reads what the arm holds against it): without the reflex the impedance yields and the
    patient takes 38.8 N (issue 15). The reflex FAULTs at reflex.max_force, the brakes
    hold the probe there against the hand."""
    push = {"start": 2.0, "end": 3.0, "force": [0.0, 0.0, -40.0]}
    config = _with(patient, emulator={"hand": [push]})
    truth = tmp_path / "truth.json"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth))
    run = meshimp("-v", "run", "--config", str(config), "--enable", "--duration", "3.4")
    out, err, _ = ended(run, sim)
    status = json.loads(out)
    tr = _truth(truth)
    t, f, pen = tr["t"], tr["contact_force"], tr["penetration"]
    pushed = (t > 2.0) & (t < 3.0)
    print(
        f"\npushed: force max {f[pushed].max():.1f} N, penetration {pen[pushed].max() * 1e3:.1f} mm"
    )
    assert status["faults"] == 1, (status, err[-2000:])
    # the arm holds the probe against the hand: the F/T reads the hand's push in the
    # first cycle, long before the patient takes it (the penetration limit, the second
    # line, is in tests/test_reflexes.py)
    assert re.fullmatch(
        r"force reflex: contact force \d+\.\d N \(F/T\) > reflex.max_force 20 N",
        status["last_fault"],
    ), status
    assert "FAULT: force reflex: contact force" in err
    braked = np.flatnonzero(tr["braked"].astype(bool) & (t > 2.0))
    assert braked.size and 2.0 < t[braked[0]] < 2.1
    assert f[pushed].max() < 20.0  # on the patient; 38.8 N without the reflex
    assert pen[pushed].max() < 0.007


@pytest.mark.parametrize("how", ["estop flag", "drive fault in the config"])
def test_the_arm_s_e_stop_and_drive_fault_fault_the_service_naming_them(
    patient: Path, tmp_path: Path, how: str
) -> None:
    """The emulator's safety circuit drops the drives mid-contact (an e-stop from
    ``meshimp sim --estop-at``, a drive fault scripted in emulator.events): the service
    FAULTs at once with a log line naming it, and sends no torque after."""
    config, args = patient, list[str]()
    if how == "estop flag":
        args, named, bit = ["--estop-at", "2.0"], "e-stop", 0x04
    else:
        event = {"kind": "drive_fault", "at": 2.0, "joint": 4, "code": 0x2310}
        _with(config, emulator={"events": [event]})
        named, bit = "drive fault", 0x08
    truth = tmp_path / "truth.json"
    sim = meshimp("sim", "--config", str(config), "--truth", str(truth), *args)
    run = meshimp("-v", "run", "--config", str(config), "--enable", "--duration", "2.5")
    out, err, sim_out = ended(run, sim)
    status, emu = json.loads(out), json.loads(sim_out)
    assert status["faults"] == 1 and named in status["last_fault"], (status, err[-2000:])
    line = next(ln for ln in err.splitlines() if "FAULT:" in ln)
    assert named in line and f"0x{bit | 0x22:02x}" in line, line  # braked, F/T valid, why
    assert emu["estop" if bit == 0x04 else "drive_fault"] == (True if bit == 0x04 else 0x2310)
    tr = _truth(truth)
    t, answered = tr["t"], tr["answered"].astype(bool)
    # (the event acts at the first step that starts at 2.0 s; t is a step's end)
    assert np.all(tr["braked"].astype(bool)[t > 2.0 + 2.0 / 3000])
    assert not np.any(tr["enabled"].astype(bool)[t > 2.01])  # nothing re-enabled it
    assert answered[t < 2.0].any()
