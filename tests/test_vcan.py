"""The SocketCAN transports and the service over a real kernel vcan0: ours on raw
``AF_CAN`` sockets and the python-can backend through python-can's ``socketcan``
interface, each alone and the one against the other.

These tests need a kernel with CAN and a ``vcan0`` link with the CAN FD MTU. This
machine's kernel has none, so ``tests/test_vcan_guest.py`` runs this file inside a QEMU
guest (``tests/vcan/guest``); where ``vcan0`` exists they run directly. Inside the guest,
candump (can-utils) is the independent client whose capture cantools decodes with the
shipped DBC.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cantools
import numpy as np
import pytest
import yaml

from meshimp.bridge import ctl
from meshimp.bridge import protocol as P
from meshimp.bridge.pythoncan import PythonCanTransport
from meshimp.bridge.socketcan import SocketCanTransport
from meshimp.bridge.transport import Transport, TransportError

ROOT = Path(__file__).resolve().parent.parent
CHANNEL = "vcan0"

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(
        not Path(f"/sys/class/net/{CHANNEL}").exists() or not hasattr(socket, "AF_CAN"),
        reason=f"no {CHANNEL} in this kernel: tests/test_vcan_guest.py runs these in a QEMU guest",
    ),
]


def _state(seq: int) -> P.ArmState:
    rng = np.random.default_rng(seq)
    return P.ArmState(
        seq,
        P.STATUS_ENABLED,
        rng.uniform(-2, 2, 7),
        rng.uniform(-1, 1, 7),
        rng.uniform(-5, 5, 7),
        np.zeros(6),
    )


def _open(backend: str, receive_from: str | None = None) -> Transport:
    """A transport on vcan0: "socketcan" (raw AF_CAN) or "python-can" (its socketcan bus)."""
    if backend == "socketcan":
        return SocketCanTransport(CHANNEL, receive_from=receive_from)
    return PythonCanTransport("socketcan", CHANNEL, receive_from=receive_from)


@pytest.mark.parametrize(
    ("controller", "arm_side"),
    [("socketcan", "socketcan"), ("python-can", "python-can"), ("python-can", "socketcan")],
)
def test_frames_cross_vcan_and_the_kernel_filters_by_sender(controller: str, arm_side: str) -> None:
    ctl = _open(controller, receive_from="ARM")
    arm = _open(arm_side, receive_from="CONTROLLER")
    monitor = SocketCanTransport(CHANNEL)  # the kernel's view: what went on the bus
    wire = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)  # with the flags
    wire.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
    wire.bind((CHANNEL,))
    wire.settimeout(1.0)
    try:
        for seq in range(20):
            sent = _state(seq)
            assert arm.send(P.STATE_ID, P.encode_state(sent))
            got = ctl.recv(1.0)
            assert got is not None and got[0] == P.STATE_ID
            st = P.decode_state(got[1])
            assert st.seq == seq and np.allclose(st.q, sent.q, atol=2**-21)
            tau = np.linspace(-3, 3, 7)
            assert ctl.send(P.TORQUE_ID, P.encode_torque(P.TorqueFrame(seq, P.FLAG_ENABLE, tau)))
            back = arm.recv(1.0)
            assert back is not None and back[0] == P.TORQUE_ID
            assert P.decode_torque(back[1]).seq == seq
        # neither end reads its own frames or the frames its own side sends
        assert ctl.recv(0.05) is None and arm.recv(0.05) is None
        ids = [f[0] for f in iter(lambda: monitor.recv(0.05), None)]
        assert ids == [P.STATE_ID, P.TORQUE_ID] * 20
        # every frame CAN FD (a 72-byte read) with bit-rate switch, 11-bit id, its length
        for _ in range(20):
            for fid, length in ((P.STATE_ID, 64), (P.TORQUE_ID, 20)):
                frame = wire.recv(72)
                can_id, n, flags = struct.unpack_from("=IBB", frame)
                assert (len(frame), can_id, n, flags & 0x01) == (72, fid, length, 1)
    finally:
        wire.close()
        for t in (ctl, arm, monitor):
            t.close()


@pytest.mark.parametrize("backend", ["socketcan", "python-can"])
def test_foreign_frames_are_dropped_and_counted(backend: str) -> None:
    ctl = _open(backend, receive_from="ARM")
    raw = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    raw.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
    raw.bind((CHANNEL,))
    try:
        raw.send(struct.pack("=IB3x8s", P.STATE_ID, 8, bytes(8)))  # classic, wrong length
        raw.send(struct.pack("=IBBxx64s", P.STATE_ID, 48, 1, bytes(64)))  # FD, wrong length
        bad = bytearray(P.encode_state(_state(1)))
        bad[5] ^= 0xFF
        raw.send(struct.pack("=IBBxx64s", P.STATE_ID, 64, 1, bytes(bad)))  # right length
        raw.send(struct.pack("=IBBxx64s", 0x123, 64, 1, bytes(64)))  # an unknown id
        raw.send(struct.pack("=IBBxx64s", P.STATE_ID | socket.CAN_EFF_FLAG, 64, 1, bytes(64)))
        raw.send(struct.pack("=IBBxx64s", P.STATE_ID, 64, 1, P.encode_state(_state(2))))
        got = ctl.recv(1.0)
        assert ctl.counters.dropped_malformed == 2
        assert got is not None
        with pytest.raises(P.ProtocolError, match="CRC"):  # the codec's check, not the link's
            P.decode_state(got[1])
        got = ctl.recv(1.0)
        assert got is not None and P.decode_state(got[1]).seq == 2
        # the unknown and the extended id never passed the filter by sender
        assert ctl.recv(0.05) is None and ctl.counters.dropped_malformed == 2
    finally:
        ctl.close()
        raw.close()


def test_an_interface_that_is_not_can_fd_or_missing_is_refused() -> None:
    with pytest.raises(TransportError, match="no interface 'nosuch0'"):
        SocketCanTransport("nosuch0")
    with pytest.raises(TransportError, match="'socketcan' on channel 'nosuch0' cannot be opened"):
        PythonCanTransport("socketcan", "nosuch0")
    subprocess.run(["ip", "link", "add", "dev", "vcan9", "type", "vcan"], check=True)
    subprocess.run(["ip", "link", "set", "vcan9", "mtu", "16"], check=True)  # classic CAN
    try:
        with pytest.raises(TransportError, match="MTU 16, not CAN FD"):
            SocketCanTransport("vcan9")
        with pytest.raises(TransportError, match="'socketcan' on channel 'vcan9'.*MTU 16"):
            PythonCanTransport("socketcan", "vcan9")
    finally:
        subprocess.run(["ip", "link", "del", "dev", "vcan9"], check=True)


def test_bench_socketcan_times_both_transports(capsys: pytest.CaptureFixture[str]) -> None:
    """``meshimp bench socketcan``: the raw AF_CAN backend and the python-can backend, the
    same frames through each, both timed."""
    from meshimp.cli import main

    assert main(["bench", "socketcan", "--channel", CHANNEL, "--frames", "200", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["frames"] == 200
    assert 0 < row["raw_median_us"] <= row["raw_p99_us"]
    assert 0 < row["python_can_median_us"] <= row["python_can_p99_us"]
    print(row)


def _candump_frames(path: Path) -> list[tuple[int, bytes]]:
    """``candump -L`` lines: ``(t) vcan0 100##1<hex>`` for CAN FD (flags nibble first).

    Raises:
        AssertionError: candump reported frames its socket dropped (``-d``): the capture
            is not the bus, and the checks on it would fail for the wrong reason.
    """
    frames = []
    for line in path.read_text().splitlines():
        assert not line.startswith("DROPCOUNT"), f"the capture is incomplete: {line}"
        _, _, frame = line.split()
        can_id, data = frame.split("##")
        frames.append((int(can_id, 16), bytes.fromhex(data[1:])))
    return frames


RATE, SECONDS = 100.0, 3.0  # TCG runs Python 30-100x slower: a reduced lockstep rate


def write_config(directory: Path) -> Path:
    """The service/emulator config of the vcan run (the host warms its caches with it)."""
    cfg = {
        "robot": {"model": str(ROOT / "config/robots/miro.xml")},
        "surface": {"mesh": str(ROOT / "config/phantoms/torso.obj"), "position": [0.55, 0, 0]},
        "control": {
            "rate_hz": RATE,
            "stiffness": [0, 0, 300, 20, 20],
            "modes": {"hands_on": {"d": 0.01}},  # hovering, within d_max - d_margin
        },
        "bus": {"transport": "socketcan", "channel": CHANNEL},
        "watchdog": {"missed_cycles": 3, "wait_factor": 50, "overrun_budget": 0.2},
        # the arm waits for an answer longer than the service's own window (3 misses of
        # 50 periods: 1.5 s) before it moves on: with 0.5 s, a stall of the whole guest
        # (TCG on a loaded host) between the two let the arm's next state overtake the
        # answer on the bus, a late answer the service's watchdog had no part in
        "emulator": {"timing": "lockstep", "wait_s": 10.0, "t_wd": 0.05},
        "control_socket": "ctl.sock",
    }
    path = directory / "vcan.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("service_transport", ["socketcan", "python-can"])
def test_service_and_emulator_over_vcan_and_candump_decodes_with_the_dbc(
    tmp_path: Path, service_transport: str
) -> None:
    """The emulator on the raw AF_CAN backend; the service on the same, or on the
    python-can backend (python-can's socketcan interface) against it."""
    path = write_config(tmp_path)
    service_path = path
    if service_transport == "python-can":
        cfg = yaml.safe_load(path.read_text())
        cfg["bus"] = {"transport": "python-can", "interface": "socketcan", "channel": CHANNEL}
        service_path = tmp_path / "vcan-python-can.yaml"
        service_path.write_text(yaml.safe_dump(cfg))
    env = dict(os.environ)
    env["MESHIMP_CACHE_DIR"] = os.environ.get("MESHIMP_VCAN_CACHE", str(tmp_path / "cache"))
    capture = tmp_path / "candump.log"
    with open(capture, "w") as fh:
        # a capture missing one ArmState failed the checks once (TCG on a loaded host):
        # an 8 MiB receive buffer (root: SO_RCVBUFFORCE), and any drop reported (-d)
        dump = subprocess.Popen(["candump", "-L", "-d", "-r", str(8 << 20), CHANNEL], stdout=fh)

    def meshimp(*args: str, config: Path = path) -> subprocess.Popen[str]:
        cmd = [sys.executable, "-m", "meshimp", *args, "--config", str(config)]
        return subprocess.Popen(cmd, cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE)

    sock = tmp_path / "ctl.sock"

    def status() -> dict[str, Any]:
        return dict(ctl.send(sock, {"cmd": "status"})["status"])

    try:
        sim = meshimp("sim")  # until killed: lockstep waits for the service to start
        run = meshimp("run", "--enable", config=service_path)
        deadline = time.monotonic() + 1500
        while not sock.exists() or status()["cycles"] < RATE * SECONDS:
            assert time.monotonic() < deadline and run.poll() is None, "the service stalled"
            time.sleep(0.5)
        os.kill(sim.pid, signal.SIGKILL)  # the arm dies mid-run
        sim.wait(timeout=60)
        while status()["state"] != "fault":
            assert time.monotonic() < deadline, "the service did not FAULT"
            time.sleep(0.2)
        time.sleep(1.0)  # long enough to see anything it might still send
        run.terminate()
        out, _ = run.communicate(timeout=300)
    finally:
        time.sleep(0.5)
        dump.terminate()
        dump.wait(timeout=10)
    final = json.loads(out)
    assert final["faults"] == 1 and "3 consecutive cycles" in final["last_fault"], final
    assert final["counters"]["send_errors"] == final["counters"].get("bus_errors", 0) == 0
    frames = _candump_frames(capture)
    out_dir = os.environ.get("MESHIMP_GUEST_OUT")
    if out_dir:  # keep the capture for a look with SavvyCAN or Wireshark
        (Path(out_dir) / f"candump-{service_transport}.log").write_text(capture.read_text())

    db = cantools.database.load_file(str(ROOT / "config/protocol/meshimp.dbc"))
    assert {i for i, _ in frames} <= {f.frame_id for f in P.FRAMES}
    last_state, last_answer, answered, enabled = None, None, 0, []
    for k, (i, d) in enumerate(frames):
        assert P.crc(i, d[:-4]) == int.from_bytes(d[-4:], "little")  # valid on the wire
        msg = db.decode_message(i, d)
        if i == P.STATE_ID:
            assert msg["q2"] == pytest.approx(P.decode_state(d).q[1], abs=2**-21)
            last_state = msg["seq"]
        elif i == P.TORQUE_ID:  # one answer per state, echoing its seq, never a late one
            # (which it was, should it fail: a state missing from the capture, seq + 1
            # after the last answer, or an answer sent twice, the same seq)
            assert msg["seq"] == last_state, (
                f"frame {k} of {len(frames)}: the answer to {msg['seq']} after the state "
                f"{last_state} (None: after the answer to {last_answer})"
            )
            last_state, last_answer = None, msg["seq"]
            answered += 1
            if int(msg["flags"]) & P.FLAG_ENABLE:
                enabled.append(msg)
    assert answered >= RATE * SECONDS
    assert len(enabled) >= RATE * SECONDS * 0.9
    assert max(abs(t["tau2"]) for t in enabled) > 1.0  # gravity compensation at the shoulder
    # after the arm died: the answer to its last state, then only the brake requests
    # (at the FAULT and at shutdown), never another torque frame
    last = max(k for k, (i, _) in enumerate(frames) if i == P.STATE_ID)
    after = [f for f in frames[last + 1 :] if f[0] != P.HEARTBEAT_ID]  # (the arm's, sent
    # with its last state)
    assert [i for i, _ in after[:1]] == [P.TORQUE_ID]
    tail = [db.decode_message(i, d) for i, d in after[1:]]
    assert [i for i, _ in after[1:]] == [P.LIFECYCLE_ID] * len(tail) and len(tail) == 2
    assert all(m["command"] == P.CMD_BRAKE for m in tail)
