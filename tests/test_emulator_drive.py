"""The emulated drives' own torque check: a torque frame that steps a joint further
than the rate limit a period from the torque the drive applies (the gravity it holds,
for the first command after the brakes release), or exceeds the torque limit, faults
the drive as a scripted drive fault does (drives off, brakes on, a reset clears it),
the joint and the values in the summary."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from meshimp.bridge import protocol as P
from meshimp.bridge.service import WatchdogLimits
from meshimp.config import path
from meshimp.control.robot import RobotModel
from meshimp.hw_sim import emulator as E
from meshimp.run import gravity_torque
from meshimp.schema import validate
from meshimp.sim import emulator_config
from tests.test_emulator_realism import Queue

ROBOT = path("robots/miro.xml")
STEP = 1000.0 / 3000.0  # Nm a cycle at the default 1000 Nm/s


def _emulator(**kw: Any) -> tuple[E.Emulator, Queue]:
    cfg = E.EmulatorConfig(
        robot=ROBOT, rate_hz=3000.0, phantom_position=(0.55, 0.0, 0.0), wait_s=1e-4, **kw
    )
    link = Queue()
    return E.Emulator(cfg, link), link


def _enable(emu: E.Emulator, link: Queue) -> None:
    link.inbox.append((P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, P.CMD_ENABLE, 1, 0)))
    emu.step()
    assert emu.enabled and not emu.braked


def _command(emu: E.Emulator, link: Queue, tau: np.ndarray) -> None:
    """One cycle answered with ``tau`` (as the wire carries it: on its 0.01 Nm grid)."""
    link.inbox.append(
        (P.TORQUE_ID, P.encode_torque(P.TorqueFrame(emu.seq % 256, P.FLAG_ENABLE, tau)))
    )
    emu.step()


def _on_grid_near(tau: np.ndarray) -> np.ndarray:
    """The wire's value nearest ``tau`` (within half a quantum)."""
    return np.rint(tau / P.TAU_QUANTUM) * P.TAU_QUANTUM


def test_a_ramp_at_the_rate_limit_from_the_gravity_is_applied() -> None:
    """The first command within a step of the bridge's reference (pinocchio's gravity
    at the state's pose), then steps of 0.33 Nm (the grid's largest within 0.3333) on
    every joint: all applied, no fault."""
    emu, link = _emulator()
    _enable(emu, link)
    gravity = gravity_torque(RobotModel(ROBOT))
    tau = _on_grid_near(gravity(emu.d.qpos.copy()))
    for _ in range(30):
        _command(emu, link, tau)
        assert emu.drive_fault == 0, emu.drive_fault_reason
        np.testing.assert_array_equal(
            emu.tau, P.decode_torque(P.encode_torque(P.TorqueFrame(0, P.FLAG_ENABLE, tau))).tau
        )
        tau = tau + 0.33
    assert emu.enabled and not emu.braked and emu.summary()["drive_fault_reason"] is None


def _faulted(emu: E.Emulator, *words: str) -> None:
    assert emu.drive_fault == E.TORQUE_FAULT
    assert not emu.enabled and emu.braked
    assert emu.status() & P.STATUS_DRIVE_FAULT and not emu.status() & P.STATUS_ENABLED
    summary = emu.summary()
    assert summary["drive_fault"] == E.TORQUE_FAULT
    for w in words:
        assert w in summary["drive_fault_reason"], summary["drive_fault_reason"]


def test_a_step_beyond_the_rate_limit_faults_the_drive_and_is_not_applied() -> None:
    emu, link = _emulator()
    _enable(emu, link)
    tau = _on_grid_near(emu.tau)
    _command(emu, link, tau)
    applied = emu.tau.copy()
    jump = tau.copy()
    jump[3] += 0.34  # a quantum more than the limit allows
    _command(emu, link, jump)
    _faulted(
        emu,
        "joint 4:",
        f"{jump[3]:.6g} Nm",
        "steps 0.34 Nm",
        f"{applied[3]:.6g} Nm",
        "beyond 0.333333 Nm a cycle (1000 Nm/s) over 1",
    )
    np.testing.assert_array_equal(emu.tau, applied)  # the drive never applied it


def _taken_or_faulted(emu: E.Emulator, ok: bool, *reason: str) -> None:
    """The drives took the command (``ok``) or faulted with a reason naming ``reason``."""
    if ok:
        assert emu.drive_fault == 0 and emu.enabled, emu.drive_fault_reason
    else:
        _faulted(emu, *reason)


def test_across_a_state_not_answered_the_step_may_be_a_period_longer() -> None:
    """State 2 goes unanswered (lost, or its answer late): the answer to state 3 may be
    two periods' worth (0.66 Nm) from the torque applied, not more (0.67 Nm faults)."""
    for jump, ok in ((0.66, True), (0.67, False)):
        emu, link = _emulator(t_wd=0.01)
        _enable(emu, link)
        tau = _on_grid_near(emu.tau)
        _command(emu, link, tau)
        missed = emu.missed
        emu.step()  # no answer: the drives keep applying tau
        assert emu.missed == missed + 1 and emu.enabled
        tau[5] += jump
        _command(emu, link, tau)
        _taken_or_faulted(emu, ok, "joint 6:", "steps 0.67 Nm", "(1000 Nm/s) over 2")


def test_across_the_first_enabled_state_unanswered_the_first_step_is_a_period_longer() -> None:
    """The first enabled state's answer lost: the answer to the second may be two
    periods' worth from the gravity held (the controller's first command stepped from
    it, its second from that), not more."""
    for jump, ok in ((0.66, True), (0.67, False)):
        emu, link = _emulator(t_wd=0.01)
        _enable(emu, link)  # (the state sent in this cycle went out braked)
        emu.step()  # the first enabled state, unanswered
        tau = emu.tau.copy()
        tau[2] += jump
        _command(emu, link, tau)
        _taken_or_faulted(emu, ok, "joint 3:", "from the hold torque (gravity)", "over 2")


def test_the_first_command_steps_from_the_gravity_the_drive_holds() -> None:
    """Released, the drives hold the gravity; a first command of zeros steps joint 2 by
    its whole gravity torque (20.6 Nm at q_start): a fault naming the hold torque."""
    emu, link = _emulator()
    _enable(emu, link)
    g2 = emu.tau[1]
    assert abs(g2) > 20.0
    _command(emu, link, np.zeros(P.N_JOINTS))
    _faulted(emu, "joint 2:", "from the hold torque (gravity)", f"{g2:.6g} Nm")


def test_a_torque_beyond_the_drives_limit_faults_it() -> None:
    """A limit of 20 Nm below joint 2's gravity: the first command, the gravity itself
    (no step), is beyond it."""
    emu, link = _emulator(drive_limits=WatchdogLimits(tau_max=(20.0,) * 7))
    _enable(emu, link)
    _command(emu, link, _on_grid_near(emu.tau))
    _faulted(emu, "joint 2:", "beyond its limit 20 Nm")


def test_after_a_reset_the_drive_enables_and_holds_again() -> None:
    """The same latched fault as a scripted one: a reset clears it (the reason stays in
    the summary) and enable releases the brakes onto the gravity again."""
    emu, link = _emulator()
    _enable(emu, link)
    _command(emu, link, np.zeros(P.N_JOINTS))
    assert emu.drive_fault == E.TORQUE_FAULT
    link.inbox.append((P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, P.CMD_ENABLE, 1, 0)))
    emu.step()
    assert emu.braked  # refused while faulted
    link.inbox.append((P.LIFECYCLE_ID, P.encode_small(P.LIFECYCLE_ID, P.CMD_RESET, 0, 0)))
    emu.step()
    _enable(emu, link)
    _command(emu, link, _on_grid_near(emu.tau))
    assert emu.drive_fault == 0 and emu.enabled and "joint 2" in emu.summary()["drive_fault_reason"]


def test_the_drives_limits_are_the_bridges_and_are_checked() -> None:
    base = {
        "robot": {"model": str(ROBOT)},
        "surface": {"mesh": str(path("phantoms/torso.obj"))},
        "bus": {"transport": "inproc"},
    }
    emu_cfg = emulator_config(validate(base))
    assert emu_cfg.drive_limits == WatchdogLimits()
    # a bench clamp of 50 Nm, at most the model's limits (above them the build refuses it)
    bench = [50.0] * 4 + [30.0, 30.0, 20.0]
    watchdog = {"tau_rate_max": [2000.0] * 7, "tau_rate_reason": "bench", "tau_max": bench}
    emu_cfg = emulator_config(validate({**base, "watchdog": watchdog}))
    assert emu_cfg.drive_limits.tau_rate_max == (2000.0,) * 7
    assert emu_cfg.drive_limits.tau_max == tuple(bench)
    with pytest.raises(ValidationError) as exc:
        _emulator(drive_limits=WatchdogLimits(tau_rate_max=(1000.0,) * 6 + (29.0,)))
    (err,) = exc.value.errors()
    assert err["msg"] == (
        "drive_limits.tau_rate_max: [1000.0, 1000.0, 1000.0, 1000.0, 1000.0, 1000.0, 29.0] "
        "is below one torque quantum (0.01 Nm) a cycle at 3000 Hz at joint index(es) [6]: "
        "the torque on the wire could never change; allowed: >= 30 Nm/s on every joint"
    )
