"""Red team s16, late: this session's changes attacked as a faulty drive (a firmware
that sets a reserved status bit, an arm babbling before its first state), a careless
operator (a service started with its stderr closed, the bundled configs against the
new tau_max rule) and at shutdown (which loops send the brake request). Real processes
and sockets where the earlier red team's helpers give them (``_session``: a service
process over UDP, this process the arm); in-process where a case must be exact."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.bridge.udp import write_key
from tests.test_redteam_s16_bridge import Babbler, _enabled, _heartbeat, _send
from tests.test_redteam_s16_prepare import MEMORY_LIMIT, _meshimp, _refused, _touches
from tests.test_service import RATE, Arm, FixedTorque, _cycles
from tests.test_service_stall import LockstepArm, _session

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
RESERVED = 1 << 6


# -- a faulty drive -----------------------------------------------------------------------


@pytest.mark.parametrize("enable", [False, True], ids=["inactive", "enable-requested"])
def test_a_babble_before_the_first_state_cannot_hold_a_cycle(enable: bool) -> None:
    """The arm babbles heartbeats back to back before it has sent any state (a drive's
    firmware at power-up, a gateway looping): the cycle must still return within
    ``STOP_SLICE`` (``meshimp run`` checks its stop flag, SIGTERM, between cycles; an
    enable request must be able to expire), not read the babble to its end."""
    ours, _theirs = InprocTransport.pair()
    link = Babbler(ours, states=False)
    loop = ServiceLoop(link, FixedTorque(), RATE, WatchdogLimits())
    loop.configure()
    if enable:
        loop.enable()
    link.left = 300_000  # (about a second of reading in Python)
    loop.run_cycle()
    assert link.left > 0, "the babble before the first state was read to its end in one cycle"


def test_a_firmware_setting_a_reserved_bit_on_every_state_faults_in_bounded_time(
    udp_key: Path,
) -> None:
    """ACTIVE, a drive (a firmware update) sets status bit 6 on every state from now on:
    no state of it gets torque, and the service FAULTs within the state watchdog's run
    (``missed_cycles``), not a stall, each frame counted as a bad frame."""

    def reserved(arm: LockstepArm, pid: int) -> list[int]:
        arm.torques.clear()
        sent = []
        for _ in range(12):  # (apart, so that each is read, not only the newest)
            sent.append(_send(arm, P.STATUS_ENABLED | RESERVED))
            time.sleep(0.02)
        return sent

    status, arm, sent, after = _session(udp_key, reserved)
    assert not _enabled([t for t in arm.torques if t.seq in sent]), arm.torques
    assert status["state"] == "fault", status
    assert "undecodable state frame" in status["last_fault"], status
    assert status["bad_frames"] >= 3 and not _enabled(after), status


def test_a_drive_fault_in_a_heartbeat_with_a_reserved_bit_still_faults(udp_key: Path) -> None:
    """ACTIVE, heartbeat 1 is clean; heartbeat 2 reports drive fault code 0x2310 with
    the drive-fault bit, and a reserved bit set (a firmware that also sets bit 6);
    heartbeat 3 is clean again. Refusing a frame the service cannot fully read must not
    make it less safe than reading it: a CRC-valid report of a drive fault FAULTs."""

    def report(arm: LockstepArm, pid: int) -> list[P.TorqueFrame | None]:
        _heartbeat(arm, 1)
        out = [arm.step()]
        _heartbeat(arm, 2, P.STATUS_ENABLED | P.STATUS_DRIVE_FAULT | RESERVED, 0x2310)
        out.append(arm.step())
        _heartbeat(arm, 3)
        return out + [arm.step()]

    status, _, answers, after = _session(udp_key, report)
    assert status["state"] == "fault" and "0x2310" in status["last_fault"], status
    assert not _enabled(after), after


def test_an_enable_refused_for_reserved_bits_says_so() -> None:
    """INACTIVE, enable requested; the drive sets bit 6 on every state it sends: none is
    taken, the request expires after ``enable_timeout``, and the reason in the status
    names what was wrong with the states that came (reserved status bits), not that
    no state came."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits(enable_timeout=0.1))
    loop.configure()
    arm = Arm(theirs)
    arm.status = P.STATUS_ENABLED | RESERVED
    loop.enable()
    end = time.monotonic() + 0.5
    while time.monotonic() < end and loop.status.last_fault is None:
        _cycles(loop, arm, 1)
        time.sleep(0.001)
    assert loop.state is Lifecycle.INACTIVE and loop.status.bad_frames > 0, loop.status
    assert "reserved status bits" in str(loop.status.last_fault), loop.status


# -- shutdown: which loops brake ---------------------------------------------------------


def _brakes(answers: list[tuple[int, object]]) -> list[object]:
    return [a for fid, a in answers if fid == P.LIFECYCLE_ID and a[0] == P.CMD_BRAKE]  # type: ignore[index]


@pytest.mark.parametrize(
    "where", ["configured", "handshake", "active", "fault"], ids=lambda w: str(w)
)
def test_every_loop_that_read_the_arm_brakes_at_shutdown(where: str) -> None:
    """The no-brake rule is for a loop never configured only: one configured and never
    enabled, one whose enable command went out (the drives may be enabling), one ACTIVE
    and one FAULTed each send the brake request at shutdown, once."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits())
    loop.configure()
    arm = Arm(theirs)
    _cycles(loop, arm, 2)
    if where != "configured":
        arm.status = 0  # (drives not enabled yet: the handshake is under way)
        loop.enable()
        _cycles(loop, arm, 2)
        assert any(fid == P.LIFECYCLE_ID for fid, _ in arm.answers()), "no enable command"
        if where != "handshake":
            arm.status = P.STATUS_ENABLED
            _cycles(loop, arm, 2)
            assert loop.state is Lifecycle.ACTIVE, loop.status
        if where == "fault":
            arm.status = P.STATUS_ENABLED | P.STATUS_ESTOP
            _cycles(loop, arm, 1)
            assert loop.state is Lifecycle.FAULT, loop.status
    arm.answers()
    loop.shutdown()
    assert len(_brakes(arm.answers())) == 1 and loop.state is Lifecycle.FINALIZED


def test_a_loop_never_configured_sends_nothing_at_shutdown() -> None:
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits())
    arm = Arm(theirs)
    arm.send_state()  # (the arm is there; the loop never read it)
    loop.shutdown()
    assert arm.answers() == [] and loop.state is Lifecycle.FINALIZED


# -- a careless operator -----------------------------------------------------------------


def test_a_command_with_its_stderr_closed_still_runs() -> None:
    """``meshimp ... 2>&-`` (a cron line, a wrapper closing what it does not read):
    Python sets sys.stderr to None, and the faulthandler the CLI enables must not turn
    that into a failed command (it raised RuntimeError 'sys.stderr is None', exit 1,
    with nothing on any stream)."""
    run = subprocess.run(
        ["sh", "-c", 'exec "$@" 2>&-', "sh", sys.executable, "-m", "meshimp", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0 and "usage: meshimp" in run.stdout, (run.returncode, run.stdout)


SHIPPED = sorted(
    [*CONFIG.glob("*.yaml"), *CONFIG.glob("experiments/*.yaml"), ROOT / "deploy/service.yaml"]
)


def _check(shipped: Path, tmp_path: Path, bus: dict[str, object] | None = None) -> str:
    """``meshimp config check`` of ``shipped`` with only the paths an install gives
    (model, mesh, key file) pointed at this tree and ``bus`` merged into its bus: its
    exit code and what it said."""
    data = yaml.safe_load(shipped.read_text())
    data["robot"]["model"] = str(CONFIG / "robots" / "miro.xml")
    data["surface"]["mesh"] = str(CONFIG / "phantoms" / "torso.obj")
    if "key_file" in data["bus"]:
        key = tmp_path / "udp.key"
        write_key(key)
        data["bus"]["key_file"] = str(key)
    data["bus"].update(bus or {})
    cfg = tmp_path / shipped.name
    cfg.write_text(yaml.safe_dump(data))
    run = subprocess.run(
        [sys.executable, "-m", "meshimp", "config", "check", str(cfg)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return f"{run.returncode}: {run.stdout}{run.stderr}"


@pytest.mark.parametrize("shipped", SHIPPED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_shipped_config_passes_the_check_with_the_tau_max_rule(
    shipped: Path, tmp_path: Path
) -> None:
    """The build now refuses a watchdog.tau_max above the model's joint limits, and the
    bus hosts are checked: every config the project ships (config/, the experiments,
    the deploy unit's) still passes ``meshimp config check``."""
    said = _check(shipped, tmp_path)
    assert said.startswith("0: ") and ": OK: " in said, said


@pytest.mark.parametrize(
    ("local", "peer"),
    [
        (["localhost", 47001], ["127.0.0.1", 47001]),
        (["127.0.0.1", 47001], ["0x7f000001", 47001]),
        (["127.0.0.1", 47001], ["0xffffffff", 47002]),
        (["127.0.0.1", 47001], ["0xe0000001", 47002]),
        (["127.0.0.1", 47001], ["0x0", 47002]),
        (["0.0.0.0", 47001], ["localhost", 47001]),
    ],
    ids=[
        "localhost-is-the-peer",
        "hex-is-the-local-end",
        "broadcast",
        "multicast",
        "unspecified",
        "every-interface-holds-the-peer",
    ],
)
def test_a_peer_name_resolving_to_a_refused_address_is_refused(
    local: list[object], peer: list[object], tmp_path: Path
) -> None:
    """``meshimp config check`` resolves the bus hosts: what the file may not say as an
    address (the peer the local end itself, a broadcast, multicast or unspecified
    peer) it may not say as a name that resolves to one either (glibc takes inet_aton's
    forms as names; a hosts file maps names to 0.0.0.0); refused in one line naming
    ``bus.peer``, exit 2 (a service talking to itself waits for ever for an arm)."""
    said = _check(CONFIG / "hands_on.yaml", tmp_path, {"local": local, "peer": peer})
    assert said.startswith("2: meshimp: error: bus.peer: "), said
    assert said.count("\n") == 1 and "resolves to" in said, said


# -- mesh prepare and register: the raw scan's read limit ----------------------------------


@pytest.mark.parametrize("command", ["prepare", "register"])
def test_a_scan_longer_than_its_size_says_is_read_in_bounded_memory(
    command: str, tmp_path: Path
) -> None:
    """A scan whose file holds more than its size said when it was opened (a scanner's
    export or a copy still writing it; here a /proc file behind the name, whose size
    says 0): the read goes on past the size in pieces, not in one read of the whole
    limit (5.12 GB at once: MemoryError, a traceback, in a 3 GB address space), and the
    bytes that are no mesh are refused in one line."""
    scan = tmp_path / "scan.stl"
    scan.symlink_to("/proc/self/cmdline")
    if command == "prepare":
        args = ["mesh", "prepare", str(scan), "--out", str(tmp_path / "out.obj")]
    else:
        args = ["register", "--mesh", str(scan), "--points", str(_touches(tmp_path))]
        args += ["--init", "0.5", "0", "0", "0", "0", "0"]
    _refused(_meshimp(*args, memory=MEMORY_LIMIT), scan)
