"""``meshimp run`` in this process (``run_service``, the real controller and loop) against
a fake arm on the other end of a real UDP link, in a thread: when enable happens."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from meshimp.bridge import ctl
from meshimp.bridge import protocol as P
from meshimp.bridge.transport import Transport, open_link
from meshimp.run import run_service
from meshimp.schema import ServiceConfig, load
from tests.test_hil import config  # noqa: F401 - the fixture
from tests.test_notify import Manager

EXPIRED = (
    "enable request expired: no state from the arm within 0.01 s of it "
    "(watchdog.enable_timeout); nothing was sent, the service stays inactive"
)


class Arm(threading.Thread):
    """The arm: once the link is up, ``before(arm)`` (the arm still silent), then states
    in lockstep from braked drives, which enable on the enable command, until the
    service stops answering."""

    def __init__(self, cfg: ServiceConfig, before: Callable[[Arm], None]) -> None:
        super().__init__(daemon=True)
        self.link: Transport = open_link(cfg.bus, "arm")
        self.q = np.array(cfg.emulator.q_start)
        self.before = before
        self.commands: list[int] = []  # Lifecycle commands received
        self.enabled = 0  # torque frames with the enable flag
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            assert self.link.connect(60.0), "no UDP session with the service"  # type: ignore[attr-defined]
            self.before(self)
            self._states()
        except BaseException as exc:  # (reported by the test, not lost in the thread)
            self.error = exc
        finally:
            self.link.close()

    def _states(self) -> None:
        status = P.STATUS_BRAKED
        for seq in range(100_000):
            zero = np.zeros(7)
            st = P.ArmState(seq % 256, status | P.STATUS_FT_VALID, self.q, zero, zero, np.zeros(6))
            self.link.send(P.STATE_ID, P.encode_state(st))
            end = time.monotonic() + 1.0
            while (frame := self.link.recv(max(end - time.monotonic(), 0.0))) is not None:
                msg = P.decode(*frame)
                if frame[0] == P.LIFECYCLE_ID:
                    self.commands.append(msg[0])  # type: ignore[index]
                    if msg[0] == P.CMD_ENABLE:  # type: ignore[index]
                        status = P.STATUS_ENABLED
                elif frame[0] == P.TORQUE_ID:
                    self.enabled += bool(msg.flags & P.FLAG_ENABLE)  # type: ignore[union-attr]
                    break
            else:
                return  # the service has stopped


@pytest.fixture()
def service(config: Path, tmp_path: Path) -> Iterator[Callable[..., dict[str, Any]]]:  # noqa: F811
    """``run_service`` on the HIL config (enable_timeout 0.01 s) for 0.05 s of arm time,
    with an arm that runs ``before`` first; the signal handlers it sets restored."""
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    cfg = load(
        config,
        {"watchdog": {"enable_timeout": 0.01}, "control_socket": str(tmp_path / "ctl.sock")},
    )

    def run(enable: bool, before: Callable[[Arm], None]) -> dict[str, Any]:
        arm = Arm(cfg, before)
        arm.start()
        status = run_service(cfg, enable, 0.05)
        arm.join(10.0)
        if arm.error is not None:
            raise arm.error
        status["arm"] = arm
        return status

    yield run
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


def test_run_enable_enables_an_arm_that_starts_sending_late(
    service: Callable[..., dict[str, Any]],
) -> None:
    """``meshimp run --enable`` for a unit started with the arm: the first state comes
    long after enable_timeout from the service's start, and still gets the handshake."""
    status = service(True, lambda arm: time.sleep(0.2))
    arm = status["arm"]
    assert arm.commands[:1] == [P.CMD_ENABLE] and arm.enabled > 0, status
    assert status["faults"] == 0 and status["last_fault"] is None


def test_ctl_enable_to_a_silent_arm_expires_and_says_so(
    service: Callable[..., dict[str, Any]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The operator's enable while the arm sends nothing: the control socket's status
    and systemd's STATUS= give the reason, and the arm that then appears is not enabled."""
    manager = Manager(str(tmp_path / "notify"))
    monkeypatch.setenv("NOTIFY_SOCKET", manager.address)
    seen: dict[str, Any] = {}

    def enable_while_silent(arm: Arm) -> None:
        sock = tmp_path / "ctl.sock"
        seen["enable"] = ctl.send(sock, {"cmd": "enable"})
        end = time.monotonic() + 10.0
        while (
            time.monotonic() < end and not ctl.send(sock, {"cmd": "status"})["status"]["last_fault"]
        ):
            time.sleep(0.01)
        seen["status"] = ctl.send(sock, {"cmd": "status"})["status"]

    try:
        status = service(False, enable_while_silent)
        manager.read(until=time.monotonic() + 0.2)
    finally:
        manager.sock.close()
    assert seen["enable"] == {"ok": True, "state": "inactive"}
    assert seen["status"]["state"] == "inactive" and seen["status"]["last_fault"] == EXPIRED
    arm = status["arm"]
    assert P.CMD_ENABLE not in arm.commands and arm.enabled == 0
    assert status["faults"] == 0 and status["last_fault"] == EXPIRED
    lines = [line for _, msg in manager.log for line in msg.splitlines()]
    assert f"STATUS=inactive: {EXPIRED}" in lines, lines
