"""deploy/: the systemd units verify, their command line parses, the config loads."""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from meshimp import realtime
from meshimp.cli import build_parser
from meshimp.config import path as data_path
from meshimp.schema import load

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
INSTALL = "/opt/meshimp"  # where deploy/README.md installs the wheel's virtualenv


def _install(tmp_path: Path) -> Path:
    """deploy/README.md's install, in ``tmp_path`` as if it were ``/``: the virtualenv's
    entry point (this environment's), the CAN set-up script, and in ``etc/meshimp`` the
    service config with the bundled robot model and phantom beside it."""
    opt = tmp_path / INSTALL.lstrip("/")
    (opt / "venv" / "bin").mkdir(parents=True)
    (opt / "venv" / "bin" / "meshimp").symlink_to(Path(sys.executable).parent / "meshimp")
    (opt / "bin").mkdir()
    shutil.copy(DEPLOY / "can-setup", opt / "bin" / "can-setup")
    etc = tmp_path / "etc" / "meshimp"
    etc.mkdir(parents=True)
    for folder in ("robots", "phantoms"):
        shutil.copytree(data_path(folder), etc / folder)
    shutil.copy(DEPLOY / "service.yaml", etc / "service.yaml")
    return tmp_path


def _unit(tmp_path: Path, name: str) -> Path:
    """The unit file with its absolute paths into the install under ``tmp_path``."""
    text = (DEPLOY / name).read_text().replace(INSTALL, str(tmp_path / INSTALL.lstrip("/")))
    out = tmp_path / name
    out.write_text(text)
    return out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_the_units_verify(tmp_path: Path) -> None:
    _install(tmp_path)
    units = [_unit(tmp_path, n) for n in ("meshimp.service", "meshimp-can.service")]
    run = subprocess.run(
        ["systemd-analyze", "verify", *map(str, units)], capture_output=True, text=True
    )
    assert run.returncode == 0 and not run.stderr.strip(), run.stderr


def test_the_unit_runs_a_command_meshimp_accepts_without_enabling(tmp_path: Path) -> None:
    unit = (DEPLOY / "meshimp.service").read_text()
    (line,) = [x for x in unit.splitlines() if x.startswith("ExecStart=")]
    argv = shlex.split(line.removeprefix("ExecStart="))
    assert argv[0] == f"{INSTALL}/venv/bin/meshimp"
    args = build_parser().parse_args(argv[1:])
    assert args.config == Path("/etc/meshimp/service.yaml")
    assert not args.enable  # the arm is enabled by an operator, never by the unit


def test_the_service_config_loads_from_its_place_beside_the_bundled_data(tmp_path: Path) -> None:
    cfg = load(_install(tmp_path) / "etc" / "meshimp" / "service.yaml")
    assert cfg.robot.model == tmp_path / "etc" / "meshimp" / "robots" / "miro.xml"
    assert cfg.bus.transport == "socketcan" and cfg.bus.channel == "can0"
    assert cfg.control_socket == Path("/run/meshimp/ctl.sock")
    assert set(cfg.control.modes) == {"hands_on", "teleop"}
    assert cfg.realtime.cpu_latency_us == 0


def test_the_udev_rule_lets_the_units_group_hold_the_latency_request() -> None:
    """The rule names the device the service opens and the group the unit runs in."""
    unit = dict(
        ln.split("=", 1)
        for ln in (DEPLOY / "meshimp.service").read_text().splitlines()
        if "=" in ln
    )
    (rule,) = [
        ln
        for ln in (DEPLOY / "70-meshimp-cpu-latency.rules").read_text().splitlines()
        if ln and not ln.startswith("#")
    ]
    keys = dict(kv.replace('"', "").split("==" if "==" in kv else "=") for kv in rule.split(", "))
    assert keys == {
        "KERNEL": Path(realtime.CPU_LATENCY_DEVICE).name,
        "GROUP": unit["Group"],
        "MODE": "0660",
    }


def test_can_setup_is_valid_shell() -> None:
    subprocess.run(["sh", "-n", str(DEPLOY / "can-setup")], check=True)


def _unit_settings(name: str = "meshimp.service") -> dict[str, list[str]]:
    """Each key of the unit's [Service] section with its values, in order."""
    settings: dict[str, list[str]] = {}
    for ln in (DEPLOY / name).read_text().splitlines():
        if "=" in ln and not ln.startswith("#"):
            key, value = ln.split("=", 1)
            settings.setdefault(key, []).append(value)
    return settings


def _offline_security() -> str | None:
    """Why ``systemd-analyze security --offline`` cannot run here, or None."""
    if shutil.which("systemd-analyze") is None:
        return "no systemd-analyze here"
    helptext = subprocess.run(["systemd-analyze", "--help"], capture_output=True, text=True).stdout
    if "--offline" not in helptext:
        return "this systemd-analyze has no --offline (systemd >= 250 has)"
    return None


@pytest.mark.skipif(_offline_security() is not None, reason=str(_offline_security()))
def test_the_service_unit_scores_at_most_4_on_systemds_exposure_scale() -> None:
    run = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(DEPLOY / "meshimp.service")],
        capture_output=True,
        text=True,
    )
    (line,) = [ln for ln in run.stdout.splitlines() if "Overall exposure level" in ln]
    score = float(line.split(":")[1].split()[0])
    print(f"\n{line.strip()}")
    assert score <= 4.0, run.stdout


def test_the_unit_is_a_notify_service_with_a_watchdog_and_a_draining_stop() -> None:
    unit = _unit_settings()
    assert unit["Type"] == ["notify"] and unit["NotifyAccess"] == ["main"]
    watchdog = unit["WatchdogSec"][0]
    assert watchdog.endswith("s") and 0 < float(watchdog.removesuffix("s")) <= 5
    # the service signals alone, so the telemetry writer is closed (drained) by it
    assert unit["KillMode"] == ["mixed"]
    # the notify socket and the CAN bus stay reachable under the address-family filter
    assert {"AF_UNIX", "AF_CAN"} <= set(unit["RestrictAddressFamilies"][0].split())


def test_the_units_rt_priority_limit_and_capabilities_match_the_service_config(
    tmp_path: Path,
) -> None:
    cfg = load(_install(tmp_path) / "etc" / "meshimp" / "service.yaml")
    unit = _unit_settings()
    assert unit["LimitRTPRIO"] == [str(cfg.realtime.priority)]
    needed = {"CAP_SYS_NICE", "CAP_IPC_LOCK"}  # SCHED_FIFO and mlockall, nothing else
    assert set(unit["CapabilityBoundingSet"][0].split()) == needed
    assert set(unit["AmbientCapabilities"][0].split()) == needed
    assert unit["DeviceAllow"] == [f"{realtime.CPU_LATENCY_DEVICE} rw"]


def _syscall_groups() -> dict[str, set[str]]:
    """systemd's named system-call groups, each expanded to its calls."""
    out = subprocess.run(
        ["systemd-analyze", "syscall-filter"], capture_output=True, text=True, check=True
    ).stdout
    raw: dict[str, list[str]] = {}
    for ln in out.splitlines():
        if ln.startswith("@"):
            group = raw.setdefault(ln.strip(), [])
        elif ln.strip() and not ln.strip().startswith("#"):
            group.append(ln.strip())

    def expand(name: str) -> set[str]:
        calls: set[str] = set()
        for item in raw[name]:
            calls |= expand(item) if item.startswith("@") else {item}
        return calls

    return {name: expand(name) for name in raw}


@pytest.mark.skipif(
    shutil.which("strace") is None or shutil.which("systemd-analyze") is None,
    reason="needs strace and systemd-analyze (Debian: apt-get install strace systemd)",
)
def test_every_system_call_the_running_service_makes_passes_the_units_filter(
    tmp_path: Path,
) -> None:
    """``meshimp run`` (and its telemetry writer) traced against the emulator: each call
    it makes is in the unit's allow list and none in its deny list."""
    from tests.services import free_port, meshimp

    groups = _syscall_groups()
    allowed: set[str] = set()
    denied: set[str] = set()
    for value in _unit_settings()["SystemCallFilter"]:
        into = denied if value.startswith("~") else allowed
        for item in value.removeprefix("~").split():
            into |= groups[item] if item.startswith("@") else {item}
    from meshimp.bridge.udp import write_key

    key = tmp_path / "udp.key"
    write_key(key)
    cfg = tmp_path / "svc.yaml"
    a, b = free_port(), free_port()
    cfg.write_text(
        f"robot: {{model: {data_path('robots/miro.xml')}}}\n"
        f"surface: {{mesh: {data_path('phantoms/torso.obj')}, position: [0.55, 0.0, 0.0]}}\n"
        "control: {rate_hz: 3000, stiffness: [0, 0, 1000, 50, 50], initial_mode: hands_on,\n"
        "  modes: {hands_on: {force_n: 3.0, k_object: 3000}}}\n"
        f"bus: {{transport: udp, local: [127.0.0.1, {a}], peer: [127.0.0.1, {b}],"
        f" key_file: {key}}}\n"
        # traced, the service is slow: long waits on both sides (a FAULT would do too)
        "watchdog: {wait_factor: 1500, overrun_budget: 0.05}\n"
        "emulator: {timing: lockstep, wait_s: 0.5}\n"
        f"control_socket: {tmp_path / 'ctl.sock'}\n"
        "realtime: {mlockall: true, cpu_latency_us: 0}\n"
    )
    sim = meshimp("sim", "--config", str(cfg), "--duration", "60")
    trace = tmp_path / "trace"
    argv = [sys.executable, "-m", "meshimp", "run", "--config", str(cfg), "--enable"]
    argv += ["--duration", "0.3", "--telemetry", str(tmp_path / "t.jsonl")]
    run = subprocess.Popen(
        ["strace", "-f", "-qq", "-o", str(trace), *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,  # strace and its tracees: one group to end together
    )
    try:
        # the service runs 0.3 s of arm time: without an arm it would wait for good
        while run.poll() is None and sim.poll() is None:
            time.sleep(0.1)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)  # (a killed strace leaves its tracee running)
        if sim.poll() is None:
            sim.kill()
    out, err = run.communicate()
    # it ran to its end (exit 1: it faulted, which is a path of calls to trace too)
    assert run.returncode in (0, 1) and '"cycles"' in out, (
        f"service: {err[-2000:]} emulator: {sim.communicate()[1][-2000:]}"
    )
    sim.communicate()
    used: set[str] = set()
    for ln in trace.read_text().splitlines():
        call = ln.split(None, 1)[1] if ln[:1].isdigit() else ln
        name = call.split("(", 1)[0]
        if name.isidentifier():
            used.add(name)
    assert {"mlockall", "sendto", "recvfrom"} <= used, used  # the trace saw the service loop
    print(f"\n{len(used)} distinct system calls, all admitted")
    # execve of the entry point itself comes before the filter applies; the rest after it
    assert used - allowed == set() and used & denied == set(), (used - allowed, used & denied)


def test_the_lock_directory_is_the_one_buslock_looks_for_and_the_install_makes_it() -> None:
    """deploy/tmpfiles.d/meshimp.conf makes meshimp's own lock directory at boot where
    /run/lock is root's alone: at the path bridge.buslock takes by default, root's (the
    only owner every user's check accepts and buslock takes it from), writable by the
    unit's group and sticky (each removes only its own files), inside the unit's
    ReadWritePaths; and the README's install installs and applies it."""
    from meshimp.bridge import buslock

    lines = [
        ln.split()
        for ln in (DEPLOY / "tmpfiles.d" / "meshimp.conf").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    assert len(lines) == 1, lines
    kind, path, mode, user, group, age = lines[0]
    assert (kind, path, user, age) == ("d", str(buslock.OWN_DIR), "root", "-")
    bits = int(mode, 8)
    assert bits & 0o1000 and bits & 0o020 and not bits & 0o002, mode  # sticky, group, not all
    assert bits & 0o2000, mode  # setgid: each lock file the group's, which alone opens it
    assert bits & 0o005 == 0o005, mode  # anyone may list it (a stranger's refusal names it)
    unit = _unit_settings()
    assert group == unit["Group"][0]
    writable = [Path(p.lstrip("-")) for v in unit["ReadWritePaths"] for p in v.split()]
    assert any(buslock.OWN_DIR.is_relative_to(p) for p in writable), writable
    readme = (DEPLOY / "README.md").read_text()
    install = readme.split("## Install", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    assert "deploy/tmpfiles.d/meshimp.conf /etc/tmpfiles.d/" in install, install
    assert "systemd-tmpfiles --create /etc/tmpfiles.d/meshimp.conf" in install, install
    assert install.index("useradd") < install.index("systemd-tmpfiles")  # its group first
