"""What every transport's tests check alike (UDP: tests/test_udp.py, python-can:
tests/test_pythoncan.py), so that each backend is held to the same words."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from meshimp.bridge import protocol as P
from meshimp.bridge.transport import Transport


def check_a_wait_ends_with_its_frame(
    waiter: Transport, sender: Transport, intrude: Callable[[], None]
) -> None:
    """A state ``sender`` sends 50 ms into a 30 s wait of ``waiter`` ends the wait then;
    ``intrude()``, 25 ms in (something the waiter must read past), does not; a wait for
    nothing lasts its timeout."""
    state = P.encode_state(
        P.ArmState(9, P.STATUS_ENABLED, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6))
    )

    def later() -> None:
        time.sleep(0.025)
        intrude()
        time.sleep(0.025)
        sender.send(P.STATE_ID, state)

    thread = threading.Thread(target=later)
    try:
        t0 = time.monotonic()
        thread.start()
        frame = waiter.recv(30.0)
        waited = time.monotonic() - t0
        assert frame is not None and P.decode_state(frame[1]).seq == 9
        # ended by the frame, not by the timeout (a bound no loaded machine comes near)
        assert 0.045 < waited < 10.0
        t0 = time.monotonic()
        assert waiter.recv(0.1) is None
        assert time.monotonic() - t0 >= 0.1
    finally:
        thread.join()


def arm_sends_states(t: Transport, n: int, wait_s: float) -> int:
    """The arm of a test between two processes: states 0..n-1 out, each answer awaited up
    to ``wait_s``; how many of the answers were to their state."""
    got = 0
    for seq in range(n):
        st = P.ArmState(seq, 0, np.full(7, 0.1), np.zeros(7), np.zeros(7), np.zeros(6))
        t.send(P.STATE_ID, P.encode_state(st))
        f = t.recv(wait_s)
        if f and P.decode_torque(f[1]).seq == seq:
            got += 1
    return got


def controller_answers(
    ctl: Transport, n: int, before: Callable[[int], None] = lambda seq: None
) -> None:
    """Its controller: ``n`` states answered, each with a torque frame of its own seq (and
    ``before(seq)`` called first); a wait of 5 s for one is the arm gone quiet."""
    for _ in range(n):
        f = ctl.recv(5.0)
        assert f is not None, "the arm process went quiet"
        st = P.decode_state(f[1])
        before(st.seq)
        ctl.send(P.TORQUE_ID, P.encode_torque(P.TorqueFrame(st.seq, 1, st.q)))
