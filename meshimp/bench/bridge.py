"""``meshimp bench bridge``: state-in to torque-out latency through the real service loop
and controller, over UDP loopback between two processes.

The arm process takes the kernel's time stamps of each ArmState leaving its socket and
of the matching TorqueCommand arriving there (``SO_TIMESTAMPING``, software stamps),
one state at a time (lockstep): the number is the loop's latency (the kernel's delivery
both ways, receive, authenticate, decode, controller update, encode, send) without the
arm's own wake-up, codec and checks. The arm waits as the service does (``--busy-poll``:
both spin).

The reference, in the same run: blocks of 200 states alternate with blocks of 200 bare
UDP round trips between the same two processes (datagrams of the same sizes; no MAC,
codec or controller; the same polling), where the service side does a fixed compiled
work as long as the bridge's own share (the warm-up's median latency minus the bare
round trip's) before it answers. The reference thus has the bridge's length and
exposure to the host (interrupts, other tenants) without any of its code: its p99 is
what this machine gives any loop of that length. The first ``SETTLE`` cycles of every
block, of both kinds, are not timed: the alternation itself evicts the other block's
working set, which the real loop never does: the first cycles after a switch are the
slowest, and with them in, a few per block, they alone set the p99 (docs/benchmarks-log.md,
2026-12-14).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import socket
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from meshimp import realtime
from meshimp.bench import median_p99
from meshimp.bridge import protocol as P
from meshimp.bridge.service import ServiceLoop, WatchdogLimits
from meshimp.bridge.transport import Readable
from meshimp.bridge.udp import (
    OVERHEAD,
    STAMP_SPACE,
    UdpTransport,
    enable_timestamps,
    kernel_stamp,
    sent_stamp,
    write_key,
)
from meshimp.loopback import free_port

BLOCK = 200
SETTLE = 10  # untimed cycles at the start of each block
# s the arm waits for an answer before it calls the lockstep broken: longer than a
# host's stall (a stalled pair measures nothing, but need not fail)
ANSWER_S = 5.0
_WORK = struct.Struct("<q")
STATE_BYTES = P.FRAMES_BY_ID[P.STATE_ID].length + OVERHEAD
TORQUE_BYTES = P.FRAMES_BY_ID[P.TORQUE_ID].length + OVERHEAD


def _bare_socket(port: int) -> tuple[socket.socket, Readable]:
    """A non-blocking UDP socket on ``port`` and its wait, as the transport has."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s, Readable(s)


def _bare_recv(
    sock: socket.socket, readable: Readable, timeout: float, busy_poll: bool
) -> tuple[bytes, list[tuple[int, int, bytes]]] | None:
    """What ``UdpTransport`` does to wait, without the checks: (datagram, ancillary)."""
    deadline = time.monotonic() + timeout
    while readable(deadline, busy_poll):
        try:
            data, ancdata, _, _ = sock.recvmsg(2048, STAMP_SPACE)
            return data, ancdata
        except BlockingIOError:
            continue
    return None


def _arm(
    ports: tuple[int, int, int, int],
    key: str,
    q: list[float],
    blocks: int,
    warm_pairs: int,
    out: Any,
    busy_poll: bool,
) -> None:
    # the arm is another computer: none of the priority a `chrt` gave the service (which
    # would let the two spin each other out of a CPU)
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    port_arm, port_ctl, bare_arm, bare_ctl = ports
    link = UdpTransport(("127.0.0.1", port_arm), ("127.0.0.1", port_ctl), key, busy_poll, True)
    bare, bare_wait = _bare_socket(bare_arm)
    enable_timestamps(bare)
    ping = bytes(STATE_BYTES)  # starts with the reference's work (ns, i64): none yet
    lat: list[int] = []
    ref: list[int] = []
    qa = np.array(q)
    gc.disable()  # the harness's own collections would land in the measured latency
    # the session first: the handshake inside the first send waits one hello interval
    # for the service's confirmation, less than a real-time throttle or a stall takes
    if not link.connect(30.0):
        raise RuntimeError("no UDP session with the service within 30 s")
    seq = 0
    for block in range(blocks):
        if block == 2 * warm_pairs - 1:  # the last warm-up bare block: the work is known
            work = max(int(np.median(lat) - np.median(ref)), 0)
            ping = _WORK.pack(work) + bytes(STATE_BYTES - _WORK.size)
        for _ in range(BLOCK):
            if block % 2:
                bare.sendto(ping, ("127.0.0.1", bare_ctl))
                t0 = sent_stamp(bare)
                echo = _bare_recv(bare, bare_wait, ANSWER_S, busy_poll)
                if echo is None:
                    raise RuntimeError(f"bare UDP reference: no echo within {ANSWER_S:g} s")
                ref.append(kernel_stamp(echo[1]) - t0)
                continue
            seq = (seq + 1) % 256
            frame = P.encode_state(
                P.ArmState(seq, P.STATUS_ENABLED, qa, np.zeros(7), np.zeros(7), np.zeros(6))
            )
            if not link.send(P.STATE_ID, frame):
                raise RuntimeError(f"state {seq}: not sent, or no send time stamp")
            while True:  # lifecycle frames may come first
                f = link.recv(ANSWER_S)
                if f is None:  # lockstep broken: the blocks would no longer pair up
                    raise RuntimeError(f"no TorqueCommand for state {seq} within {ANSWER_S:g} s")
                if f[0] == P.TORQUE_ID and P.decode_torque(f[1]).seq == seq:
                    lat.append(link.rx_time_ns - link.tx_time_ns)
                    break
    link.close()
    bare.close()
    out.put((lat, ref))


def run(cycles: int = 5000, warmup: int = 500, busy_poll: bool = False) -> dict[str, Any]:
    """The service in this process, the arm in a spawned one; with two CPUs or more each
    has its own (the service the last, pinned as the deployed loop is, the arm the
    first), as on a robot PC whose arm is another computer: left to the scheduler, the
    arm waking from its wait is placed on the service's CPU, and the two take turns."""
    from meshimp.bench.reference import calibrate, fixed_work
    from meshimp.control.controller import Gains, MeshImpedanceLaw
    from meshimp.control.modes import Controller, HandsOn
    from meshimp.control.scene import default_scene
    from meshimp.run import gravity_torque

    scene = default_scene(height=0.005, tilt_rad=0.0)
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, 1 / 3000)
    controller = Controller(law, {"hands_on": HandsOn(law, gains.stiffness, -0.003)}, "hands_on")
    # compile (or load) the kernels before the arm starts: on a fresh install the first
    # update compiles for many seconds, and the arm gives up after ANSWER_S
    controller.warm_up(scene.q_start)
    warm_pairs = max(-(-warmup // BLOCK), 1)
    # alternating: state blocks, bare blocks
    blocks = 2 * (warm_pairs + -(-cycles // (BLOCK - SETTLE)))
    with tempfile.TemporaryDirectory() as tmp:
        key = Path(tmp) / "udp.key"
        write_key(key)
        ports = (free_port(), free_port(), free_port(), free_port())
        ctx = mp.get_context("spawn")
        result = ctx.Queue()
        arm = ctx.Process(
            target=_arm,
            args=(
                ports,
                str(key),
                scene.q_start.tolist(),
                blocks,
                warm_pairs,
                result,
                busy_poll,
            ),
        )
        link = UdpTransport(("127.0.0.1", ports[1]), ("127.0.0.1", ports[0]), key, busy_poll)
        bare, bare_wait = _bare_socket(ports[3])
        pong = bytes(TORQUE_BYTES)
        work_ns, steps = 0, 0
        # generous watchdogs: the arm paces in lockstep, and this measures latency only
        limits = WatchdogLimits(missed_cycles=100, wait_factor=300.0, overrun_consecutive=1000)
        hold = gravity_torque(scene.robot)
        loop = ServiceLoop(link, controller, 3000.0, limits, hold_torque=hold)
        loop.configure()
        loop.enable(wait_for_arm=True)  # the arm process starts after it
        arm.start()
        here = os.sched_getaffinity(0)
        arm_cpu = min(here) if len(here) > 1 else None
        if arm_cpu is not None and arm.pid is not None:
            os.sched_setaffinity(arm.pid, {arm_cpu})
        with realtime.pinned() as service_cpu:
            for block in range(blocks):
                if block % 2 == 0:  # until BLOCK states are answered (waits return early)
                    end, give_up = loop.status.cycles + BLOCK, time.monotonic() + 30.0
                    while loop.status.cycles < end and arm.is_alive():
                        loop.run_cycle()
                        if time.monotonic() > give_up:
                            arm.kill()
                            raise RuntimeError("the arm process answered no state for 30 s")
                    continue
                for _ in range(BLOCK):
                    got = _bare_recv(bare, bare_wait, 5.0, busy_poll)
                    if got is None:
                        break
                    ping = got[0]
                    (work,) = _WORK.unpack_from(ping)
                    if work != work_ns:  # once, in the last warm-up block
                        work_ns, steps = work, calibrate(work, time.perf_counter_ns) if work else 0
                    fixed_work(steps)
                    bare.sendto(pong, ("127.0.0.1", ports[2]))
        lat, ref = result.get(timeout=30)
        arm.join(timeout=10)
        bare.close()
        loop.shutdown()

    def timed(ns: list[int]) -> NDArray[np.float64]:
        per_block = np.array(ns, dtype=np.float64).reshape(-1, BLOCK) / 1e3
        return per_block[warm_pairs:, SETTLE:].ravel()[:cycles]

    lat_us, ref_us = timed(lat), timed(ref)
    return {
        "cycles": int(len(lat_us)),
        **median_p99(lat_us),
        **median_p99(ref_us, "reference_"),
        "reference_work_us": work_ns / 1e3,
        "faults": loop.status.faults,
        "busy_poll": busy_poll,
        "cpus": {"service": service_cpu, "arm": arm_cpu},
    }
