"""UDP transport: one authenticated datagram per frame, unicast to one configured peer.

Datagram: b"MI" | version (1) | frame id (u16) | counter (u64) | payload | MAC (16).
The MAC is keyed BLAKE2b over everything before it, with a shared key read from a file
that only its owner may read. Only datagrams from the configured peer address are
considered; a bad MAC, a foreign source, a counter outside the 64-wide replay window or
already seen are dropped and counted (``counters.dropped_auth``), never acted on.

A replay window alone forgets everything when its process restarts, so frames are bound
to a session: each side draws a random 16-byte nonce when it opens and the two agree on
the pair with a challenge-response handshake (``HELLO_ID`` datagrams, docs/protocol.md
"Transports"). A frame's MAC is keyed with the sender's nonce as BLAKE2b salt and the
receiver's as personalization, so a datagram of an earlier session, of either side's
earlier process, fails the MAC. Until the session is agreed, frames are not sent
(``send`` returns False) and none are accepted.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import select
import socket
import stat
import struct
import time
from collections import deque
from pathlib import Path

from meshimp.bridge.transport import LATE_FRAMES, Readable, Transport, TransportError
from meshimp.geometry.errors import shown
from meshimp.geometry.io import create

MAGIC = b"MI"
VERSION = 2  # 2: frames bound to a session (1 had no handshake)
_HEAD = struct.Struct("<2sBHQ")
MAC_BYTES = 16
WINDOW = 64
MIN_KEY_BYTES = 16
MAX_KEY_BYTES = 64  # BLAKE2b's limit
# Handshake datagrams: the sender's nonce, the receiver's nonce it echoes (zeros: none
# known) and whether the sender has bound its session to that pair (0 or 1). Not a CAN
# id (those are 11 bits), so never a frame of the protocol.
HELLO_ID = 0xFFFF
NONCE_BYTES = 16
_HELLO = struct.Struct("<16s16sB")
_NO_NONCE = bytes(NONCE_BYTES)
_HELLO_PERSON = b"meshimp-hello-v2"  # BLAKE2b personalization: apart from every frame MAC
HELLO_INTERVAL = 0.02  # s between repeated hellos while the session is not agreed
OVERHEAD = _HEAD.size + MAC_BYTES  # bytes a datagram adds to its frame
# the kernel's software time stamps of datagrams sent and received (Documentation/
# networking/timestamping.rst; Python names none of these)
SO_TIMESTAMPNS = 35
SO_TIMESTAMPING = 37  # also the ancillary data's type, SCM_TIMESTAMPING
_STAMP_FLAGS = (
    (1 << 1)  # SOF_TIMESTAMPING_TX_SOFTWARE: when the datagram leaves for the device
    | (1 << 3)  # SOF_TIMESTAMPING_RX_SOFTWARE: when it enters the stack
    | (1 << 4)  # SOF_TIMESTAMPING_SOFTWARE: report software stamps
    | (1 << 11)  # SOF_TIMESTAMPING_OPT_TSONLY: the send stamp without a copy of the datagram
)
_TIMESPEC = struct.Struct("@qq")
# SCM_TIMESTAMPNS, then SCM_TIMESTAMPING (software, legacy, hardware)
STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(3 * _TIMESPEC.size)


def enable_timestamps(sock: socket.socket) -> None:
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPING, _STAMP_FLAGS)
    # The kernel stamps arrivals only once its first time-stamping socket has switched
    # stamping on, which it does a little later (deferred work): until then datagrams
    # came without a stamp (on almost every fresh socket pair: docs/benchmarks-log.md,
    # 2026-12-14). With SO_TIMESTAMPNS too, such a datagram is stamped when it is read
    # instead, a little late, never missing.
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)


def kernel_stamp(ancdata: list[tuple[int, int, bytes]]) -> int:
    """The kernel's time stamp (CLOCK_REALTIME, ns) in ``recvmsg``'s ancillary data on a
    socket with ``enable_timestamps``."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPING:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return int(sec * 1_000_000_000 + nsec)
    raise TransportError("datagram without a kernel time stamp (SO_TIMESTAMPING not enabled?)")


def sent_stamp(sock: socket.socket, timeout: float = 1.0) -> int:
    """The kernel's send time of the last datagram sent on ``sock`` (from its error
    queue, where the kernel reports it; on loopback before ``sendto`` returns)."""
    for _ in range(2):
        try:
            return kernel_stamp(sock.recvmsg(1, STAMP_SPACE, socket.MSG_ERRQUEUE)[1])
        except BlockingIOError:
            select.select([sock], [], [], timeout)  # an error-queue entry reads as readable
    raise TransportError(f"no send time stamp within {timeout:g} s")


def read_key(path: str | Path) -> bytes:
    """The shared key; refused unless only the owner can read the file.

    Raises:
        TransportError: missing, too short, or readable by group or others.
    """
    p = Path(path)
    name = shown(p)
    try:
        st = p.stat()
        key = p.read_bytes().strip()
    except OSError as exc:
        raise TransportError(f"UDP key file {name}: {exc.strerror}") from exc
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TransportError(
            f"UDP key file {name} has mode {stat.S_IMODE(st.st_mode):o}; "
            f"it must be readable by its owner only (chmod 600 {name})"
        )
    if len(key) < MIN_KEY_BYTES:
        raise TransportError(
            f"UDP key file {name}: key has {len(key)} bytes, need >= {MIN_KEY_BYTES}"
        )
    if len(key) > MAX_KEY_BYTES:
        raise TransportError(
            f"UDP key file {name}: key has {len(key)} bytes, BLAKE2b takes at most "
            f"{MAX_KEY_BYTES} (write_key makes 64)"
        )
    return key


class ReplayWindow:
    """Accept each counter once, and none older than the last ``WINDOW``."""

    def __init__(self) -> None:
        self.highest = -1
        self.seen = 0  # bit i: highest - i was accepted

    def accept(self, counter: int) -> bool:
        if counter > self.highest:
            shift = counter - self.highest
            self.seen = ((self.seen << shift) | 1) & ((1 << WINDOW) - 1) if shift < WINDOW else 1
            self.highest = counter
            return True
        age = self.highest - counter
        if age >= WINDOW or self.seen >> age & 1:
            return False
        self.seen |= 1 << age
        return True


class UdpTransport(Transport):
    """Args: local (host, port) to bind, peer (host, port), key_file path,
    busy_poll: spin on the socket while waiting (lower wake-up latency, one core busy),
    timestamps: keep the kernel's time stamps (CLOCK_REALTIME, ns) of the last frame
    sent (``tx_time_ns``) and returned by ``recv`` (``rx_time_ns``): a peer measures the
    other end's latency without its own wake-up and checks in it. A send whose stamp the
    kernel does not report counts as failed (``send`` returns False), so that no
    measurement uses the previous frame's.

    The session handshake runs inside ``send`` and ``recv`` (``session`` says whether it
    is agreed); ``connect`` waits for it."""

    def __init__(
        self,
        local: tuple[str, int],
        peer: tuple[str, int],
        key_file: str | Path,
        busy_poll: bool = False,
        timestamps: bool = False,
    ):
        super().__init__()
        self.busy_poll = busy_poll  # spin instead of sleeping in select (an isolated core)
        self._key = read_key(key_file)
        try:
            self.peer = (socket.gethostbyname(peer[0]), int(peer[1]))
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.bind((local[0], int(local[1])))
        except OSError as exc:
            raise TransportError(f"UDP {local} -> {peer}: {exc.strerror or exc}") from exc
        self._sock.setblocking(False)
        self._readable = Readable(self._sock)
        self._stamps = timestamps
        if timestamps:
            enable_timestamps(self._sock)
        self.tx_time_ns = self.rx_time_ns = 0
        self.local = self._sock.getsockname()
        self._counter = 0
        self._window = ReplayWindow()
        self._hello_mac = hashlib.blake2b(
            key=self._key, digest_size=MAC_BYTES, person=_HELLO_PERSON
        )
        # The session: our nonce and the peer's once agreed. ``_pending`` is a nonce not
        # yet bound to any peer nonce, the only one a challenge carries: a hello echoing
        # it proves the peer saw it in this process's lifetime, and once bound it is never
        # offered again, so no recorded hello can rebind a session to an old peer.
        self._mine: bytes | None = None
        self._theirs: bytes | None = None
        self._pending = os.urandom(NONCE_BYTES)
        self._confirmed = False  # the peer has shown it holds the same session
        self._tx_mac = self._rx_mac = self._hello_mac
        self._inbox: deque[tuple[tuple[int, bytes], int]] = deque()  # read while sending
        self._next_hello = 0.0
        # genuine hellos of no use (late copies from the handshake, a recorded one
        # replayed): not in dropped_auth, which counts datagrams no peer of ours made
        self.stale_hellos = 0
        self._hello_due()

    @property
    def session(self) -> bool:
        """True once both sides hold the same session (frames pass both ways)."""
        return self._confirmed

    def connect(self, timeout: float) -> bool:
        """Run the handshake until the session is agreed or ``timeout`` s pass. Frames
        that arrive meanwhile are kept for ``recv``."""
        deadline = time.monotonic() + timeout
        while not self._confirmed:
            if time.monotonic() >= deadline:
                return False
            frame = self._read(min(deadline, time.monotonic() + HELLO_INTERVAL))
            if frame is not None:
                self._inbox.append((frame, self.rx_time_ns))
        return True

    def _send_hello(self, nonce: bytes, echo: bytes, bound: int) -> None:
        body = _HEAD.pack(MAGIC, VERSION, HELLO_ID, 0) + _HELLO.pack(nonce, echo, bound)
        mac = self._hello_mac.copy()
        mac.update(body)
        try:
            self._sock.sendto(body + mac.digest(), self.peer)
            if self._stamps:  # keep its send stamp from being taken for the next frame's
                sent_stamp(self._sock)
        except OSError:
            pass  # the peer is not there yet (refused) or the stamp is late: hello again

    def _hello_due(self) -> None:
        """While the session is not agreed: our hello, at most every HELLO_INTERVAL."""
        now = time.monotonic()
        if now < self._next_hello:
            return
        self._next_hello = now + HELLO_INTERVAL
        if self._theirs is None:
            self._send_hello(self._pending, _NO_NONCE, 0)
        else:
            assert self._mine is not None
            self._send_hello(self._mine, self._theirs, 1)

    def _bind(self, theirs: bytes) -> None:
        self._mine, self._theirs = self._pending, theirs
        self._pending = os.urandom(NONCE_BYTES)
        self._window = ReplayWindow()
        self._tx_mac = hashlib.blake2b(
            key=self._key, digest_size=MAC_BYTES, salt=self._mine, person=theirs
        )
        self._rx_mac = hashlib.blake2b(
            key=self._key, digest_size=MAC_BYTES, salt=theirs, person=self._mine
        )

    def _on_hello(self, nonce: bytes, echo: bytes, bound: int) -> None:
        if echo == self._pending:  # the peer answers our challenge: a new session
            self._bind(nonce)
            self._confirmed = bool(bound)
            assert self._mine is not None
            self._send_hello(self._mine, nonce, 1)
        elif self._mine is not None and echo == self._mine:
            if nonce != self._theirs:  # our session nonce with another: a recorded hello,
                self.stale_hellos += 1  # or a late answer to a hello of the handshake
            elif bound:
                self._confirmed = True
            else:
                self._send_hello(self._mine, nonce, 1)
        elif echo == _NO_NONCE:  # a peer that knows none of ours (it started): challenge
            self._send_hello(self._pending, nonce, 0)
        else:  # the answer to a challenge of another lifetime of ours
            self.stale_hellos += 1

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        if not self._confirmed:  # no frame until both hold the session: one sent before
            self._hello_due()  # the peer has it would be dropped there as a forgery
            now = time.monotonic()
            while not self._confirmed and (frame := self._read(now, True)) is not None:
                self._inbox.append((frame, self.rx_time_ns))
            if self._theirs is not None:  # bound: the peer's confirmation is a round trip
                while not self._confirmed and (frame := self._read(now + HELLO_INTERVAL, True)):
                    self._inbox.append((frame, self.rx_time_ns))
            if not self._confirmed:
                raise TransportError("UDP: no session with the peer yet")
        self._counter += 1
        body = _HEAD.pack(MAGIC, VERSION, frame_id, self._counter) + payload
        mac = self._tx_mac.copy()
        mac.update(body)
        self._sock.sendto(body + mac.digest(), self.peer)
        if self._stamps:  # no stale stamp if this one cannot be read (a failed send then)
            self.tx_time_ns = 0
            self.tx_time_ns = sent_stamp(self._sock)

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        if self._inbox:
            frame, self.rx_time_ns = self._inbox.popleft()
            return frame
        return self._read(time.monotonic() + timeout)

    def _read(self, deadline: float, handshake: bool = False) -> tuple[int, bytes] | None:
        """The next authentic frame off the socket by ``deadline`` (monotonic); hellos
        are handled on the way. ``handshake``: None as soon as the session is confirmed.
        Past the deadline at most ``LATE_FRAMES`` datagrams are dropped before the read
        ends as a silent one: a flood keeps the socket readable."""
        late = 0  # datagrams dropped past the deadline
        while True:
            if handshake and self._confirmed:
                return None
            if self._confirmed:
                until = deadline
            else:  # wake up to repeat the hello
                self._hello_due()
                until = min(deadline, self._next_hello)
            if not self._readable(until, self.busy_poll):
                if until >= deadline:
                    return None
                continue
            try:
                if self._stamps:
                    data, ancdata, _, addr = self._sock.recvmsg(2048, STAMP_SPACE)
                else:
                    data, addr = self._sock.recvfrom(2048)
            except BlockingIOError:  # readable, yet nothing to read (a dropped datagram)
                continue
            except ConnectionRefusedError:  # ICMP of an earlier send: the peer was not up
                continue
            frame = self._authentic(data, addr)
            if frame is not None:
                if self._stamps:
                    self.rx_time_ns = kernel_stamp(ancdata)
                return frame
            if time.monotonic() >= deadline:
                late += 1
                if late > LATE_FRAMES:
                    return None

    def _authentic(self, data: bytes, addr: tuple[str, int]) -> tuple[int, bytes] | None:
        """The frame in ``data`` if it is genuine and new; None (counted unless it is a
        hello) otherwise. Never raises, whatever ``data`` is."""
        if addr[:2] != self.peer or len(data) < OVERHEAD:
            self.counters.dropped_auth += 1
            return None
        body, tag = data[:-MAC_BYTES], data[-MAC_BYTES:]
        magic, version, frame_id, counter = _HEAD.unpack_from(body)
        if magic != MAGIC or version != VERSION:
            self.counters.dropped_auth += 1
            return None
        if frame_id == HELLO_ID:
            mac = self._hello_mac.copy()
            mac.update(body)
            if len(body) != _HEAD.size + _HELLO.size or not hmac.compare_digest(tag, mac.digest()):
                self.counters.dropped_auth += 1
                return None
            nonce, echo, bound = _HELLO.unpack_from(body, _HEAD.size)
            if bound > 1 or nonce == _NO_NONCE:
                self.counters.dropped_auth += 1
                return None
            self._on_hello(nonce, echo, bound)
            return None
        if self._theirs is None:  # no session: nothing can be checked
            self.counters.dropped_auth += 1
            return None
        mac = self._rx_mac.copy()
        mac.update(body)
        if not hmac.compare_digest(tag, mac.digest()) or not self._window.accept(counter):
            self.counters.dropped_auth += 1
            return None
        self._confirmed = True  # only the peer of this session could have made it
        return frame_id, body[_HEAD.size :]

    def close(self) -> None:
        self._sock.close()


def connect(links: list[UdpTransport], timeout: float = 5.0) -> None:
    """Run the handshake of links in this one thread (tests, benchmarks) until every one
    holds its session.

    Raises:
        TransportError: not agreed within ``timeout`` s.
    """
    deadline = time.monotonic() + timeout
    while not all(link.session for link in links):
        if time.monotonic() > deadline:
            raise TransportError(f"UDP: no session agreed within {timeout:g} s")
        for link in links:
            link.connect(HELLO_INTERVAL / 4)


def write_key(path: str | Path) -> None:
    """Create a random key file readable by its owner only (for set-up and tests)."""
    with create(path, "xb", 0o600) as fh:
        fh.write(os.urandom(32).hex().encode())
