"""Red team s16: the running bridge attacked as a faulty drive (states and heartbeats
that pass the CRC with wrong or contradictory fields, a babbling arm, frames of the
wrong id) and as a hostile local user (the control socket, a second service, floods of
forged and garbage datagrams). Real processes and sockets: a service process over UDP
with this process as the arm crafting its frames (``tests.test_service_stall._session``),
or ``meshimp run`` with ``meshimp sim``; in-process only where a case must be exact (an
arm that babbles faster than any loop reads)."""

from __future__ import annotations

import importlib.util
import signal
import socket
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.ctl import ControlServer, ControlSocketError
from meshimp.bridge.ctl import send as ctl_send
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.pythoncan import PythonCanTransport
from meshimp.bridge.service import LIFECYCLE_INTERVAL, Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.run import run_service
from meshimp.schema import load
from tests.test_hil import config  # noqa: F401 - the fixture
from tests.test_pythoncan import GROUP, _multicast_port
from tests.test_service import RATE, Arm, FixedTorque, _cycles
from tests.test_service import _enabled as _enabled_answers
from tests.test_service_stall import LockstepArm, _session

ZERO = np.zeros(7)


def _send(arm: LockstepArm, status: int = P.STATUS_ENABLED, data: bytes | None = None) -> int:
    """One state from the arm, ``data`` as it is or an ArmState with ``status``; its seq."""
    seq = arm.seq % 256
    if data is None:
        data = P.encode_state(P.ArmState(seq, status, ZERO, ZERO, ZERO, np.zeros(6)))
    arm.link.send(P.STATE_ID, data)
    arm.seq += 1
    return seq


def _heartbeat(
    arm: LockstepArm, counter: int, status: int = P.STATUS_ENABLED, code: int = 0
) -> None:
    arm.link.send(P.HEARTBEAT_ID, P.encode_small(P.HEARTBEAT_ID, status, code, counter))


def _enabled(torques: list[P.TorqueFrame | None]) -> list[P.TorqueFrame]:
    return [t for t in torques if t is not None and t.flags & P.FLAG_ENABLE]


# -- a faulty drive -----------------------------------------------------------------------


@pytest.mark.parametrize("counter", [1, 2], ids=["same-counter", "fresh-counter"])
def test_a_heartbeat_reporting_a_drive_fault_faults_whatever_its_counter(
    counter: int, udp_key: Path
) -> None:
    """ACTIVE, the arm's heartbeat 1 reports nothing wrong; the next one reports a drive
    fault (code 0x2310) with the counter moved or not (a drive whose counter is stuck:
    the counter says whether it lives, not whether its report counts), and the one
    after it clears the fault again. The service FAULTs at the report, naming the code,
    and stays FAULTed: no controller torque from then on."""

    def report(arm: LockstepArm, pid: int) -> list[P.TorqueFrame | None]:
        _heartbeat(arm, 1)
        out = [arm.step()]
        _heartbeat(arm, counter, P.STATUS_ENABLED | P.STATUS_DRIVE_FAULT, 0x2310)
        out.append(arm.step())
        _heartbeat(arm, counter + 1)  # cleared
        return out + [arm.step()]

    status, _, answers, after = _session(udp_key, report)
    assert status["state"] == "fault", status
    assert status["last_fault"].startswith("heartbeat: drive fault code 0x2310"), status
    assert len(_enabled(answers)) == 1 and not _enabled(after), (answers, after)


@pytest.mark.parametrize("bit", [1 << 6, 1 << 7])
def test_a_state_with_a_reserved_status_bit_gets_no_torque_and_is_counted(
    bit: int, udp_key: Path
) -> None:
    """Status bits 6 and 7 mean nothing in this protocol (docs/protocol.md: a frame with
    reserved bits set is dropped and counted): a drive that sets one reports a state the
    service cannot read, however its CRC holds. Three such states ACTIVE, then a good
    one (below the state watchdog's 10): none of the three answered, each a bad frame
    (or stale behind the next, when they queue), the good one controlled. A heartbeat
    with the bit is a bad heartbeat."""

    def reserved(arm: LockstepArm, pid: int) -> tuple[list[int], P.TorqueFrame | None]:
        _heartbeat(arm, 1, P.STATUS_ENABLED | bit)
        arm.torques.clear()
        bad = []
        for _ in range(3):  # (apart, so that the service reads each one, not the newest)
            bad.append(_send(arm, P.STATUS_ENABLED | bit))
            time.sleep(0.02)
        return bad, arm.step()

    status, arm, (bad, good), after = _session(udp_key, reserved)
    assert not {t.seq for t in arm.torques} & set(bad), arm.torques
    assert status["bad_frames"] >= 1 and status["bad_frames"] + status["stale"] == 3, status
    assert status["bad_heartbeats"] == 1 and status["heartbeats"] == 0, status
    assert good is not None and good.flags & P.FLAG_ENABLE, arm.torques
    assert status["state"] == "active" and len(_enabled(after)) == 10, status


def test_frames_of_the_controller_s_ids_from_the_arm_are_counted_not_acted_on(
    udp_key: Path,
) -> None:
    """The arm sends a TorqueCommand and a Lifecycle frame (a gateway looping the
    controller's frames back, a drive's firmware echoing them): not the arm's to send,
    counted (``foreign_frames``), and the states around them are answered as before."""

    def foreign(arm: LockstepArm, pid: int) -> list[P.TorqueFrame | None]:
        arm.link.send(P.TORQUE_ID, P.encode_torque(P.TorqueFrame(arm.seq % 256, 1, ZERO)))
        arm.link.send(P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, P.CMD_RESET, 1, 0))
        return [arm.step()]

    status, _, answers, after = _session(udp_key, foreign)
    assert status["foreign_frames"] == 2, status
    assert status["state"] == "active" and len(_enabled(answers + after)) == 11, status


class Babbler(InprocTransport):
    """An arm whose firmware babbles: once ``left`` is set, every read returns a new
    frame at once (a fresh heartbeat, or a state of the next seq), faster than any
    loop reads, until ``left`` runs out (so that a loop that reads it all ends too)."""

    def __init__(self, end: InprocTransport, states: bool) -> None:
        super().__init__(end._inbox, end._outbox)
        self.states, self.left, self.n = states, 0, 0

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        if self.left <= 0:
            return super()._recv_raw(timeout)
        self.left -= 1
        self.n += 1
        if self.states:
            st = P.ArmState((3 + self.n) % 256, P.STATUS_ENABLED, ZERO, ZERO, ZERO, np.zeros(6))
            return P.STATE_ID, P.encode_state(st)
        return P.HEARTBEAT_ID, P.encode_small(P.HEARTBEAT_ID, P.STATUS_ENABLED, 0, self.n % 256)


@pytest.mark.parametrize("states", [False, True], ids=["heartbeats", "states"])
def test_a_babbling_arm_cannot_hold_a_cycle_and_faults_the_service(states: bool) -> None:
    """ACTIVE, the arm babbles heartbeats (no state among them) or states of ever newer
    seq, back to back: each cycle returns (``meshimp run`` checks its stop flag and the
    control socket's requests between cycles) long before the babble ends, and the
    service FAULTs: heartbeats are no state (the state watchdog's misses), and of a run
    of states the newest read says how many were lost (or the clock, past the seq's
    horizon). Before, one cycle read the
    whole babble: a loop that heard no SIGTERM and counted no miss for as long as it
    lasted."""
    ours, theirs = InprocTransport.pair()
    link = Babbler(ours, states)
    loop = ServiceLoop(link, FixedTorque(), RATE, WatchdogLimits())
    loop.configure()
    arm = Arm(theirs)
    loop.enable()
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE, loop.status
    arm.answers()
    link.left = 2_000_000  # (seconds of reading in Python)
    for _ in range(3):
        loop.run_cycle()
    assert link.left > 0, "the babble was read to its end in one cycle"
    assert loop.state is Lifecycle.FAULT, loop.status
    # (a run of states: the seq's gap or, past SEQ_AMBIGUOUS periods, the clock counts)
    whys = ("state frames missing", "states queued") if states else ("no state frame",)
    assert any(why in str(loop.status.last_fault) for why in whys), loop.status
    assert not _enabled_answers(arm.answers())


# -- a hostile or careless local user ----------------------------------------------------


@pytest.mark.skipif(
    importlib.util.find_spec("msgpack") is None,
    reason="python-can's udp_multicast needs msgpack (python-can[multicast]); not installed",
)
def test_a_second_service_refused_its_control_socket_sends_nothing_on_the_bus(
    config: Path,  # noqa: F811 - the fixture
    tmp_path: Path,
) -> None:
    """Two ``meshimp run`` of one config started together (a unit and a hand, a script
    run twice) on a shared bus: both pass the config check before either binds the
    control socket, the second finds it live once its controller is built, and is
    refused. It must say nothing on the bus: a brake request from it would stop the
    first service's arm mid-scan (over CAN any process can send; python-can's
    udp_multicast here, a listener on the group as the arm)."""
    sock = tmp_path / "ctl.sock"
    port = _multicast_port()
    bus = {"transport": "python-can", "interface": "udp_multicast", "channel": GROUP}
    cfg = load(config, {"bus": {**bus, "options": {"port": port}}, "control_socket": str(sock)})
    arm = PythonCanTransport(
        "udp_multicast", GROUP, receive_from="CONTROLLER", options={"port": port}
    )
    first = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # the first service's, live
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        first.bind(str(sock))
        first.listen(1)
        with pytest.raises(ControlSocketError, match="in use by a running service"):
            run_service(cfg, True, 0.05)
        heard = arm.recv(0.5)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        first.close()
        arm.close()
    assert heard is None, heard


def test_a_storm_of_control_requests_sends_at_most_a_lifecycle_frame_per_10_ms(
    tmp_path: Path,
) -> None:
    """Sixteen clients ask ``disable`` at once while the loop is between two cycles; the
    loop serves them all before its next state. The Lifecycle frame has the bus's
    highest priority and its budget is 100 Hz (docs/protocol.md): one disable goes out,
    the rest wait for the next slot (10 ms of arm time or of wall-clock), not sixteen
    frames at once (a storm sent 350 Hz of them before). Every client is answered."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), RATE, WatchdogLimits())
    server = ControlServer(tmp_path / "ctl.sock", loop.snapshot)
    loop.requests = server.requests
    loop.configure()
    arm = Arm(theirs)
    answers: list[dict[str, object]] = []
    clients = [
        threading.Thread(target=lambda: answers.append(ctl_send(server.path, {"cmd": "disable"})))
        for _ in range(16)
    ]
    try:
        _cycles(loop, arm, 3)
        arm.answers()
        for c in clients:
            c.start()
        end = time.monotonic() + 30.0
        while server.requests.qsize() < 16:  # all of them queued for the loop
            assert time.monotonic() < end, "the requests never reached the loop"
            time.sleep(0.001)
        t0 = time.monotonic()
        _cycles(loop, arm, 1)
        took = time.monotonic() - t0
        for c in clients:
            c.join(30.0)
        frames = [a for fid, a in arm.answers() if fid == P.LIFECYCLE_ID]
        _cycles(loop, arm, 31)  # 10 ms of arm time: the waiting one goes out
        later = [a for fid, a in arm.answers() if fid == P.LIFECYCLE_ID]
    finally:
        server.close()
    assert answers == [{"ok": True, "state": "inactive"}] * 16, answers
    assert 1 <= len(frames) <= 1 + took // LIFECYCLE_INTERVAL, (frames, took)
    assert [f[0] for f in frames + later] == [P.CMD_DISABLE] * len(frames + later)
    assert len(later) == 1, later


@pytest.mark.parametrize("target", ["stale-socket", "file", "dangling"])
def test_a_symlink_planted_at_the_control_socket_is_refused_and_left(
    target: str, tmp_path: Path
) -> None:
    """A symlink at the control socket's path (to another service's stale socket, to a
    file, to nothing): refused at start, never followed, and the link and what it
    points to are left as they are (a stale socket is removed only at the path itself)."""
    where = tmp_path / "elsewhere"
    if target == "stale-socket":
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.bind(str(where))  # closed without listening: stale
    elif target == "file":
        where.write_text("keep me\n")
    link = tmp_path / "ctl.sock"
    link.symlink_to(where)
    with pytest.raises(ControlSocketError, match="a symbolic link to .* not a socket; left as"):
        ControlServer(link, dict)
    assert link.is_symlink() and link.readlink() == where
    if target == "stale-socket":
        assert stat.S_ISSOCK(where.lstat().st_mode)
    elif target == "file":
        assert where.read_text() == "keep me\n"


@pytest.mark.parametrize(
    ("shift", "why"), [(0, "duplicate states"), (-5, "out-of-order states")], ids=["repeat", "back"]
)
def test_a_drive_repeating_or_going_back_in_seq_faults_and_nothing_is_answered_twice(
    shift: int, why: str, udp_key: Path
) -> None:
    """ACTIVE, the drive sends three states of the seq it just sent (a frozen cycle
    counter) or of one five back: no torque for any of them, the FAULT at the third
    (``duplicate_cycles``, ``out_of_order_cycles``: 3), no controller torque after."""

    def replay(arm: LockstepArm, pid: int) -> list[P.TorqueFrame | None]:
        seq = arm.send()
        first = arm.answer(seq, 5.0)
        arm.torques.clear()
        old = (seq + shift) % 256
        data = P.encode_state(P.ArmState(old, P.STATUS_ENABLED, ZERO, ZERO, ZERO, np.zeros(6)))
        for _ in range(3):  # (apart: each one read, not the newest of a queue)
            arm.link.send(P.STATE_ID, data)
            time.sleep(0.02)
        return [first, arm.step()]

    status, arm, (first, nxt), after = _session(udp_key, replay)
    assert first is not None and first.flags & P.FLAG_ENABLE
    assert status["state"] == "fault" and why in status["last_fault"], status
    assert not _enabled([nxt, *after]) and not _enabled(list(arm.torques)), arm.torques
