"""Transports: one base class with the policy, backends with the device (python-can style).

``Transport.recv`` and ``Transport.send`` own timeouts, decoding checks and counters;
each backend implements only ``_recv_raw`` / ``_send_raw``. Backends are registered by
name in ``BACKENDS`` and imported only when opened, so a missing driver (python-can,
a kernel without CAN) never breaks ``import bridge``.
"""

from __future__ import annotations

import importlib
import reprlib
import select
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from meshimp.bridge.protocol import FRAMES_BY_ID, ProtocolError

BACKENDS = {
    "inproc": ("meshimp.bridge.inproc", "InprocTransport"),
    "udp": ("meshimp.bridge.udp", "UdpTransport"),
    "socketcan": ("meshimp.bridge.socketcan", "SocketCanTransport"),
    "python-can": ("meshimp.bridge.pythoncan", "PythonCanTransport"),
}


def _existing_file(value: object, info: ValidationInfo) -> Path:
    if not isinstance(value, str | Path) or not str(value):
        raise PydanticCustomError(
            "path_type", "{value}; expected a path", {"value": reprlib.repr(value)}
        )
    path = Path(value).expanduser()
    if not path.is_absolute():
        path = Path((info.context or {}).get("base", ".")) / path
    try:  # (a symlink loop raises RuntimeError)
        path = path.resolve()
    except (OSError, RuntimeError) as exc:
        raise PydanticCustomError(
            "path_unresolvable",
            "cannot resolve {path}: {why}",
            {"path": str(path), "why": str(exc)},
        ) from None
    if not path.exists():
        raise PydanticCustomError("file_not_found", "file not found: {path}", {"path": str(path)})
    if not path.is_file():
        raise PydanticCustomError("not_a_file", "not a regular file: {path}", {"path": str(path)})
    return path


# A file a config names: relative paths are taken from the validation context's "base"
# (the config file's folder, ``meshimp.schema.load``), else from the working directory.
ExistingFile = Annotated[Path, BeforeValidator(_existing_file)]


Port = Annotated[int, Field(ge=0, le=65535, strict=True)]


class BusConfig(BaseModel):
    """The link to the arm (the ``bus`` section of the service config).

    transport: a name in ``BACKENDS``. udp: ``local`` and ``peer`` [host, port] and a
    ``key_file`` (chmod 600; the service config requires it). socketcan: ``channel``
    and the CAN FD bit rates (the service config checks the bus load at them).
    python-can: ``interface`` (pcan, kvaser, slcan, virtual, ...), ``channel`` and
    free-form ``options`` for the interface.

    Raises:
        pydantic.ValidationError: a value out of range or of the wrong type.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)

    transport: str = Field(default="udp", json_schema_extra={"enum": list(BACKENDS)})
    local: tuple[str, Port] = Field(default=("127.0.0.1", 47001), strict=False, description="udp")
    peer: tuple[str, Port] = Field(default=("127.0.0.1", 47002), strict=False, description="udp")
    key_file: ExistingFile | None = Field(
        default=None, description="udp: the shared key (chmod 600)"
    )
    channel: str = Field(default="can0", description="socketcan, python-can: the CAN interface")
    # ISO 11898-1: arbitration at 10 kbit/s to 1 Mbit/s; CAN FD transceivers carry the
    # data phase at up to 8 Mbit/s (ISO 11898-2:2016 specifies 2 and 5, SIC parts 8)
    bitrate_nominal: float = Field(
        default=1e6, ge=10e3, le=1e6, description="bit/s, arbitration phase"
    )
    bitrate_data: float = Field(default=5e6, ge=10e3, le=8e6, description="bit/s, data phase")
    interface: str | None = Field(default=None, description="python-can: the interface name")
    options: dict[str, Any] = Field(
        default_factory=dict, description="python-can: further arguments of the interface"
    )

    @field_validator("transport")
    @classmethod
    def _registered(cls, name: str) -> str:
        if name not in BACKENDS:
            raise PydanticCustomError(
                "transport",
                "{name}; allowed: {allowed}",
                {"name": reprlib.repr(name), "allowed": str(list(BACKENDS))},
            )
        return name

    @field_validator("local", "peer", mode="before")
    @classmethod
    def _address(cls, value: object) -> object:
        if not (isinstance(value, list | tuple) and len(value) == 2 and isinstance(value[0], str)):
            raise PydanticCustomError(
                "address",
                "{value} must be [host, port] with 0 <= port <= 65535",
                {"value": reprlib.repr(value)},
            )
        return value  # the port: ``Port``


class TransportError(OSError):
    """The transport cannot be opened or used (bad address, no such interface, key)."""


@dataclass
class Counters:
    received: int = 0
    sent: int = 0
    dropped_malformed: int = 0  # wrong length, unknown id (the codec checks the rest)
    dropped_auth: int = 0  # UDP: bad MAC, foreign source, replay
    send_errors: int = 0


class Transport(ABC):
    """A bidirectional frame link: (frame id, payload bytes)."""

    def __init__(self) -> None:
        self.counters = Counters()

    def recv(self, timeout: float) -> tuple[int, bytes] | None:
        """The next frame of a known id and length, or None after ``timeout`` seconds.

        Frames with an unknown id or a wrong length are dropped and counted; the codec
        checks the CRC and values (``bridge.protocol``).
        """
        frame = self._recv_raw(timeout)
        while frame is not None:
            fid, data = frame
            spec = FRAMES_BY_ID.get(fid)
            if spec is not None and len(data) == spec.length:
                self.counters.received += 1
                return fid, data
            self.counters.dropped_malformed += 1
            frame = self._recv_raw(0.0)
        return None

    def send(self, frame_id: int, payload: bytes) -> bool:
        """Send one frame; False (and counted) if the link refused it."""
        spec = FRAMES_BY_ID.get(frame_id)
        if spec is None or len(payload) != spec.length:
            raise ProtocolError(f"refusing to send frame 0x{frame_id:03x} of {len(payload)} bytes")
        try:
            self._send_raw(frame_id, payload)
        except OSError:
            self.counters.send_errors += 1
            return False
        self.counters.sent += 1
        return True

    def close(self) -> None:  # noqa: B027 - backends without resources need not override
        """Release the link (idempotent)."""

    @abstractmethod
    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None: ...

    @abstractmethod
    def _send_raw(self, frame_id: int, payload: bytes) -> None: ...


def wait_readable(poller: select.poll, deadline: float, busy_poll: bool) -> bool:
    """True as soon as the socket registered with ``poller`` is readable (at once if it
    is), False once ``deadline`` (monotonic) has passed. A receive loop asks this before
    every read, so that no read fails: a failing non-blocking read raises an exception,
    which costs a busy-poll turn more than asking the poller (docs/benchmarks-log.md,
    2026-12-15, "Bridge: second series"). Busy-polling spins (on an
    isolated core, rather than pay a wake-up); otherwise ``poll`` sleeps."""
    while not poller.poll(0):
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        if not busy_poll:
            return bool(poller.poll(left * 1e3))  # ms, rounded up by poll
    return True


def open_transport(name: str, **options: Any) -> Transport:
    """Open the backend registered as ``name`` with its options.

    Raises:
        TransportError: unknown backend, missing driver, or the backend's own refusal.
    """
    if name not in BACKENDS:
        raise TransportError(f"unknown transport {name!r}; available: {sorted(BACKENDS)}")
    module, cls = BACKENDS[name]
    try:
        backend = getattr(importlib.import_module(module), cls)
    except ImportError as exc:
        raise TransportError(f"transport {name!r} is not available here: {exc}") from exc
    transport: Transport = backend(**options)
    return transport


def open_link(bus: BusConfig, side: str, busy_poll: bool = False) -> Transport:
    """The configured transport as seen from ``side``: "controller" (the service) or
    "arm" (the emulator, which swaps the UDP addresses and reads the other frames);
    ``busy_poll``: spin while waiting (``realtime.busy_poll``)."""
    if side not in ("controller", "arm"):
        raise ValueError(f"side must be 'controller' or 'arm', not {side!r}")
    if bus.transport == "udp":
        local, peer = (bus.local, bus.peer) if side == "controller" else (bus.peer, bus.local)
        return open_transport(
            "udp", local=local, peer=peer, key_file=bus.key_file, busy_poll=busy_poll
        )
    if bus.transport == "socketcan":
        sender = "ARM" if side == "controller" else "CONTROLLER"
        return open_transport(
            "socketcan", channel=bus.channel, receive_from=sender, busy_poll=busy_poll
        )
    if bus.transport == "python-can":
        return open_transport(
            "python-can",
            interface=bus.interface,
            channel=bus.channel,
            receive_from="ARM" if side == "controller" else "CONTROLLER",
            bitrate=int(bus.bitrate_nominal),
            data_bitrate=int(bus.bitrate_data),
            options=bus.options,
            busy_poll=busy_poll,
        )
    if bus.transport == "inproc":
        raise TransportError(
            f"bus.transport {bus.transport!r} joins two ends inside one process (tests: "
            "InprocTransport.pair()); a service and an emulator need udp or socketcan"
        )
    raise TransportError(f"bus.transport {bus.transport!r}: no link to the arm through it yet")
