"""SocketCAN transport: CAN FD frames on a Linux CAN interface (``can0``, ``vcan0``).

Raw ``AF_CAN`` sockets from the standard library, not python-can: per frame python-can
builds a ``can.Message`` object and goes through its bus abstraction, which costs several
times what the raw socket does (``meshimp bench socketcan`` on vcan: docs/benchmarks.md,
"SocketCAN"); a raw socket packs one preallocated ``struct canfd_frame``. python-can
stays what an integrator uses to poke at the bus (``python -m can.viewer``), alongside
can-utils.

Every frame goes out as CAN FD with bit-rate switching (the layout the bus-load model
budgets). The kernel filters reception to the frames the other side sends
(``receive_from``), so a second controller on the bus or our own frames looped back by
the interface are never read. Frames of other lengths, remote and error frames and
extended ids are dropped and counted by the base class. A read that fails (ENETDOWN
once when the interface goes down, ENOBUFS, EBADF on a closed socket) raises here and is
the base class's failed read: counted, the wait ended as for a silent bus, the errno
named in ``failure`` (``Transport``).
"""

from __future__ import annotations

import errno
import socket
import struct
import time

from meshimp.bridge.protocol import FRAMES
from meshimp.bridge.transport import Readable, Transport, TransportError, require_can_fd

_CANFD = struct.Struct("=IBBBB64s")  # struct canfd_frame: id, len, flags, res0, res1, data
CANFD_BRS = 0x01
_HEAD = struct.Struct("=IB")
_EFF_RTR_ERR = 0xE0000000  # CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG
_SFF_MASK = 0x7FF
_EFF_RTR = 0xC0000000  # the filter mask: standard data frames only (error frames are
# filtered by CAN_RAW_ERR_FILTER, off by default; CAN_ERR_FLAG in a mask matches nothing)
_FILTER = struct.Struct("=II")  # struct can_filter: can_id, can_mask


class SocketCanTransport(Transport):
    """Args: channel (interface name), receive_from: the frames' sender to read
    ("ARM" on the controller side, "CONTROLLER" on the arm side; None reads all, as a
    bus monitor), busy_poll: spin on the socket while waiting.

    Raises:
        TransportError: no SocketCAN in this kernel, no such interface, or an interface
            that is not configured for CAN FD (MTU 72).
    """

    def __init__(self, channel: str, receive_from: str | None = None, busy_poll: bool = False):
        super().__init__()
        self.busy_poll = busy_poll
        self.channel = channel
        if not hasattr(socket, "AF_CAN"):
            raise TransportError("socketcan: this Python/OS has no AF_CAN (Linux only)")
        try:
            socket.if_nametoindex(channel)
        except (OSError, ValueError):
            raise TransportError(
                f"socketcan: no interface {channel!r} (ip link add dev {channel} type vcan, "
                "for a real adapter see deploy/README.md)"
            ) from None
        require_can_fd(channel)
        try:
            self._sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError as exc:
            raise TransportError(f"socketcan: this kernel has no CAN_RAW ({exc.strerror})") from exc
        try:
            self._sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
            if receive_from is not None:
                ids = [f.frame_id for f in FRAMES if f.sender == receive_from]
                if not ids:
                    raise TransportError(f"socketcan: no frames are sent by {receive_from!r}")
                filters = b"".join(_FILTER.pack(i, _SFF_MASK | _EFF_RTR) for i in ids)
                self._sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, filters)
            self._sock.bind((channel,))
        except OSError as exc:
            self._sock.close()
            raise TransportError(f"socketcan {channel}: {exc.strerror or exc}") from exc
        self._sock.setblocking(False)
        self._readable = Readable(self._sock)
        self._tx = bytearray(_CANFD.size)
        self._rx = bytearray(_CANFD.size)

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        _CANFD.pack_into(self._tx, 0, frame_id, len(payload), CANFD_BRS, 0, 0, payload)
        try:
            self._sock.send(self._tx)
        except BlockingIOError as exc:  # tx queue full: the bus is off or nobody acks
            raise OSError(errno.ENOBUFS, "CAN tx queue full") from exc

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + timeout
        while self._readable(deadline, self.busy_poll):
            try:
                n = self._sock.recv_into(self._rx)
            except BlockingIOError:
                continue
            can_id, length = _HEAD.unpack_from(self._rx)
            if can_id & _EFF_RTR_ERR or length > n - 8:
                return (-1, b"")  # not one of ours: the base class drops and counts it
            return can_id, bytes(self._rx[8 : 8 + length])
        return None

    def close(self) -> None:
        self._sock.close()
