"""UDP sessions: datagrams recorded in one session are refused after either side restarts.

A tap (a real UDP proxy on loopback, the man in the middle a hostile process or a faulty
switch would be) carries the traffic between the two transports and records it; the
replays come from the tap's socket, the address each side trusts.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from meshimp.bridge import protocol as P
from meshimp.bridge.udp import UdpTransport, connect
from meshimp.loopback import free_port


class Tap:
    """Forwards datagrams between a (service) and b (arm) and records each direction."""

    def __init__(self, port_a: int, port_b: int):
        self.to_a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a's peer address
        self.to_b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # b's peer address
        self.to_a.bind(("127.0.0.1", 0))
        self.to_b.bind(("127.0.0.1", 0))
        self.a, self.b = ("127.0.0.1", port_a), ("127.0.0.1", port_b)
        self.a_to_b: list[bytes] = []
        self.b_to_a: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def port_for_a(self) -> int:
        return int(self.to_a.getsockname()[1])

    @property
    def port_for_b(self) -> int:
        return int(self.to_b.getsockname()[1])

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.to_a, self.to_b], [], [], 0.01)
            for s in ready:
                try:
                    data, _ = s.recvfrom(4096)
                    if s is self.to_a:
                        self.a_to_b.append(data)
                        self.to_b.sendto(data, self.b)
                    else:
                        self.b_to_a.append(data)
                        self.to_a.sendto(data, self.a)
                except OSError:
                    pass  # a side is down (restarting): ICMP refused

    def replay_to_b(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.to_b.sendto(d, self.b)

    def replay_to_a(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self.to_a.sendto(d, self.a)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.to_a.close()
        self.to_b.close()


@pytest.fixture()
def tap() -> Iterator[Tap]:
    t = Tap(free_port(), free_port())
    yield t
    t.close()


def _service(tap: Tap, udp_key: Path) -> UdpTransport:
    return UdpTransport(tap.a, ("127.0.0.1", tap.port_for_a), udp_key)


def _arm(tap: Tap, udp_key: Path) -> UdpTransport:
    return UdpTransport(tap.b, ("127.0.0.1", tap.port_for_b), udp_key)


def _state(seq: int) -> bytes:
    return P.encode_state(P.ArmState(seq, 0, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6)))


def _torque(seq: int, nm: float) -> bytes:
    return P.encode_torque(P.TorqueFrame(seq, 1, np.full(7, nm)))


def _lifecycle(command: int, counter: int) -> bytes:
    return P.encode_small(P.LIFECYCLE_ID, command, counter, 0)


def _connect(service: UdpTransport, arm: UdpTransport, timeout: float = 5.0) -> None:
    """Until a state goes arm -> service and a torque back (however the two get there)."""
    deadline = time.monotonic() + timeout
    seq = 0
    while time.monotonic() < deadline:
        seq = (seq + 1) % 256
        arm.send(P.STATE_ID, _state(seq))
        got = service.recv(0.02)
        if got is None or got[0] != P.STATE_ID:
            arm.recv(0.0)  # the arm's half of any handshake
            continue
        service.send(P.TORQUE_ID, _torque(P.decode_state(got[1]).seq, 0.0))
        back = arm.recv(0.1)
        if back is not None and back[0] == P.TORQUE_ID:
            return
    raise AssertionError("no exchange between the two sides")


def _drain(t: UdpTransport) -> list[tuple[int, bytes]]:
    out = []
    while (f := t.recv(0.05)) is not None:
        out.append(f)
    return out


def _record_session(tap: Tap, service: UdpTransport, arm: UdpTransport) -> tuple[list, list]:
    """The service sends RESET, ENABLE and a 20 Nm TorqueCommand, the arm a state; the
    arm acts on each (they are genuine). Returns what the tap saw each way."""
    _connect(service, arm)
    _drain(arm)
    _drain(service)
    n_ab, n_ba = len(tap.a_to_b), len(tap.b_to_a)
    assert service.send(P.LIFECYCLE_ID, _lifecycle(4, 1))
    assert service.send(P.LIFECYCLE_ID, _lifecycle(1, 2))
    assert service.send(P.TORQUE_ID, _torque(9, 20.0))
    assert arm.send(P.STATE_ID, _state(9))
    got = _drain(arm)
    assert [fid for fid, _ in got] == [P.LIFECYCLE_ID, P.LIFECYCLE_ID, P.TORQUE_ID]
    assert P.decode_torque(got[2][1]).tau[0] == pytest.approx(20.0)
    assert [fid for fid, _ in _drain(service)] == [P.STATE_ID]
    deadline = time.monotonic() + 1.0
    while (len(tap.a_to_b) < n_ab + 3 or len(tap.b_to_a) < n_ba + 1) and (
        time.monotonic() < deadline
    ):
        time.sleep(0.01)
    return list(tap.a_to_b), list(tap.b_to_a)


@pytest.mark.parametrize("restarts", ["arm", "service", "both"])
def test_a_recorded_session_is_refused_after_a_restart(
    tap: Tap, udp_key: Path, restarts: str
) -> None:
    """Every datagram of session 1 (its handshake, RESET, ENABLE, a 20 Nm torque, a
    state) replayed into session 2, after the arm (receiver of the commands), the
    service (their sender) or both restarted: none is delivered, each command counted,
    and session 2 still carries fresh frames."""
    service, arm = _service(tap, udp_key), _arm(tap, udp_key)
    old_ab, old_ba = _record_session(tap, service, arm)
    if restarts in ("arm", "both"):
        arm.close()
        arm = _arm(tap, udp_key)
    if restarts in ("service", "both"):
        service.close()
        service = _service(tap, udp_key)
    _connect(service, arm)
    _drain(arm)
    _drain(service)
    before_arm, before_service = arm.counters.dropped_auth, service.counters.dropped_auth
    tap.replay_to_b(old_ab)  # the commands, to the arm
    tap.replay_to_a(old_ba)  # the states, to the service
    assert _drain(arm) == [] and _drain(service) == []
    # the 3 commands and the 1 state at least (old handshake datagrams count too)
    assert arm.counters.dropped_auth - before_arm >= 3
    assert service.counters.dropped_auth - before_service >= 1
    # and session 2 is intact: a fresh torque and state pass at once
    assert service.send(P.TORQUE_ID, _torque(3, 1.0))
    got = arm.recv(1.0)
    assert got is not None and got[0] == P.TORQUE_ID
    assert arm.send(P.STATE_ID, _state(3))
    got = service.recv(1.0)
    assert got is not None and got[0] == P.STATE_ID
    service.close()
    arm.close()


def test_a_replay_within_the_session_is_refused_once_and_the_session_survives(
    tap: Tap, udp_key: Path
) -> None:
    service, arm = _service(tap, udp_key), _arm(tap, udp_key)
    old_ab, _ = _record_session(tap, service, arm)
    before = arm.counters.dropped_auth
    tap.replay_to_b(old_ab[-3:])
    assert _drain(arm) == []
    assert arm.counters.dropped_auth - before == 3
    assert service.send(P.TORQUE_ID, _torque(4, 1.0))
    got = arm.recv(1.0)
    assert got is not None and got[0] == P.TORQUE_ID
    service.close()
    arm.close()


def test_a_fuzz_of_100k_datagrams_accepts_none_and_raises_nothing(udp_key: Path) -> None:
    """Random, truncated, bit-flipped, re-addressed, forged and replayed datagrams fed to
    a session's parser in-process (genuine ones taken off the receiver's socket): none
    is accepted, none raises, each is counted; the genuine ones then pass, once."""
    pa, pb = free_port(), free_port()
    a = UdpTransport(("127.0.0.1", pa), ("127.0.0.1", pb), udp_key)
    b = UdpTransport(("127.0.0.1", pb), ("127.0.0.1", pa), udp_key)
    connect([a, b])
    frames = [(P.STATE_ID, _state(1)), (P.TORQUE_ID, _torque(1, 20.0))]
    frames += [(P.LIFECYCLE_ID, _lifecycle(1, 1)), (P.HEARTBEAT_ID, P.encode_small(0x200, 1, 0, 1))]
    genuine = []
    for fid, payload in frames:
        assert a.send(fid, payload)
        genuine.append(b._sock.recvfrom(2048)[0])  # off the wire, before b parses it
    rng = np.random.default_rng(15)
    peer = ("127.0.0.1", pa)
    accepted = raised = 0
    n = 100_000
    before = b.counters.dropped_auth
    for i in range(n):
        g = genuine[i % len(genuine)]
        kind = i % 6
        addr = peer
        if kind == 0:  # random bytes of any length
            d = rng.bytes(int(rng.integers(0, 120)))
        elif kind == 1:  # truncated or extended
            cut = int(rng.integers(0, len(g) + 8))
            d = g[:cut] if cut < len(g) else g + rng.bytes(cut - len(g))
            if d == g:
                d = g[:-1]
        elif kind == 2:  # bits flipped anywhere (header, payload, MAC)
            arr = bytearray(g)
            for _ in range(int(rng.integers(1, 4))):
                arr[int(rng.integers(len(arr)))] ^= 1 << int(rng.integers(8))
            if arr == g:  # two flips of one bit: the genuine datagram again
                arr[-1] ^= 1
            d = bytes(arr)
        elif kind == 3:  # genuine, from another address
            d, addr = g, ("127.0.0.1", int(rng.integers(1, 65536)) if i % 2 else pb)
            if addr == peer:
                addr = ("127.0.0.2", pa)
        elif kind == 4:  # well-formed header, fresh counter, random MAC (a forgery)
            d = g[:5] + int(rng.integers(2**62)).to_bytes(8, "little") + g[13:-16] + rng.bytes(16)
        else:  # a forged hello: random nonces and bound flag, random MAC
            d = g[:3] + (0xFFFF).to_bytes(2, "little") + bytes(8) + rng.bytes(33 + 16)
        try:
            if b._authentic(d, addr) is not None:
                accepted += 1
        except Exception:  # noqa: BLE001 - counted and asserted on
            raised += 1
    assert accepted == 0 and raised == 0
    assert b.counters.dropped_auth - before == n
    assert all(b._authentic(g, peer) is not None for g in genuine)  # the parser does accept
    assert all(b._authentic(g, peer) is None for g in genuine)  # once
    a.close()
    b.close()


def test_a_first_send_completes_the_handshake_its_peer_began(udp_key: Path) -> None:
    """The arm of ``bench bridge`` opens, sleeps while the service answers its hello,
    then sends: the send finishes the handshake (a round trip) and the frame goes."""
    pa, pb = free_port(), free_port()
    service = UdpTransport(("127.0.0.1", pb), ("127.0.0.1", pa), udp_key)
    arm = UdpTransport(("127.0.0.1", pa), ("127.0.0.1", pb), udp_key)  # its hello: to service
    assert service.recv(0.2) is None  # the service challenges it meanwhile
    result: list[bool] = []
    sender = threading.Thread(target=lambda: result.append(arm.send(P.STATE_ID, _state(1))))
    sender.start()
    got = service.recv(2.0)  # (the service's half of the round trip)
    sender.join()
    assert result == [True]
    assert got is not None and got[0] == P.STATE_ID
    service.close()
    arm.close()
