"""The python-can transport on python-can's own buses: ``virtual`` in this process (the
back-to-back suite: frames, the filter by sender, hostile frames, a failing bus, and
tests/test_service.py's service suite re-run over it) and ``udp_multicast`` between two
processes. On a kernel vcan0, tests/test_vcan.py runs it too (in the QEMU guest here)."""

from __future__ import annotations

import inspect
import json
import random
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml

from meshimp.bridge import protocol as P
from meshimp.bridge.pythoncan import PythonCanTransport
from meshimp.bridge.service import ServiceLoop, WatchdogLimits
from meshimp.bridge.transport import (
    BACKENDS,
    LATE_FRAMES,
    BusConfig,
    TransportError,
    open_link,
    open_transport,
)
from tests import test_service as service_suite
from tests.links import check_a_wait_ends_with_its_frame, controller_answers

ROOT = Path(__file__).resolve().parent.parent


def _state(seq: int, status: int = P.STATUS_ENABLED) -> bytes:
    rng = np.random.default_rng(seq)
    st = P.ArmState(
        seq, status, rng.uniform(-2, 2, 7), rng.uniform(-1, 1, 7), np.zeros(7), np.zeros(6)
    )
    return P.encode_state(st)


def _torque(seq: int) -> bytes:
    return P.encode_torque(P.TorqueFrame(seq, P.FLAG_ENABLE, np.linspace(-3, 3, 7)))


def _frame(fid: int, data: bytes, **kw: Any) -> can.Message:
    kw.setdefault("is_fd", True)
    kw.setdefault("is_extended_id", False)
    return can.Message(arbitration_id=fid, data=data, bitrate_switch=kw["is_fd"], **kw)


@pytest.fixture()
def channel() -> str:
    """A virtual channel of its own per test (python-can's virtual buses of one channel
    name see each other's frames within a process)."""
    return f"meshimp-{uuid.uuid4().hex[:8]}"


@pytest.fixture()
def ends(channel: str) -> Iterator[tuple[PythonCanTransport, PythonCanTransport, can.BusABC]]:
    """The controller's and the arm's transport on one virtual bus, and a raw python-can
    bus on it (another node: the test's hostile sender)."""
    ctl = PythonCanTransport("virtual", channel, receive_from="ARM")
    arm = PythonCanTransport("virtual", channel, receive_from="CONTROLLER")
    raw = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    yield ctl, arm, raw
    ctl.close()
    arm.close()
    raw.shutdown()


# -- opening ---------------------------------------------------------------------------


def test_registered_by_name_and_imported_only_when_opened() -> None:
    assert BACKENDS["python-can"] == ("meshimp.bridge.pythoncan", "PythonCanTransport")
    code = (
        "import sys, meshimp.bridge.transport, meshimp.bridge.service; "
        "print('can' in sys.modules, 'meshimp.bridge.pythoncan' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.split() == ["False", "False"], out.stderr
    t = open_transport("python-can", interface="virtual", channel="x", receive_from="ARM")
    assert isinstance(t, PythonCanTransport)
    t.close()
    t.close()  # idempotent


def test_an_interface_that_does_not_exist_is_refused_naming_the_valid_ones() -> None:
    with pytest.raises(TransportError) as err:
        PythonCanTransport("peak", "PCAN_USBBUS1")
    msg = str(err.value)
    assert "'peak'" in msg and "not a python-can interface" in msg
    assert all(name in msg for name in ("pcan", "kvaser", "socketcan", "virtual", "slcan"))


@pytest.mark.parametrize(
    ("interface", "channel"),
    [
        ("pcan", "PCAN_USBBUS1"),  # no PCANBasic library: OSError
        ("kvaser", "0"),  # no canlib: NameError from python-can's module
        ("slcan", "/dev/ttyACM0"),  # no pyserial: CanInterfaceNotImplementedError
        ("socketcan", "can0"),  # no AF_CAN in this kernel: OSError (EAFNOSUPPORT)
    ],
)
def test_an_unavailable_driver_is_a_transport_error_naming_interface_and_valid_ones(
    interface: str, channel: str
) -> None:
    try:
        t = PythonCanTransport(interface, channel)
    except TransportError as exc:
        msg = str(exc)
        assert f"python-can interface {interface!r} on channel {channel!r}" in msg
        assert "virtual" in msg and "udp_multicast" in msg  # the valid ones
        assert exc.__cause__ is not None  # the driver's own error is kept
        return
    t.close()
    pytest.skip(f"{interface} {channel} opened here: its driver and adapter are present")


@pytest.mark.parametrize(
    ("interface", "channel", "said"),
    [
        ("kvaser", "0", "Kvaser canlib is unavailable"),  # logged by python-can on import
        ("slcan", "/dev/ttyACM0", "without the serial module"),
    ],
)
def test_an_open_failure_is_one_line_with_what_python_can_logged(
    interface: str, channel: str, said: str
) -> None:
    """What python-can logs while a driver fails to load (a warning per module, in a
    fresh process) is part of the one error line, not lines of its own around it."""
    code = f"""
        import logging
        logging.basicConfig(format="%(levelname)s %(name)s: %(message)s")
        from meshimp.bridge.pythoncan import PythonCanTransport
        from meshimp.bridge.transport import TransportError
        try:
            PythonCanTransport({interface!r}, {channel!r})
        except TransportError as exc:
            print(exc)
    """
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=ROOT
    )
    assert out.stderr == ""
    (line,) = out.stdout.splitlines()
    assert line.startswith(f"python-can interface {interface!r} on channel {channel!r} cannot")
    assert said in line


def test_classic_can_and_options_that_collide_with_ours_are_refused(channel: str) -> None:
    with pytest.raises(TransportError, match="needs CAN FD"):
        PythonCanTransport("virtual", channel, fd=False)
    # an interface that opens as classic CAN (slcan, gs_usb, ...): virtual says it is one
    with pytest.raises(TransportError, match="opened virtual .* as classic CAN"):
        PythonCanTransport("virtual", channel, options={"protocol": can.CanProtocol.CAN_20})
    for key in ("bitrate", "fd", "can_filters", "receive_own_messages", "channel"):
        with pytest.raises(TransportError, match=f"options: {key!r} is set by"):
            PythonCanTransport("virtual", channel, options={key: 1})
    with pytest.raises(TransportError, match="no frames are sent by 'DRIVE'"):
        PythonCanTransport("virtual", channel, receive_from="DRIVE")
    assert not [b for b in can.interfaces.virtual.channels.get(channel, [])]  # none left open


# -- frames ----------------------------------------------------------------------------


def test_frames_cross_and_each_end_reads_only_the_other_sides_frames(
    ends: tuple[PythonCanTransport, PythonCanTransport, can.BusABC], channel: str
) -> None:
    ctl, arm, raw = ends
    monitor = PythonCanTransport("virtual", channel)
    second = PythonCanTransport("virtual", channel, receive_from="ARM")  # another controller
    try:
        for seq in range(20):
            assert arm.send(P.STATE_ID, _state(seq))
            got = ctl.recv(1.0)
            assert got is not None and got[0] == P.STATE_ID
            assert P.decode_state(got[1]).seq == seq and got[1] == _state(seq)
            assert ctl.send(P.TORQUE_ID, _torque(seq))
            back = arm.recv(1.0)
            assert back is not None and P.decode_torque(back[1]).seq == seq
            assert second.send(P.TORQUE_ID, _torque(seq))  # the arm reads this one too
            assert arm.recv(1.0) is not None
        assert ctl.recv(0.02) is None and arm.recv(0.0) is None  # nothing of its own side
        ids = [f[0] for f in iter(lambda: monitor.recv(0.0), None)]
        assert ids == [P.STATE_ID, P.TORQUE_ID, P.TORQUE_ID] * 20
        # on the wire: CAN FD with bit-rate switch, 11-bit ids, the protocol's lengths
        wire = [raw.recv(0.0) for _ in range(3)]
        assert all(m is not None and m.is_fd and m.bitrate_switch for m in wire)
        assert [(m.arbitration_id, m.is_extended_id, len(m.data)) for m in wire if m] == [
            (P.STATE_ID, False, 64),
            (P.TORQUE_ID, False, 20),
            (P.TORQUE_ID, False, 20),
        ]
        assert ctl.counters.received == 20 and ctl.counters.sent == 20
        assert ctl.counters.dropped_malformed == ctl.counters.bus_errors == 0
    finally:
        monitor.close()
        second.close()


def test_hostile_frames_from_the_bus_are_dropped_and_counted(
    ends: tuple[PythonCanTransport, PythonCanTransport, can.BusABC], channel: str
) -> None:
    """What another node may put on the bus: garbage of the right id and length (the
    codec's CRC catches it), wrong lengths (classic and FD), unknown and extended ids,
    remote and error frames. The filter by sender never returns another sender's frame
    or one that is not a standard data frame; a bus monitor reads them and counts them."""
    ctl, _, raw = ends
    monitor = PythonCanTransport("virtual", channel)
    rng = random.Random(7)
    garbage = bytes(rng.randrange(256) for _ in range(64))
    try:
        raw.send(_frame(P.STATE_ID, bytes(8), is_fd=False))  # classic, wrong length
        raw.send(_frame(P.STATE_ID, bytes(48)))  # FD, wrong length
        raw.send(_frame(0x123, bytes(64)))  # unknown id
        raw.send(_frame(P.STATE_ID, bytes(64), is_extended_id=True))  # 29-bit 0x100
        raw.send(can.Message(arbitration_id=P.STATE_ID, is_extended_id=False, is_remote_frame=True))
        raw.send(can.Message(arbitration_id=0x20000080, is_error_frame=True, dlc=8))
        raw.send(_frame(P.STATE_ID, garbage))  # right id and length
        raw.send(_frame(P.STATE_ID, _state(2)))
        got = ctl.recv(1.0)
        assert got == (P.STATE_ID, garbage)
        with pytest.raises(P.ProtocolError, match="CRC"):  # the codec's check
            P.decode_state(got[1])
        assert ctl.recv(1.0) == (P.STATE_ID, _state(2))
        assert ctl.recv(0.0) is None
        # the two wrong lengths counted; the rest never passed the filter by sender (as
        # the kernel's filter of the socketcan backend), the error frame a bus error
        assert (ctl.counters.dropped_malformed, ctl.counters.bus_errors) == (2, 1)
        assert ctl.counters.received == 2
        frames = list(iter(lambda: monitor.recv(0.0), None))
        assert frames == [(P.STATE_ID, garbage), (P.STATE_ID, _state(2))]
        # the monitor (no filter) read and counted unknown id, extended, remote too
        assert (monitor.counters.dropped_malformed, monitor.counters.bus_errors) == (5, 1)
    finally:
        monitor.close()


def test_fuzzed_frames_never_come_back_as_a_frame_of_the_wrong_id_or_length(
    ends: tuple[PythonCanTransport, PythonCanTransport, can.BusABC],
) -> None:
    ctl, _, raw = ends
    rng = random.Random(1)
    lengths = [0, 1, 7, 8, 12, 16, 20, 24, 32, 48, 64]
    sent = 0
    for _ in range(2000):
        fid = rng.choice([P.STATE_ID, P.HEARTBEAT_ID, P.TORQUE_ID, P.LIFECYCLE_ID, 0x7FF, 0])
        data = bytes(rng.randrange(256) for _ in range(rng.choice(lengths)))
        raw.send(
            _frame(
                fid,
                data,
                is_extended_id=rng.random() < 0.1,
                is_fd=len(data) > 8 or rng.random() < 0.5,
            )
        )
        sent += 1
    # (a drain ends after LATE_FRAMES skipped ones: read until the queue is empty)
    got = [f for _ in range(sent) if (f := ctl.recv(0.0)) is not None]
    arm_frames = {P.STATE_ID: 64, P.HEARTBEAT_ID: 8}
    assert got and all(arm_frames.get(fid) == len(data) for fid, data in got)
    assert ctl.counters.received == len(got)


def test_a_drain_returns_every_queued_frame_then_none(
    ends: tuple[PythonCanTransport, PythonCanTransport, can.BusABC],
) -> None:
    """``recv(0.0)`` (the service's drain to the newest state): a frame of another sender
    queued between two states is skipped, not taken for an empty queue (python-can's own
    software filter ends a zero-timeout read at the first frame it filters out)."""
    ctl, arm, raw = ends
    arm.send(P.STATE_ID, _state(1))
    raw.send(_frame(P.TORQUE_ID, _torque(1)))  # a second controller's answer
    raw.send(_frame(P.STATE_ID, bytes(12)))  # and a malformed one
    arm.send(P.STATE_ID, _state(2))
    arm.send(P.HEARTBEAT_ID, P.encode_small(P.HEARTBEAT_ID, P.STATUS_ENABLED, 0, 1))
    got = [f[0] for f in iter(lambda: ctl.recv(0.0), None)]
    assert got == [P.STATE_ID, P.STATE_ID, P.HEARTBEAT_ID]
    assert ctl.counters.dropped_malformed == 1
    assert ctl.recv(0.0) is None


@pytest.mark.parametrize("busy_poll", [False, True])
def test_a_wait_returns_the_frame_when_it_comes_and_none_at_its_timeout(
    channel: str, busy_poll: bool
) -> None:
    ctl = PythonCanTransport("virtual", channel, receive_from="ARM", busy_poll=busy_poll)
    arm = PythonCanTransport("virtual", channel, receive_from="CONTROLLER")
    raw = can.Bus(interface="virtual", channel=channel, ignore_config=True)

    def foreign() -> None:
        raw.send(_frame(P.TORQUE_ID, _torque(1)))  # not for us: the wait goes on

    try:
        check_a_wait_ends_with_its_frame(ctl, arm, foreign)
    finally:
        for t in (ctl, arm):
            t.close()
        raw.shutdown()


FLOODS = {
    "error": can.Message(arbitration_id=0x20000080, is_error_frame=True, dlc=8),
    "foreign": _frame(P.TORQUE_ID, _torque(1)),  # a second controller's answers
    "malformed": _frame(P.STATE_ID, bytes(12)),  # the arm's id, a wrong length
}


@pytest.mark.parametrize("kind", list(FLOODS))
def test_a_flood_of_frames_not_for_us_ends_the_wait_at_its_timeout(channel: str, kind: str) -> None:
    """Another node floods the bus with frames the transport skips (error frames,
    another sender's, malformed ones of the arm's id): a wait still ends by its
    timeout (before, it read past them for as long as they came, so the service's
    state watchdog could not count the missed cycles), and once the flood is over the
    state behind it is read."""
    timeout, flood_s = 0.1, 4.0
    ctl = PythonCanTransport("virtual", channel, receive_from="ARM")
    # what the virtual bus's driver has delivered to this end: a queue another node's
    # sends fill one deep copy at a time, slower than the transport reads, so the flood
    # fills it as an adapter's driver does in an error storm, faster than any reader
    delivered = ctl._bus.queue
    done = threading.Event()

    def flood() -> None:
        end = time.monotonic() + flood_s  # (bounded: without the fix recv returns after it)
        while not done.is_set() and time.monotonic() < end:
            if delivered.qsize() < 10_000:
                delivered.put(FLOODS[kind])
            else:
                time.sleep(0.001)

    thread = threading.Thread(target=flood)
    thread.start()
    try:
        time.sleep(0.05)  # the flood is on
        t0 = time.monotonic()
        got = ctl.recv(timeout)
        waited = time.monotonic() - t0
        flooding = thread.is_alive()
    finally:
        done.set()
        thread.join()
    try:
        assert got is None and flooding
        assert waited < timeout + 0.5, f"recv({timeout}) took {waited:.3f} s in the flood"
        skipped = ctl.counters.bus_errors + ctl.counters.dropped_malformed
        assert skipped == 0 if kind == "foreign" else skipped > 0
        arm = PythonCanTransport("virtual", channel, receive_from="CONTROLLER")
        arm.send(P.STATE_ID, _state(5))
        frames = iter(lambda: ctl.recv(1.0), None)  # the flood's rest, then the state
        assert next(frames, None) == (P.STATE_ID, _state(5))
        arm.close()
    finally:
        ctl.close()


def test_a_mixed_flood_is_skipped_at_most_late_frames_past_the_deadline(channel: str) -> None:
    """Foreign frames (skipped by the backend) interleaved with malformed ones of the
    arm's id (dropped by the base class): the two layers share one LATE_FRAMES budget
    past the deadline (each counted its own, so a drain read (LATE_FRAMES + 1) ** 2
    frames of such a flood)."""
    ctl = PythonCanTransport("virtual", channel, receive_from="ARM")
    delivered = ctl._bus.queue
    for _ in range(60):
        for _ in range(LATE_FRAMES):
            delivered.put(FLOODS["foreign"])
        delivered.put(FLOODS["malformed"])
    queued = delivered.qsize()
    try:
        assert ctl.recv(0.0) is None
        assert queued - delivered.qsize() <= LATE_FRAMES + 1
    finally:
        ctl.close()


# -- a failing bus ---------------------------------------------------------------------


def test_a_send_the_bus_refuses_is_counted_and_returns_false(channel: str) -> None:
    """python-can raises CanOperationError when a frame cannot go out (here: the peer's
    receive queue is full, then the bus closed under the transport): ``send`` returns
    False and counts it, as the base class says; nothing raises."""
    ctl = PythonCanTransport("virtual", channel, receive_from="ARM")
    arm = PythonCanTransport(
        "virtual", channel, receive_from="CONTROLLER", options={"rx_queue_size": 1}
    )
    try:
        assert ctl.send(P.TORQUE_ID, _torque(1))
        assert not ctl.send(P.TORQUE_ID, _torque(2))  # nobody read the first
        assert (ctl.counters.sent, ctl.counters.send_errors) == (1, 1)
        ctl._bus.shutdown()
        assert not ctl.send(P.TORQUE_ID, _torque(3))
        assert ctl.counters.send_errors == 2
    finally:
        ctl.close()
        arm.close()


def test_a_bus_that_fails_on_read_is_counted_and_the_wait_ends_as_a_silent_one(
    channel: str,
) -> None:
    """The bus closed under the transport (python-can: CanOperationError on every read):
    ``recv`` counts the errors and returns None when its wait is over, never raises,
    and does not spin through the wait."""
    ctl = PythonCanTransport("virtual", channel, receive_from="ARM")
    ctl._bus.shutdown()
    t0 = time.monotonic()
    assert ctl.recv(0.1) is None
    assert time.monotonic() - t0 >= 0.1
    # the base class's policy for failed reads (tests/test_transport.py): once retried,
    # then the wait is slept; the failure named
    assert ctl.counters.recv_errors == 2 and ctl.counters.bus_errors == 0
    assert ctl.failure is not None and ctl.failure.startswith("EIO: virtual:")
    assert ctl.recv(0.0) is None and ctl.counters.recv_errors == 4
    ctl.close()


def test_one_failed_read_costs_no_frame(
    ends: tuple[PythonCanTransport, PythonCanTransport, can.BusABC], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A single CanError (one undecodable datagram of udp_multicast, a driver's transient
    error) is counted and the wait goes on: the state queued behind it is returned."""
    ctl, arm, _ = ends
    real = ctl._bus.recv
    calls = {"n": 0}

    def flaky(timeout: float | None = None) -> can.Message | None:
        calls["n"] += 1
        if calls["n"] == 1:
            raise can.CanOperationError("could not unpack received message")
        return real(timeout)

    monkeypatch.setattr(ctl._bus, "recv", flaky)
    arm.send(P.STATE_ID, _state(4))
    assert ctl.recv(1.0) == (P.STATE_ID, _state(4))
    assert ctl.counters.recv_errors == 1 and ctl.failure is None


# -- the service suite over python-can's virtual bus ------------------------------------

_SERVICE_CASES: list[tuple[str, dict[str, Any]]] = [
    (name, {})
    for name, fn in vars(service_suite).items()
    if name.startswith("test_")
    and "_loop(" in inspect.getsource(fn)
    and not inspect.signature(fn).parameters
] + [("test_missing_states_fault_at_exactly_the_limit", {"dropped": d}) for d in (1, 2, 3, 5)]


@pytest.fixture()
def service_over_virtual(channel: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """tests/test_service.py's ``_loop`` with both ends on python-can's virtual bus."""
    opened: list[PythonCanTransport] = []

    def _loop(controller: Any, **limits: Any) -> tuple[ServiceLoop, Any]:
        ours = PythonCanTransport("virtual", channel, receive_from="ARM")
        theirs = PythonCanTransport("virtual", channel, receive_from="CONTROLLER")
        opened.extend((ours, theirs))
        loop = ServiceLoop(ours, controller, service_suite.RATE, WatchdogLimits(**limits))
        loop.configure()
        return loop, service_suite.Arm(theirs)  # type: ignore[arg-type]

    monkeypatch.setattr(service_suite, "_loop", _loop)
    yield
    assert opened, "the case did not go through _loop"
    for t in opened:
        t.close()


@pytest.mark.parametrize(
    ("name", "params"),
    _SERVICE_CASES,
    ids=[n + "".join(f"[{k}={v}]" for k, v in p.items()) for n, p in _SERVICE_CASES],
)
def test_the_service_suite_over_python_can_virtual(
    name: str, params: dict[str, Any], service_over_virtual: None
) -> None:
    assert len(_SERVICE_CASES) >= 12
    case: Callable[..., None] = getattr(service_suite, name)
    case(**params)


# -- two processes over udp_multicast ---------------------------------------------------

_MULTICAST = pytest.mark.skipif(
    __import__("importlib.util").util.find_spec("msgpack") is None,
    reason="python-can's udp_multicast needs msgpack (python-can[multicast]); not installed",
)
GROUP = "239.74.163.2"  # python-can's IPv4 default group (TTL 1: the local segment only)


def _multicast_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


@_MULTICAST
def test_between_two_processes_over_udp_multicast() -> None:
    """A separate process plays the arm on python-can's udp_multicast bus: states out,
    torques back. Each end also hears its own datagrams (multicast loops them back): the
    filter by sender keeps them out. An undecodable datagram sent to the group mid-run
    is one counted failed read on each end, not a lost frame."""
    port = _multicast_port()
    arm = textwrap.dedent(f"""
        from meshimp.bridge.pythoncan import PythonCanTransport
        from tests.links import arm_sends_states
        t = PythonCanTransport("udp_multicast", {GROUP!r}, receive_from="CONTROLLER",
                               options={{"port": {port}}})
        print("ready", flush=True)
        input()
        got = arm_sends_states(t, 50, 2.0)
        print(got, t.counters.recv_errors, t.counters.received, flush=True)
        t.close()
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", arm],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    ctl = PythonCanTransport("udp_multicast", GROUP, receive_from="ARM", options={"port": port})
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        assert proc.stdout.readline().strip() == "ready"
        proc.stdin.write("\n")
        proc.stdin.flush()

        def junk_at_25(seq: int) -> None:
            if seq == 25:
                junk.sendto(b"\xc1 not msgpack", (GROUP, port))

        controller_answers(ctl, 50, before=junk_at_25)
        out, _ = proc.communicate(timeout=30)
    finally:
        junk.close()
        ctl.close()
        if proc.poll() is None:
            proc.kill()
    got, arm_errors, arm_received = (int(x) for x in out.split())
    assert (got, arm_received) == (50, 50)  # every answer, none of its own states read
    assert arm_errors == 1 and ctl.counters.recv_errors == 1
    assert ctl.counters.received == 50 and ctl.counters.dropped_malformed == 0


@_MULTICAST
def test_udp_multicast_in_one_process_round_trip() -> None:
    port = _multicast_port()
    ctl = PythonCanTransport("udp_multicast", GROUP, receive_from="ARM", options={"port": port})
    arm = PythonCanTransport(
        "udp_multicast", GROUP, receive_from="CONTROLLER", options={"port": port}
    )
    try:
        assert arm.send(P.STATE_ID, _state(3))
        assert ctl.recv(2.0) == (P.STATE_ID, _state(3))
        assert arm.recv(0.05) is None  # its own state, looped back, filtered
    finally:
        ctl.close()
        arm.close()


# -- from the service config -----------------------------------------------------------


def test_open_link_gives_each_side_the_other_sides_frames(channel: str) -> None:
    bus = BusConfig(
        transport="python-can", interface="virtual", channel=channel, options={"rx_queue_size": 64}
    )
    ctl, arm = open_link(bus, "controller"), open_link(bus, "arm")
    try:
        assert isinstance(ctl, PythonCanTransport) and isinstance(arm, PythonCanTransport)
        assert arm.send(P.STATE_ID, _state(5)) and ctl.recv(1.0) == (P.STATE_ID, _state(5))
        assert ctl.send(P.TORQUE_ID, _torque(5)) and arm.recv(1.0) == (P.TORQUE_ID, _torque(5))
        assert ctl.recv(0.0) is None and arm.recv(0.0) is None
    finally:
        ctl.close()
        arm.close()
    with pytest.raises(TransportError, match=r"no python-can interface \(bus.interface\)"):
        open_link(BusConfig(transport="python-can", channel=channel), "controller")
    # (the service config refuses what the transport sets: tests/test_config_schema.py)
    with pytest.raises(ValueError, match=r"set by bus.bitrate_nominal, not here"):
        BusConfig(transport="python-can", interface="virtual", options={"bitrate": 5})


@_MULTICAST
def test_service_and_emulator_over_udp_multicast_hold_the_force(tmp_path: Path) -> None:
    """``meshimp sim`` and ``meshimp run`` as two processes, the bus python-can's
    udp_multicast (3 kHz lockstep, hands-on at 3 N): no fault, the force held, every
    state answered, no bus error."""
    from tests import services, test_hil

    cfg = yaml.safe_load(services.hil_config(tmp_path, force=test_hil.FORCE).read_text())
    cfg["bus"] = {
        "transport": "python-can",
        "interface": "udp_multicast",
        "channel": GROUP,
        "options": {"port": _multicast_port()},
    }
    path = tmp_path / "multicast.yaml"
    path.write_text(yaml.safe_dump(cfg))
    truth = tmp_path / "truth.json"
    sim = services.meshimp("sim", "--config", str(path), "--duration", "2.5", "--truth", str(truth))
    run = services.meshimp("run", "--config", str(path), "--enable", "--duration", "2.4")
    try:
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
        sim.communicate(timeout=120)
    finally:
        for proc in (run, sim):
            if proc.poll() is None:
                proc.kill()
    status = json.loads(out)
    assert status["faults"] == 0 and status["cycles"] > 0.9 * 2.4 * 3000, err
    c = status["counters"]
    assert c["bus_errors"] == c["recv_errors"] == 0
    assert c["dropped_malformed"] == 0 and c["send_errors"] == 0
    assert c["received"] >= status["cycles"] and status["timeouts"] <= 3, status
    tr = test_hil._truth(truth)
    settled = (tr["t"] > 1.5) & (tr["t"] < 2.3)
    assert np.abs(tr["contact_force"][settled] - test_hil.FORCE).max() < 0.1 * test_hil.FORCE
