"""Transports: one base class with the policy, backends with the device (python-can style).

``Transport.recv`` and ``Transport.send`` own timeouts, decoding checks, counters and
what a failing link is; each backend implements only ``_recv_raw`` / ``_send_raw``, and
raises OSError when the device fails. Backends are registered by
name in ``BACKENDS`` and imported only when opened, so a missing driver (python-can,
a kernel without CAN) never breaks ``import bridge``.
"""

from __future__ import annotations

import errno
import importlib
import ipaddress
import math
import os
import re
import select
import socket
import stat
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, NoReturn

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from meshimp.bridge.protocol import FRAMES_BY_ID, ProtocolError
from meshimp.control.messages import show
from meshimp.geometry.errors import shown

# frames a read skips (malformed, another sender's, error frames) once its deadline has
# passed: those queued in a period or two, so that a drain (timeout 0) reads past them to
# the newest state, and a flood of them cannot hold a wait past its deadline
LATE_FRAMES = 32
FD_SETSIZE = 1024  # Linux's: select() takes descriptors below it
IFNAMSIZ = 16  # Linux's: an interface's name and its closing NUL
BACKENDS = {
    "inproc": ("meshimp.bridge.inproc", "InprocTransport"),
    "udp": ("meshimp.bridge.udp", "UdpTransport"),
    "socketcan": ("meshimp.bridge.socketcan", "SocketCanTransport"),
    "python-can": ("meshimp.bridge.pythoncan", "PythonCanTransport"),
}


def _existing_file(value: object, info: ValidationInfo) -> Path:
    if not isinstance(value, str | Path) or not str(value):
        raise PydanticCustomError("path_type", "{value}; expected a path", {"value": show(value)})
    path = Path(value).expanduser()
    if not path.is_absolute():
        path = Path((info.context or {}).get("base", ".")) / path
    try:  # (a symlink loop raises RuntimeError)
        path = path.resolve()
    except (OSError, RuntimeError) as exc:
        raise PydanticCustomError(
            "path_unresolvable",
            "cannot resolve {path}: {why}",
            {"path": shown(path), "why": str(exc)},
        ) from None
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise PydanticCustomError(
            "file_not_found", "file not found: {path}", {"path": shown(path)}
        ) from None
    except OSError as exc:  # (a name longer than the system takes, a directory not searchable)
        raise PydanticCustomError(
            "file_unreadable", "{path}: {why}", {"path": shown(path), "why": exc.strerror or exc}
        ) from None
    if not stat.S_ISREG(mode):
        raise PydanticCustomError("not_a_file", "not a regular file: {path}", {"path": shown(path)})
    return path


# A file a config names: relative paths are taken from the validation context's "base"
# (the config file's folder, ``meshimp.schema.load``), else from the working directory.
ExistingFile = Annotated[Path, BeforeValidator(_existing_file)]


def _key_file(value: object, info: ValidationInfo) -> Path:
    try:
        return _existing_file(value, info)
    except PydanticCustomError as exc:
        if exc.type != "file_not_found":
            raise
        where = {"path": (exc.context or {})["path"]}
        raise PydanticCustomError(
            "file_not_found", "file not found: {path} (make one: meshimp config key {path})", where
        ) from None


KeyFile = Annotated[Path, BeforeValidator(_key_file)]  # (a missing one: how to make it)


Port = Annotated[int, Field(ge=0, le=65535, strict=True)]
# can.Bus arguments the python-can transport sets itself, and what sets them instead
PYTHON_CAN_SET_BY = {
    "interface": "bus.interface",
    "channel": "bus.channel",
    "bitrate": "bus.bitrate_nominal",
    "data_bitrate": "bus.bitrate_data",
    "fd": "the transport (always CAN FD)",
    "can_filters": "the transport (its filter by sender)",
    "receive_own_messages": "the transport (off: a node does not read its own frames)",
}
# python-can's bit-timing arguments (can.BitTiming, can.BitTimingFd; PCAN's clock in
# MHz): it takes int() of each, so 1.5 would be 1 without a word
BIT_TIMING = (
    "f_clock",
    "f_clock_mhz",
    "brp",
    "tseg1",
    "tseg2",
    "sjw",
    "nof_samples",
    *(f"{phase}_{x}" for phase in ("nom", "data") for x in ("brp", "tseg1", "tseg2", "sjw")),
)


def refuse(*problems: tuple[tuple[str | int, ...], str]) -> None:
    """Raise the problems found between fields, each at its location below the model
    (``meshimp.schema`` words them as every other: ``bus.options.port: ...``)."""
    if problems:
        raise ValidationError.from_exception_data(
            "config",
            [
                InitErrorDetails(
                    type=PydanticCustomError("rule", "{reason}", {"reason": reason}),
                    loc=loc,
                    input=None,
                )
                for loc, reason in problems
            ],
        )


def _option_problem(key: str, value: Any) -> str | None:
    """What is wrong with one python-can option, as far as python-can's own handling of
    it is known (``can.util._create_bus_config``); None: passed through to the
    interface."""
    shown = show(value)
    if key in PYTHON_CAN_SET_BY:
        return f"{shown}; set by {PYTHON_CAN_SET_BY[key]}, not here"
    scalars = (bool, int, float, str, type(None))
    if not (
        isinstance(value, scalars)
        or isinstance(value, list)
        and all(isinstance(x, scalars) for x in value)
    ):
        return f"{shown}; expected a number, a string, true/false, null or a list of them"
    if any(isinstance(x, float) and not math.isfinite(x) for x in _as_list(value)):
        return f"{shown} is not a finite number"
    if key in BIT_TIMING and not (type(value) is int and value > 0):
        return f"{shown} must be a positive integer (a bit-timing value)"
    if key == "port" and not (type(value) is int and 0 < value < 65535):
        return f"{shown} must be an integer in [1, 65534]"
    return None


def _as_list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else [value]


def _fd_timing(options: dict[str, Any]) -> tuple[float, float] | None:
    """The (nominal, data) bit rates of a complete CAN FD bit timing in ``options``, as
    python-can builds it (bit/s), or None if there is none."""
    clock = options.get("f_clock", options.get("f_clock_mhz", 0) * 1e6)
    keys = [[f"{p}_{x}" for x in ("brp", "tseg1", "tseg2")] for p in ("nom", "data")]
    if not clock or any(k not in options for phase in keys for k in phase):
        return None
    nominal, data = (
        clock / (options[brp] * (1 + options[t1] + options[t2])) for brp, t1, t2 in keys
    )
    return float(nominal), float(data)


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
    key_file: KeyFile | None = Field(default=None, description="udp: the shared key (chmod 600)")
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
                {"name": show(name), "allowed": str(list(BACKENDS))},
            )
        return name

    @field_validator("local", "peer", mode="before")
    @classmethod
    def _address(cls, value: object, info: ValidationInfo) -> object:
        if not (isinstance(value, list | tuple) and len(value) == 2 and isinstance(value[0], str)):
            raise PydanticCustomError(
                "address",
                "{value} must be [host, port] with 0 <= port <= 65535",
                {"value": show(value)},
            )
        why = _not_a_host(value[0], local=info.field_name == "local")
        if why is not None:
            raise PydanticCustomError(
                "address", "{value}: {why}", {"value": show(list(value)), "why": why}
            )
        return value  # the port: ``Port``

    @model_validator(mode="after")
    def _two_ends(self) -> BusConfig:
        """UDP: the two ends are two sockets, each the other's peer (the emulator swaps
        them), so each names its port and they differ."""
        if self.transport != "udp":
            return self
        problems: list[tuple[tuple[str | int, ...], str]] = [
            (
                (field,),
                f"{show(list(address))}: port 0 lets the system pick one, which the other "
                "end cannot know; name the port",
            )
            for field, address in (("local", self.local), ("peer", self.peer))
            if address[1] == 0
        ]
        if not problems and self.local == self.peer:
            problems.append(
                (
                    ("peer",),
                    f"{show(list(self.peer))} is bus.local too: the service would send to "
                    "itself, and the arm could not bind it",
                )
            )
        refuse(*problems)
        return self

    @model_validator(mode="after")
    def _channel_is_an_interface_name(self) -> BusConfig:
        """socketcan: a name the kernel gives an interface (``dev_valid_name``); one it
        cannot was found missing only at start, its ``ip link add`` hint failing too."""
        name = self.channel
        if self.transport == "socketcan" and (
            not 0 < len(os.fsencode(name)) < IFNAMSIZ
            or name in (".", "..")
            or any(c in "/:" or c.isspace() for c in name)
        ):
            refuse(
                (
                    ("channel",),
                    f"{show(name)} is no network interface's name (1 to {IFNAMSIZ - 1} "
                    "bytes, no spaces, '/' or ':'; can0, vcan0)",
                )
            )
        return self

    @model_validator(mode="after")
    def _python_can_takes_it(self) -> BusConfig:
        if self.transport != "python-can":
            return self
        import can  # (only for this transport: a missing python-can breaks nothing else)

        problems: list[tuple[tuple[str | int, ...], str]] = []
        if self.interface is not None and self.interface not in can.VALID_INTERFACES:
            problems.append(
                (
                    ("interface",),
                    f"{self.interface!r} is not a python-can interface; valid: "
                    + ", ".join(sorted(can.VALID_INTERFACES)),
                )
            )
        for key, value in self.options.items():
            why = _option_problem(key, value)
            if why is not None:
                problems.append((("options", key), why))
        rates = None if problems else _fd_timing(self.options)
        if rates is not None and not all(
            math.isclose(a, b, rel_tol=1e-6)
            for a, b in zip(rates, (self.bitrate_nominal, self.bitrate_data), strict=True)
        ):
            problems.append(
                (
                    ("options",),
                    f"the bit timing makes {rates[0] / 1e6:g} / {rates[1] / 1e6:g} Mbit/s; "
                    f"bus.bitrate_nominal / bus.bitrate_data say {self.bitrate_nominal / 1e6:g}"
                    f" / {self.bitrate_data / 1e6:g} Mbit/s (the bus load is checked at those)",
                )
            )
        refuse(*problems)
        return self


class TransportError(OSError):
    """The transport cannot be opened or used (bad address, no such interface, key)."""


# a host name's label (RFC 1123): letters, digits and inner hyphens, at most 63
_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")
HOST_NAME_MAX = 253  # characters of a host name (RFC 1035, without the final dot)


def _not_a_host(host: str, local: bool) -> str | None:
    """What keeps ``host`` from being a UDP end's host (``local``: the one the service
    binds, else the one it sends to): the transport speaks IPv4 (``bridge.udp``), so an
    IPv4 address, or a host name by its form (resolved when the link opens: a name's
    address is the machine's business, ``udp_addresses``); None if it is one."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        pass
    else:
        if ip.version == 6:
            return "an IPv6 address; the udp transport speaks IPv4 (an address or a host name)"
        if ip.is_multicast or ip == ipaddress.IPv4Address("255.255.255.255"):
            return "a multicast or broadcast address; the udp transport talks to one host"
        if ip.is_unspecified and not local:
            return "no host's address (0.0.0.0 binds every interface: bus.local only)"
        return None
    if not host:
        return "no host; name one (0.0.0.0 in bus.local: every interface)"
    labels = host.removesuffix(".").split(".")
    if labels[-1].isdigit() or host.replace(".", "").isdigit():
        return "not an IPv4 address (four numbers 0-255, dotted)"
    if len(host) > HOST_NAME_MAX + 1 or not all(_LABEL.fullmatch(x) for x in labels):
        return (
            "not an IPv4 address nor a host name (labels of letters, digits and inner "
            "hyphens, joined by dots)"
        )
    return None


def udp_addresses(bus: BusConfig, side: str) -> tuple[tuple[str, int], tuple[str, int]]:
    """The UDP ends ``side`` ("controller" or "arm", which swaps them) binds and sends
    to, their hosts resolved to IPv4 addresses, the one bound checked to be this
    machine's. Resolved here, when the link opens and in ``meshimp config check``, not
    when a file is read: a name's address is the network's now, and a name server that
    does not answer would hold every read of the file.

    Raises:
        TransportError: a host that does not resolve, is not this machine's, or resolves
            to what the file may not say as an address (``_not_a_host``: glibc takes
            inet_aton's forms, 0xffffffff, as names; a hosts file maps names to 0.0.0.0;
            the local end itself), naming its field (``bus.local``, ``bus.peer``) and value.
    """
    fields = ("local", "peer") if side == "controller" else ("peer", "local")
    ends = []
    for field in fields:
        host, port = getattr(bus, field)
        where = f"bus.{field}: {show([host, port])}"
        try:
            ip = str(socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0])
        except socket.gaierror as exc:
            raise TransportError(f"{where}: cannot resolve ({exc.strerror})") from None
        if (why := _not_a_host(ip, field == "local")) is not None:
            raise TransportError(f"{where}: resolves to {ip}, {why}")
        if field == fields[0] and (refused := _unbound(ip)) is not None:  # the end bound
            what = (
                "not an address of this machine"
                if refused.errno == errno.EADDRNOTAVAIL
                else f"cannot bind {ip}"
            )
            raise TransportError(f"{where}: {what} ({refused.strerror})") from None
        ends.append((ip, port))
    (local, port), (peer, peer_port) = ends if side == "controller" else ends[::-1]
    # (0.0.0.0 binds every address of this machine, the peer's among them if it is here)
    if port == peer_port and (peer == local or local == "0.0.0.0" and _unbound(peer) is None):
        raise TransportError(
            f"bus.peer: {show(list(bus.peer))}: resolves to {peer}:{port}, which bus.local "
            f"{show(list(bus.local))} binds: the service would send to itself, and the arm "
            "could not bind it"
        )
    return ends[0], ends[1]


def _unbound(ip: str) -> OSError | None:
    """Why a UDP socket cannot bind ``ip`` (any port: whether the end's own is free
    shows at start), or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((ip, 0))
        except OSError as exc:
            return exc
    return None


@dataclass
class Counters:
    received: int = 0
    sent: int = 0
    dropped_malformed: int = 0  # wrong length, unknown id (the codec checks the rest)
    dropped_auth: int = 0  # UDP: bad MAC, foreign source, replay
    send_errors: int = 0
    recv_errors: int = 0  # reads the link failed (OSError: link down, ENOBUFS, EBADF)


class Transport(ABC):
    """A bidirectional frame link: (frame id, payload bytes).

    A read that fails (the backend raises OSError) is counted, never raised: one failed
    read does not end the wait (a dropped rx buffer, a driver's transient error); a
    second in a row does, the rest of the wait slept as for a silent bus, so that the
    service's state watchdog counts the missed cycles and FAULTs at its limit.
    ``failure`` names the last error (``"ENETDOWN: Network is down"``) from then until
    a frame is read again: a CAN link that goes down reports ENETDOWN once and is
    silent after, and the silence has that cause.
    """

    def __init__(self) -> None:
        self.counters = Counters()
        self.failure: str | None = None
        self._late = 0  # frames this read skipped past its deadline, in every layer

    def recv(self, timeout: float) -> tuple[int, bytes] | None:
        """The next frame of a known id and length, or None after ``timeout`` seconds.

        Frames with an unknown id or a wrong length are dropped and counted; the codec
        checks the CRC and values (``bridge.protocol``). Past the deadline at most
        ``LATE_FRAMES`` are dropped before the read ends as a silent one.
        """
        deadline = time.monotonic() + timeout
        self._late = 0
        frame = self._next_raw(timeout)
        while frame is not None:
            self.failure = None
            fid, data = frame
            spec = FRAMES_BY_ID.get(fid)
            if spec is not None and len(data) == spec.length:
                self.counters.received += 1
                return fid, data
            self.counters.dropped_malformed += 1
            if self._skipped_late(deadline):
                return None
            frame = self._next_raw(0.0)
        return None

    def _skipped_late(self, deadline: float) -> bool:
        """Count a frame skipped in this read; True once more than LATE_FRAMES were past
        ``deadline``: one budget for the backend's skips and this class's drops (each of
        its own let a flood alternating the two hold a read for LATE_FRAMES squared)."""
        if time.monotonic() >= deadline:
            self._late += 1
        return self._late > LATE_FRAMES

    def _next_raw(self, timeout: float) -> tuple[int, bytes] | None:
        """``_recv_raw`` with the policy for failed reads (the class's docstring)."""
        deadline = time.monotonic() + timeout
        for _ in range(2):
            try:
                return self._recv_raw(max(deadline - time.monotonic(), 0.0))
            except OSError as exc:
                self.counters.recv_errors += 1
                name = errno.errorcode.get(exc.errno or 0)
                self.failure = f"{name}: {exc.strerror or exc}" if name else str(exc)
        time.sleep(max(deadline - time.monotonic(), 0.0))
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


class Readable:
    """Waits until a socket is readable. A receive loop asks this before every read, so
    that no read fails: a failing non-blocking read raises an exception, which costs a
    busy-poll turn more than asking ``poll`` (docs/benchmarks-log.md, 2026-12-15, "Bridge:
    second series"). Busy-polling spins (on an isolated core, rather than pay a
    wake-up); otherwise ``select`` sleeps, to the microsecond: ``poll``'s timeout is in
    whole milliseconds, rounded up, so a wait for the rest of a 333 us period slept a
    millisecond (docs/benchmarks-log.md, 2026-12-16, "Realtime HIL"). ``select`` takes
    descriptors below FD_SETSIZE only (a process with that many files open): beyond,
    ``poll`` sleeps, in its whole milliseconds."""

    def __init__(self, sock: socket.socket) -> None:
        self._poller = select.poll()
        self._poller.register(sock, select.POLLIN)
        self._fds = (sock.fileno(),)
        self._select = sock.fileno() < FD_SETSIZE

    def __call__(self, deadline: float, busy_poll: bool) -> bool:
        """True as soon as the socket is readable (at once if it is), False once
        ``deadline`` (monotonic) has passed."""
        while not self._poller.poll(0):
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if busy_poll:
                continue
            if self._select:
                return bool(select.select(self._fds, (), (), left)[0])
            return bool(self._poller.poll(left * 1e3))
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


def _udp_ends(bus: BusConfig, side: str) -> tuple[tuple[str, int], tuple[str, int]]:
    """``udp_addresses``, and the end ``side`` binds checked free, naming its field: the
    socket's own refusal names the addresses only."""
    local, peer = udp_addresses(bus, side)
    field = "local" if side == "controller" else "peer"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(local)
        except OSError as exc:
            what = (
                "is in use by another process"
                if exc.errno == errno.EADDRINUSE
                else "cannot be bound"
            )
            raise TransportError(
                f"bus.{field}: {show(list(getattr(bus, field)))}: {local[0]}:{local[1]} "
                f"{what} ({exc.strerror or exc})"
            ) from None
    return local, peer


def check_link(bus: BusConfig, side: str) -> None:
    """What ``open_link`` would refuse that shows without opening the link: hosts that
    do not resolve or are not here, a UDP port another process holds, a CAN interface
    that is not there. For a service to say before its build (an open link would queue
    the arm's states, unread, until the loop starts).

    Raises:
        TransportError: naming the field (``bus.local``, ``bus.channel``, ...).
    """
    if side not in ("controller", "arm"):
        raise ValueError(f"side must be 'controller' or 'arm', not {side!r}")
    if bus.transport == "udp":
        _udp_ends(bus, side)
    elif bus.transport == "socketcan" or (
        bus.transport == "python-can" and bus.interface == "socketcan"
    ):
        _check_can(bus)
    elif bus.transport == "inproc":
        _no_inproc_link(bus)


ARPHRD_CAN = 280  # <linux/if_arp.h>: a CAN interface's link type (can0, vcan0)
IFF_UP = 0x1  # <linux/if.h>
CANFD_MTU = 72  # sizeof(struct canfd_frame): a CAN FD interface's MTU
_SIOCGIFFLAGS, _SIOCGIFMTU, _SIOCGIFHWADDR = 0x8913, 0x8921, 0x8927


def _interface(name: str) -> tuple[int, int, int]:
    """Interface ``name``'s link type (ARPHRD_*), flags (IFF_*) and MTU, as this network
    namespace's kernel has them (not /sys, which may be another namespace's).

    Raises:
        OSError: no such interface.
    """
    import fcntl
    import struct

    request = struct.pack("16s24x", os.fsencode(name))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        kind = struct.unpack_from("H", fcntl.ioctl(probe, _SIOCGIFHWADDR, request), 16)[0]
        flags = struct.unpack_from("H", fcntl.ioctl(probe, _SIOCGIFFLAGS, request), 16)[0]
        mtu = struct.unpack_from("i", fcntl.ioctl(probe, _SIOCGIFMTU, request), 16)[0]
    return kind, flags, mtu


def _interface_here(channel: str) -> tuple[int, int, int]:
    """``_interface``, its absence said naming ``bus.channel`` (``if_nametoindex``
    first: the ioctl's 16 bytes would cut a longer name to another interface's)."""
    try:
        socket.if_nametoindex(channel)
        return _interface(channel)
    except (OSError, ValueError):
        raise TransportError(
            f"bus.channel: {show(channel)}: no such network interface here (ip link add dev "
            f"{shown(channel)} type vcan; a real adapter: deploy/README.md)"
        ) from None


def require_can_fd(channel: str) -> None:
    """Refuse CAN interface ``channel`` unless its MTU is CAN FD's: on a classic-CAN one
    the kernel refuses every frame of ours (20 and 64 bytes), the link open and mute.
    Every CAN link checks it here (``check_link``, the socketcan and python-can
    transports), in this network namespace.

    Raises:
        TransportError: no such interface, or its MTU, naming the field and the command
            that sets it.
    """
    mtu = _interface_here(channel)[2]
    if mtu != CANFD_MTU:
        name = shown(channel)
        raise TransportError(
            f"bus.channel: {show(channel)}: MTU {mtu}, not CAN FD ({CANFD_MTU}): ip link set "
            f"{name} type can bitrate 1000000 dbitrate 5000000 fd on (vcan: ip link set "
            f"{name} mtu {CANFD_MTU})"
        )


def _check_can(bus: BusConfig) -> None:
    """A CAN interface by ``bus.channel``, up, and CAN FD (python-can's socketcan too:
    it opens every bus as CAN FD): what open_link finds after the build otherwise (a
    down one: bound, then silence, the arm's states never coming; eth0 or lo: refused
    by its MTU or the bind)."""
    name, where = shown(bus.channel), f"bus.channel: {show(bus.channel)}"
    kind, flags, _ = _interface_here(bus.channel)
    if kind != ARPHRD_CAN:
        raise TransportError(
            f"{where}: not a CAN interface (link type {kind}; CAN's is {ARPHRD_CAN}): name "
            "the adapter's (ip -details link show type can; vcan0 without one)"
        )
    if not flags & IFF_UP:
        raise TransportError(
            f"{where}: the interface is down (ip link set {name} up, or its unit: "
            "meshimp-can.service, deploy/README.md)"
        )
    require_can_fd(bus.channel)


def _no_inproc_link(bus: BusConfig) -> NoReturn:
    raise TransportError(
        f"bus.transport {bus.transport!r} joins two ends inside one process (tests: "
        "InprocTransport.pair()); a service and an emulator need udp or socketcan"
    )


def open_link(bus: BusConfig, side: str, busy_poll: bool = False) -> Transport:
    """The configured transport as seen from ``side``: "controller" (the service) or
    "arm" (the emulator, which swaps the UDP addresses and reads the other frames);
    ``busy_poll``: spin while waiting (``realtime.busy_poll``)."""
    if side not in ("controller", "arm"):
        raise ValueError(f"side must be 'controller' or 'arm', not {side!r}")
    if bus.transport == "udp":
        local, peer = _udp_ends(bus, side)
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
        _no_inproc_link(bus)
    raise TransportError(f"bus.transport {bus.transport!r}: no link to the arm through it yet")
