"""python-can transport: the protocol's CAN FD frames through any python-can interface.

For integrators without SocketCAN: PCAN, Kvaser, Vector, IXXAT, slcan-style adapters,
python-can's ``socketcan`` itself, and its ``virtual`` and ``udp_multicast`` buses for
tests. The raw ``AF_CAN`` backend (``bridge/socketcan.py``) stays the one to use on
Linux: per frame python-can builds a ``can.Message`` and goes through its bus
abstraction (``meshimp bench socketcan`` times the two on vcan).

The same frames as the socketcan backend: 11-bit ids, CAN FD with bit-rate switch, the
protocol's lengths. The same filter by sender (``receive_from``): the frames the other
side sends are the only ones returned; others are skipped here, in Python, as the
kernel's filter skips them there (python-can's own software filter is not used: it ends
a zero-timeout read at the first frame it filters out, which would cut the service's
drain to the newest state short). Without ``receive_from`` (a bus monitor) extended,
remote and unknown frames are read and the base class drops and counts them.

Errors in the loop are counted, never raised: a send the bus refuses (``CanError``) is a
failed send (``send_errors``, ``send`` returns False); the error frames an adapter
reports are ``bus_errors``; a read that raises (an undecodable ``udp_multicast``
datagram, a driver's error, a bus shut down) is a failed read, which the base class
counts (``recv_errors``) and handles as it does for every backend (``Transport``).
"""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import can

from meshimp.bridge.protocol import FRAMES
from meshimp.bridge.transport import (
    PYTHON_CAN_SET_BY,
    Counters,
    Transport,
    TransportError,
    require_can_fd,
)

VALID_INTERFACES = sorted(can.VALID_INTERFACES)


@dataclass
class PythonCanCounters(Counters):
    bus_errors: int = 0  # error frames the adapter reported


class PythonCanTransport(Transport):
    """Args: interface (a python-can interface name: ``pcan``, ``kvaser``, ``socketcan``,
    ``virtual``, ...), channel (the interface's own: ``PCAN_USBBUS1``, ``0``, ``can0``;
    None: the interface's default), receive_from: the frames' sender to read ("ARM" on
    the controller side, "CONTROLLER" on the arm side; None reads all, as a bus
    monitor), fd: CAN FD (the protocol needs it; False is refused), bitrate and
    data_bitrate (bit/s, arbitration and data phase; None: as the interface is set up,
    e.g. by ``ip link`` for socketcan), options: the interface's other keyword arguments
    (PCAN's ``f_clock_mhz`` and ``nom_brp``..., Kvaser's ``exclusive``, udp_multicast's
    ``port``), busy_poll: spin with zero-timeout reads while waiting.

    python-can's configuration files and ``CAN_*`` environment variables are ignored:
    the service's config is the only source of the bus's settings.

    Raises:
        TransportError: not a python-can interface, its driver or adapter unavailable or
            refusing the settings (naming the interface and the valid ones), classic CAN
            only, or options that set what the arguments above set.
    """

    def __init__(
        self,
        interface: str | None,
        channel: str | int | None = None,
        receive_from: str | None = None,
        fd: bool = True,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
        options: Mapping[str, Any] | None = None,
        busy_poll: bool = False,
    ):
        super().__init__()
        self.counters: PythonCanCounters = PythonCanCounters()
        self.busy_poll = busy_poll
        self.interface, self.channel = interface, channel
        where = f"python-can interface {interface!r} on channel {channel!r}"
        if interface not in can.VALID_INTERFACES:
            what = "no" if interface is None else f"{interface!r} is not a"
            raise TransportError(
                f"{what} python-can interface (bus.interface); valid: {', '.join(VALID_INTERFACES)}"
            )
        if not fd:
            raise TransportError(
                f"{where}: the protocol needs CAN FD (20- and 64-byte frames); fd must be true"
            )
        kwargs = dict(options or {})
        for key, instead in PYTHON_CAN_SET_BY.items():
            if key in kwargs:
                raise TransportError(f"{where}: options: {key!r} is set by {instead}, not here")
        if receive_from is None:
            self._wanted: frozenset[int] | None = None
        else:
            self._wanted = frozenset(f.frame_id for f in FRAMES if f.sender == receive_from)
            if not self._wanted:
                raise TransportError(f"python-can: no frames are sent by {receive_from!r}")
        if bitrate is not None:
            kwargs["bitrate"] = int(bitrate)
        if data_bitrate is not None:
            kwargs["data_bitrate"] = int(data_bitrate)
        if interface == "virtual":  # a test bus: it carries what it is given, FD included
            kwargs.setdefault("protocol", can.CanProtocol.CAN_FD)
        with _held_logs() as said:
            try:
                self._bus = can.Bus(
                    channel=channel, interface=interface, fd=True, ignore_config=True, **kwargs
                )
            except Exception as exc:  # drivers raise anything (Kvaser without canlib: NameError)
                logged = "; ".join(r.getMessage() for r in said)
                raise TransportError(
                    f"{where} cannot be opened: {type(exc).__name__}: {' '.join(str(exc).split())}"
                    + (f" (python-can: {logged})" if logged else "")
                    + f" (valid interfaces: {', '.join(VALID_INTERFACES)}; the driver and "
                    "adapter must be installed, see python-can's docs for the interface)"
                ) from exc
        if interface == "socketcan":  # (after the open: a missing one is python-can's refusal)
            try:
                require_can_fd(str(channel))  # (a name: python-can's socketcan bound it)
            except TransportError as exc:
                self._bus.shutdown()
                raise TransportError(f"{where}: {exc}") from None
        if self._bus.protocol is can.CanProtocol.CAN_20:
            self._bus.shutdown()
            raise TransportError(
                f"{where}: opened {interface} {channel!r} as classic CAN; the protocol needs "
                "CAN FD (an FD adapter, and fd enabled in its settings)"
            )
        self._open = True

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        msg = can.Message(
            arbitration_id=frame_id,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=payload,
        )
        try:
            self._bus.send(msg, timeout=0.0)  # never wait in the loop: a full queue fails
        except can.CanError as exc:
            raise OSError(errno.EIO, f"{self.interface}: {exc}") from exc

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                msg = self._bus.recv(0.0 if self.busy_poll or left <= 0 else left)
            except can.CanError as exc:  # a failed read: the base class's policy
                raise OSError(errno.EIO, f"{self.interface}: {exc}") from exc
            if msg is None:
                if self.busy_poll and time.monotonic() < deadline:
                    continue
                return None
            if msg.is_error_frame:
                self.counters.bus_errors += 1
            else:
                standard = not (msg.is_extended_id or msg.is_remote_frame)
                if self._wanted is None:
                    return (msg.arbitration_id, bytes(msg.data)) if standard else (-1, b"")
                if standard and msg.arbitration_id in self._wanted:
                    return msg.arbitration_id, bytes(msg.data)
                # another sender's frame, or not a standard data frame: skipped, as the
                # socketcan backend's kernel filter skips it
            if self._skipped_late(deadline):  # a flood of them ends the wait as silence
                return None

    def close(self) -> None:
        if self._open:
            self._open = False
            self._bus.shutdown()


@contextmanager
def _held_logs() -> Iterator[list[logging.LogRecord]]:
    """python-can's log records while a bus opens: a failed open's error line takes them
    in (a driver's "canlib is unavailable" would be a line of its own before it); after
    the block they go on as logged."""
    records: list[logging.LogRecord] = []
    held = logging.Handler()
    held.emit = records.append  # type: ignore[method-assign, assignment]
    logger = logging.getLogger("can")
    propagate, logger.propagate = logger.propagate, False
    logger.addHandler(held)
    try:
        yield records
    finally:
        logger.removeHandler(held)
        logger.propagate = propagate
    for record in records:  # (not reached when the open failed: the error has them)
        logging.getLogger(record.name).handle(record)
