"""``meshimp bench bridge``: state-in to torque-out latency through the real service loop
and controller, over UDP loopback between two processes.

The arm process stamps each ArmState just before sending it and the matching
TorqueCommand on arrival (same clock), one state at a time (lockstep), so the number is
the loop's latency: receive, authenticate, decode, controller update, encode, send.
"""

from __future__ import annotations

import multiprocessing as mp
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bridge import protocol as P
from bridge.service import ServiceLoop, WatchdogLimits
from bridge.udp import UdpTransport, write_key


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _arm(
    port_arm: int, port_ctl: int, key: str, q: list[float], cycles: int, out: Any, busy_poll: bool
) -> None:
    link = UdpTransport(("127.0.0.1", port_arm), ("127.0.0.1", port_ctl), key, busy_poll)
    lat = []
    qa = np.array(q)
    time.sleep(0.5)  # let the service bind and settle
    for seq in range(cycles):
        frame = P.encode_state(
            P.ArmState(seq % 256, P.STATUS_ENABLED, qa, np.zeros(7), np.zeros(7), np.zeros(6))
        )
        t0 = time.perf_counter_ns()
        link.send(P.STATE_ID, frame)
        while True:
            f = link.recv(0.05)
            if f is None:
                break
            if f[0] == P.TORQUE_ID and P.decode_torque(f[1]).seq == seq % 256:
                lat.append(time.perf_counter_ns() - t0)
                break
    link.close()
    out.put(lat)


def run(cycles: int = 5000, warmup: int = 500, busy_poll: bool = False) -> dict[str, Any]:
    from control.controller import Gains, MeshImpedanceController
    from control.modes import Controller, HandsOn
    from control.scene import default_scene

    scene = default_scene(height=0.005, tilt_rad=0.0)
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceController(scene.robot, scene.task, gains, 1 / 3000)
    controller = Controller(law, {"hands_on": HandsOn(law, gains.stiffness, -0.003)}, "hands_on")
    with tempfile.TemporaryDirectory() as tmp:
        key = Path(tmp) / "udp.key"
        write_key(key)
        pa, pc = _free_port(), _free_port()
        ctx = mp.get_context("spawn")
        result = ctx.Queue()
        arm = ctx.Process(
            target=_arm,
            args=(pa, pc, str(key), scene.q_start.tolist(), cycles + warmup, result, busy_poll),
        )
        link = UdpTransport(("127.0.0.1", pc), ("127.0.0.1", pa), key, busy_poll)
        # generous watchdogs: the arm paces in lockstep, and this measures latency only
        limits = WatchdogLimits(missed_cycles=10_000, wait_factor=300.0, overrun_consecutive=10_000)
        loop = ServiceLoop(link, controller, 3000.0, limits)
        loop.configure()
        loop.enable()
        arm.start()
        deadline = time.monotonic() + 60 + cycles * 0.01
        while arm.is_alive() and time.monotonic() < deadline:
            loop.run_cycle()
            if loop.status.cycles >= cycles + warmup:
                break
        lat = np.array(result.get(timeout=30)[warmup:], dtype=np.float64) / 1e3
        arm.join(timeout=10)
        loop.shutdown()
    return {
        "cycles": int(len(lat)),
        "median_us": float(np.median(lat)),
        "p99_us": float(np.percentile(lat, 99)),
        "faults": loop.status.faults,
        "busy_poll": busy_poll,
    }


def run_socketcan(channel: str = "vcan0", frames: int = 5000) -> dict[str, Any]:
    """One 64-byte CAN FD frame sent and received on ``channel`` (the interface loops it
    back to the second socket): our raw-socket transport vs python-can's socketcan bus,
    interleaved in blocks in the same run. Times in us per frame (send + recv)."""
    import can

    from bridge.socketcan import SocketCanTransport

    payload = P.encode_state(
        P.ArmState(0, P.STATUS_ENABLED, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6))
    )
    tx, rx = SocketCanTransport(channel), SocketCanTransport(channel, receive_from="ARM")
    ptx = can.Bus(interface="socketcan", channel=channel, fd=True)
    prx = can.Bus(interface="socketcan", channel=channel, fd=True)
    msg = can.Message(
        arbitration_id=P.STATE_ID,
        data=payload,
        is_fd=True,
        bitrate_switch=True,
        is_extended_id=False,
    )
    ours, theirs = [], []
    try:
        for block in range(2 * frames // 100):
            for _ in range(100):
                t0 = time.perf_counter_ns()
                if block % 2 == 0:
                    tx.send(P.STATE_ID, payload)
                    got = rx.recv(1.0) is not None
                else:
                    ptx.send(msg)
                    got = prx.recv(1.0) is not None
                dt = time.perf_counter_ns() - t0
                if not got:
                    raise RuntimeError(f"a frame sent on {channel} did not come back")
                (ours if block % 2 == 0 else theirs).append(dt / 1e3)
            while rx.recv(0.0) is not None:  # each side also sees the other's frames
                pass
            while prx.recv(0.0) is not None:
                pass
    finally:
        tx.close()
        rx.close()
        ptx.shutdown()
        prx.shutdown()
    o, t = np.array(ours), np.array(theirs)
    return {
        "frames": int(len(o)),
        "raw_median_us": float(np.median(o)),
        "raw_p99_us": float(np.percentile(o, 99)),
        "python_can_median_us": float(np.median(t)),
        "python_can_p99_us": float(np.percentile(t, 99)),
    }
