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
