"""The joint-torque wire protocol: frame layouts, fixed-point codec, DBC.

One table (``FRAMES``) defines every frame: id, length, signals with bit position,
width, sign, scale and unit. The codec and the DBC file (``config/protocol/meshimp.dbc``,
for cantools, SavvyCAN, Wireshark) are both derived from it; a test checks that the
shipped DBC is the generated one and that cantools decodes our frames to our values.

Every frame ends with a CRC-32 (zlib polynomial) over the frame id (2 bytes, little
endian) and the payload before it: a corrupted, truncated or misaddressed payload is
rejected with ``ProtocolError`` (end-to-end protection in the style of AUTOSAR E2E; the
CAN FD link CRC does not cover what the sender put in the frame).

Layout rationale (docs/protocol.md): at 3 kHz on one CAN FD bus (1 / 5 Mbit/s) a 64-byte
and a 20-byte frame take about 252 us of the 333 us cycle; the state therefore packs q
in 24 bits, dq and tau in 16, the wrench in 12, and sequence and status in a byte each.
"""

from __future__ import annotations

import struct
import zlib
from typing import NamedTuple

import numba
import numpy as np
from numba import types
from numpy.typing import NDArray

N_JOINTS = 7


class ProtocolError(ValueError):
    """A frame that must not be acted on: unknown id, wrong length, bad CRC, bad value."""


class Signal(NamedTuple):
    name: str
    start_bit: int  # little-endian bit position from byte 0, bit 0
    bits: int
    signed: bool
    scale: float
    unit: str = ""
    comment: str = ""


class Frame(NamedTuple):
    name: str
    frame_id: int
    length: int  # bytes, a CAN FD length
    sender: str
    signals: tuple[Signal, ...]
    comment: str


def _array(
    prefix: str, start: int, count: int, bits: int, scale: float, unit: str, what: str
) -> list[Signal]:
    return [
        Signal(
            f"{prefix}{i + 1}", start + i * bits, bits, True, scale, unit, f"{what} joint {i + 1}"
        )
        for i in range(count)
    ]


STATE_ID = 0x100
TORQUE_ID = 0x080
LIFECYCLE_ID = 0x020
HEARTBEAT_ID = 0x200

# status bits in the state frame
STATUS_ENABLED = 1 << 0  # drives accept torque commands
STATUS_BRAKED = 1 << 1  # brakes engaged (drive-side watchdog or command)
STATUS_ESTOP = 1 << 2  # emergency stop pressed
STATUS_DRIVE_FAULT = 1 << 3
STATUS_WATCHDOG = 1 << 4  # drive-side watchdog tripped (no valid torque for T_wd)
STATUS_FT_VALID = 1 << 5  # the wrench fields carry a measurement
STATUS_RESERVED = 0xC0  # bits 6, 7: no meaning; the service acts on no frame with one set

# flags in the torque frame
FLAG_ENABLE = 1 << 0  # apply these torques (else the drives hold zero torque)

# lifecycle commands
CMD_NONE, CMD_ENABLE, CMD_DISABLE, CMD_BRAKE, CMD_RESET = 0, 1, 2, 3, 4

_WRENCH = [
    Signal(n, 2 * 8 + 21 * 8 + 28 * 8 + i * 12, 12, True, s, u, c)
    for i, (n, s, u, c) in enumerate(
        [
            ("fx", 0.02, "N", "flange force x"),
            ("fy", 0.02, "N", "flange force y"),
            ("fz", 0.02, "N", "flange force z"),
            ("mx", 0.0025, "Nm", "flange moment x"),
            ("my", 0.0025, "Nm", "flange moment y"),
            ("mz", 0.0025, "Nm", "flange moment z"),
        ]
    )
]

FRAMES: tuple[Frame, ...] = (
    Frame(
        "ArmState",
        STATE_ID,
        64,
        "ARM",
        (
            Signal("seq", 0, 8, False, 1.0, "", "cycle counter, wraps at 256"),
            Signal("status", 8, 8, False, 1.0, "", "status bits, see docs/protocol.md"),
            *_array("q", 16, N_JOINTS, 24, 2.0**-21, "rad", "position"),
            *_array("dq", 16 + 168, N_JOINTS, 16, 1e-3, "rad/s", "velocity"),
            *_array("tau", 16 + 168 + 112, N_JOINTS, 16, 0.01, "Nm", "measured torque"),
            *_WRENCH,
            Signal("crc", 60 * 8, 32, False, 1.0, "", "CRC-32 of id and bytes 0..59"),
        ),
        "Joint state, sent by the arm every cycle; the arm is the clock.",
    ),
    Frame(
        "TorqueCommand",
        TORQUE_ID,
        20,
        "CONTROLLER",
        (
            Signal("seq", 0, 8, False, 1.0, "", "echo of the state frame's seq"),
            Signal("flags", 8, 8, False, 1.0, "", "bit 0: enable"),
            *_array("tau", 16, N_JOINTS, 16, 0.01, "Nm", "commanded torque"),
            Signal("crc", 16 * 8, 32, False, 1.0, "", "CRC-32 of id and bytes 0..15"),
        ),
        "Joint torques, one per state frame.",
    ),
    Frame(
        "Lifecycle",
        LIFECYCLE_ID,
        8,
        "CONTROLLER",
        (
            Signal(
                "command", 0, 8, False, 1.0, "", "0 none, 1 enable, 2 disable, 3 brake, 4 reset"
            ),
            Signal("counter", 8, 8, False, 1.0, "", "increments per command"),
            Signal("reserved", 16, 16, False, 1.0, "", "0"),
            Signal("crc", 32, 32, False, 1.0, "", "CRC-32 of id and bytes 0..3"),
        ),
        "Low-rate lifecycle command (at most 100 Hz).",
    ),
    Frame(
        "Heartbeat",
        HEARTBEAT_ID,
        8,
        "ARM",
        (
            Signal("status", 0, 8, False, 1.0, "", "status bits as in ArmState"),
            Signal("fault_code", 8, 16, False, 1.0, "", "0 = none; drive fault codes"),
            Signal("counter", 24, 8, False, 1.0, "", "increments per heartbeat"),
            Signal("crc", 32, 32, False, 1.0, "", "CRC-32 of id and bytes 0..3"),
        ),
        "Arm heartbeat, 100 Hz, also while not enabled.",
    ),
)
FRAMES_BY_ID = {f.frame_id: f for f in FRAMES}

_STATE = FRAMES_BY_ID[STATE_ID]
_Q_SCALE = 2.0**-21  # 24 bits: +-4 rad, 0.48 urad
_DQ_SCALE = 1e-3
# Nm: the torque signals' scale (measured and commanded), the grid of every torque on the
# wire; the bridge's second line rounds commands to it (bridge/service.py)
TAU_QUANTUM = 0.01
_WRENCH_SCALE = np.array([0.02, 0.02, 0.02, 0.0025, 0.0025, 0.0025])
# q, dq, tau, wrench: the decoded state's raw integers in order
_STATE_SCALES = np.concatenate(
    [np.full(7, _Q_SCALE), np.full(7, _DQ_SCALE), np.full(7, TAU_QUANTUM), _WRENCH_SCALE]
)
_STATE_HEAD = struct.Struct("<BB")
_STATE_MID = struct.Struct("<14h")  # dq, tau at bytes 23..50
_TORQUE = struct.Struct("<BB7h")
_CRC = struct.Struct("<I")


class ArmState(NamedTuple):
    seq: int
    status: int
    q: NDArray[np.float64]  # (7,) rad
    dq: NDArray[np.float64]  # (7,) rad/s
    tau: NDArray[np.float64]  # (7,) Nm
    wrench: NDArray[np.float64]  # (6,) N, Nm at the flange


class TorqueFrame(NamedTuple):
    seq: int
    flags: int
    tau: NDArray[np.float64]  # (7,) Nm


def _id_crc(frame_id: int) -> int:
    return zlib.crc32(frame_id.to_bytes(2, "little"))


_ID_CRC = {fid: _id_crc(fid) for fid in FRAMES_BY_ID}


def crc(frame_id: int, payload: bytes | bytearray | memoryview) -> int:
    """CRC-32 over the frame id (2 bytes, little endian) and ``payload``."""
    seed = _ID_CRC.get(frame_id)
    return zlib.crc32(payload, _id_crc(frame_id) if seed is None else seed)


# The control path's two conversions, compiled when this module is imported (an explicit
# signature: never a compilation inside the loop). In Python most of their time was the
# per-call overhead of int and list operations on 27 and 7 values (what compiling them
# saved: docs/benchmarks-log.md, 2026-12-14, Bridge). They spell out the layout of
# ``FRAMES``; the cantools cross-check (tests/test_protocol.py) holds them to the DBC
# generated from it.
@numba.njit(numba.void(types.Bytes(types.uint8, 1, "C"), numba.float64[::1]), cache=True)
def _unpack_state(data: bytes, out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """Bytes 2..59 of an ArmState into its 27 scaled values (q, dq, tau, wrench)."""
    for i in range(N_JOINTS):  # 24-bit signed, bytes 2..22
        o = 2 + 3 * i
        v = np.int64(data[o]) | np.int64(data[o + 1]) << 8 | np.int64(data[o + 2]) << 16
        out[i] = (v - (1 << 24) if v & (1 << 23) else v) * _Q_SCALE
    for i in range(2 * N_JOINTS):  # dq, tau: 16-bit signed, bytes 23..50
        o = 23 + 2 * i
        v = np.int64(data[o]) | np.int64(data[o + 1]) << 8
        out[7 + i] = (v - (1 << 16) if v & (1 << 15) else v) * _STATE_SCALES[7 + i]
    for i in range(6):  # wrench: 12-bit signed from byte 51, bit 12 i
        o = 51 + (12 * i) // 8
        v = (np.int64(data[o]) | np.int64(data[o + 1]) << 8) >> ((12 * i) % 8) & 0xFFF
        out[21 + i] = (v - (1 << 12) if v & (1 << 11) else v) * _WRENCH_SCALE[i]


@numba.njit(
    numba.boolean(numba.float64[::1], numba.int64, numba.int64, numba.uint8[::1]), cache=True
)
def _pack_torque(
    tau: NDArray[np.float64], seq: int, flags: int, out: NDArray[np.uint8]
) -> bool:  # pragma: no cover - compiled
    """Bytes 0..15 of a TorqueCommand: seq, flags and seven torques; False if a torque is
    not finite or outside the 16-bit range (NaN fails both comparisons)."""
    out[0], out[1] = seq & 0xFF, flags & 0xFF
    for i in range(N_JOINTS):
        r = np.rint(tau[i] / TAU_QUANTUM)  # (exact on the service's, on the grid already)
        if not (-32768.0 <= r <= 32767.0):
            return False
        v = np.int64(r) & 0xFFFF
        out[2 + 2 * i] = v & 0xFF
        out[3 + 2 * i] = v >> 8
    return True


def _check(frame_id: int, data: bytes | bytearray | memoryview, length: int) -> None:
    if len(data) != length:
        raise ProtocolError(f"frame 0x{frame_id:03x}: {len(data)} bytes, expected {length}")
    (got,) = _CRC.unpack_from(data, length - 4)
    if got != crc(frame_id, memoryview(data)[: length - 4]):
        raise ProtocolError(f"frame 0x{frame_id:03x}: CRC mismatch")


_STATE_FIELDS = (("q", 24, 0, 7), ("dq", 16, 7, 14), ("tau", 16, 14, 21), ("wrench", 12, 21, 27))
_STATE_BITS = np.array([bits for _, bits, a, b in _STATE_FIELDS for _ in range(a, b)])


@numba.njit(numba.int64(numba.float64[::1], numba.uint8[::1]), cache=True)
def _pack_state(values: NDArray[np.float64], out: NDArray[np.uint8]) -> int:  # pragma: no cover
    """Bytes 2..59 of an ArmState (``out`` zeroed) from its 27 values (q, dq, tau,
    wrench); -1, or the index of the first value outside its field's range (NaN fails
    both comparisons)."""
    for i in range(27):
        r = np.rint(values[i] / _STATE_SCALES[i])
        bits = _STATE_BITS[i]
        lim = 1 << (bits - 1)
        if not (-lim <= r <= lim - 1):
            return i
        v = np.int64(r) & ((1 << bits) - 1)
        if i < 7:  # 24-bit, bytes 2..22
            o = 2 + 3 * i
            out[o], out[o + 1], out[o + 2] = v & 0xFF, (v >> 8) & 0xFF, v >> 16
        elif i < 21:  # dq, tau: 16-bit, bytes 23..50
            o = 23 + 2 * (i - 7)
            out[o], out[o + 1] = v & 0xFF, v >> 8
        else:  # wrench: 12-bit from byte 51, bit 12 j
            bit = 12 * (i - 21)
            o, w = 51 + bit // 8, v << (bit % 8)
            out[o] |= w & 0xFF
            out[o + 1] |= (w >> 8) & 0xFF
    return -1


def encode_state(state: ArmState) -> bytes:
    """64-byte ArmState payload. Raises ProtocolError for values out of range."""
    values = np.empty(27)
    for what, _, a, b in _STATE_FIELDS:  # (a slice assignment would broadcast a scalar)
        field = getattr(state, what)
        if np.shape(field) != (b - a,):
            raise ProtocolError(f"{what} must have {b - a} values, not shape {np.shape(field)}")
        values[a:b] = field
    out = np.zeros(64, np.uint8)
    out[0], out[1] = state.seq & 0xFF, state.status & 0xFF
    bad = _pack_state(values, out)
    if bad >= 0:
        what, bits, a, b = next(f for f in _STATE_FIELDS if f[2] <= bad < f[3])
        raise ProtocolError(f"{what} out of the {bits}-bit range: {values[a:b].tolist()}")
    body = out[:60].tobytes()
    return body + _CRC.pack(crc(STATE_ID, body))


def decode_state(data: bytes | bytearray | memoryview) -> ArmState:
    """Inverse of ``encode_state``. Raises ProtocolError for a frame not to act on.

    On the control path: one compiled call fills one array; q, dq, tau and the wrench
    are views into it.
    """
    _check(STATE_ID, data, 64)
    data = bytes(data)  # (a no-op for bytes, which is what the transports deliver)
    v = np.empty(27)
    _unpack_state(data, v)
    return ArmState(data[0], data[1], v[0:7], v[7:14], v[14:21], v[21:27])


def encode_torque(cmd: TorqueFrame) -> bytes:
    """20-byte TorqueCommand payload. Raises ProtocolError for torques that are not 7
    finite values within the 16-bit range."""
    tau = np.ascontiguousarray(cmd.tau, dtype=np.float64)
    out = np.empty(16, np.uint8)
    if tau.shape != (N_JOINTS,) or not _pack_torque(tau, cmd.seq, cmd.flags, out):
        raise ProtocolError(f"tau out of the 16-bit range: {np.asarray(cmd.tau).tolist()}")
    body = out.tobytes()
    return body + _CRC.pack(crc(TORQUE_ID, body))


def decode_torque(data: bytes | bytearray | memoryview) -> TorqueFrame:
    _check(TORQUE_ID, data, 20)
    seq, flags, *tau = _TORQUE.unpack_from(data, 0)
    if flags & ~FLAG_ENABLE:
        raise ProtocolError(f"frame 0x{TORQUE_ID:03x}: reserved flag bits set: 0x{flags:02x}")
    return TorqueFrame(seq, flags, np.array(tau, dtype=np.float64) * TAU_QUANTUM)


def encode_small(frame_id: int, a: int, b: int, c: int) -> bytes:
    """Lifecycle (command, counter, reserved=0) or Heartbeat (status, fault_code, counter)."""
    if frame_id == LIFECYCLE_ID:
        body = struct.pack("<BBH", a, b, c)
    elif frame_id == HEARTBEAT_ID:
        body = struct.pack("<BHB", a, b, c)
    else:
        raise ProtocolError(f"frame 0x{frame_id:03x} is not a lifecycle or heartbeat frame")
    return body + _CRC.pack(crc(frame_id, body))


def decode_small(frame_id: int, data: bytes | bytearray | memoryview) -> tuple[int, int, int]:
    _check(frame_id, data, 8)
    if frame_id == LIFECYCLE_ID:
        command, counter, reserved = struct.unpack_from("<BBH", data, 0)
        if command > CMD_RESET or reserved:
            raise ProtocolError(f"lifecycle frame: bad command {command} or reserved {reserved}")
        return command, counter, reserved
    if frame_id == HEARTBEAT_ID:
        status, fault, counter = struct.unpack_from("<BHB", data, 0)
        return status, fault, counter
    raise ProtocolError(f"frame 0x{frame_id:03x} is not a lifecycle or heartbeat frame")


def decode(
    frame_id: int, data: bytes | bytearray | memoryview
) -> ArmState | TorqueFrame | tuple[int, int, int]:
    """Decode any frame of the protocol by id. Raises ProtocolError for unknown ids."""
    if frame_id == STATE_ID:
        return decode_state(data)
    if frame_id == TORQUE_ID:
        return decode_torque(data)
    if frame_id in (LIFECYCLE_ID, HEARTBEAT_ID):
        return decode_small(frame_id, data)
    raise ProtocolError(
        f"unknown frame id 0x{frame_id:03x}; known: {[hex(i) for i in FRAMES_BY_ID]}"
    )


def dbc_text() -> str:
    """The DBC description of ``FRAMES`` (CAN FD, little endian signals)."""
    lines = [
        'VERSION "meshimp 1"',
        "",
        "NS_ :",
        "",
        "BS_:",
        "",
        "BU_: ARM CONTROLLER",
        "",
    ]
    for f in FRAMES:
        lines.append(f"BO_ {f.frame_id} {f.name}: {f.length} {f.sender}")
        receiver = "CONTROLLER" if f.sender == "ARM" else "ARM"
        for s in f.signals:
            lo = -(2 ** (s.bits - 1)) * s.scale if s.signed else 0
            hi = ((2 ** (s.bits - 1) - 1) if s.signed else (2**s.bits - 1)) * s.scale
            sign = "-" if s.signed else "+"
            lines.append(
                f" SG_ {s.name} : {s.start_bit}|{s.bits}@1{sign} ({s.scale:.10g},0) "
                f'[{lo:.10g}|{hi:.10g}] "{s.unit}" {receiver}'
            )
        lines.append("")
    for f in FRAMES:
        lines.append(f'CM_ BO_ {f.frame_id} "{f.comment}";')
        for s in f.signals:
            lines.append(f'CM_ SG_ {f.frame_id} {s.name} "{s.comment}";')
    lines += [
        'BA_DEF_ BO_  "VFrameFormat" ENUM  "StandardCAN","ExtendedCAN","reserved","reserved",'
        '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
        '"reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";',
        'BA_DEF_DEF_  "VFrameFormat" "StandardCAN_FD";',
    ]
    lines += [f'BA_ "VFrameFormat" BO_ {f.frame_id} 14;' for f in FRAMES]
    return "\n".join(lines) + "\n"
