"""``meshimp sim``: the emulator process, speaking the bridge protocol from the arm's side."""

from __future__ import annotations

import gc
import json
import signal
import threading
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from meshimp.bridge.buslock import hold_bus
from meshimp.bridge.transport import open_link
from meshimp.geometry.io import create
from meshimp.hw_sim.emulator import Emulator, EmulatorConfig, EmulatorModelError
from meshimp.schema import ConfigError, ServiceConfig


def emulator_config(cfg: ServiceConfig) -> EmulatorConfig:
    """The emulator's settings: its config section by name, with the fields it shares
    with the service (the arm's model, the rate, where the phantom lies, and as the
    drives' torque limits the bridge's, the watchdog section's ``tau_rate_max`` and
    ``tau_max``).

    Raises:
        ConfigError: a drive watchdog ``emulator.t_wd`` shorter than one period of
            ``control.rate_hz`` (it would trip after every cycle).
    """
    try:
        return EmulatorConfig(
            robot=cfg.robot.model,
            rate_hz=cfg.control.rate_hz,
            phantom_position=cfg.surface.position,
            drive_limits=cfg.watchdog,
            **dict(cfg.emulator),
        )
    except ValidationError as exc:  # the section was valid: what it and the rest imply
        raise ConfigError("; ".join(f"emulator.{e['msg']}" for e in exc.errors())) from None


def _limits_within_the_model(cfg: ServiceConfig) -> None:
    """The drives' ``tau_max`` is the bridge's (``emulator_config``): refused above the
    model's effort limits as ``meshimp run`` refuses it (``meshimp.build``'s check),
    where the drives would take what the joint cannot and MuJoCo would clip it unsaid.

    Raises:
        ConfigError: a joint's ``watchdog.tau_max`` above its limit (a line each), or a
            robot model the controller's robot cannot read.
    """
    if cfg.watchdog.tau_max is None:
        return  # the model's own limits: nothing to compare (and no pinocchio to load)
    from meshimp.build import above_the_model, robot_of

    if problems := above_the_model(cfg.watchdog, robot_of(cfg)):
        raise ConfigError(problems)


def run_emulator(cfg: ServiceConfig, duration: float | None, truth: Path | None) -> dict[str, Any]:
    """Run the arm side (local and peer swapped) until a signal or ``duration``.

    Raises:
        ConfigError: what ``emulator_config`` refuses, a robot model the emulator cannot
            run, a ``watchdog.tau_max`` above the model's limits.
        BusLockError: another emulator holds the bus's arm lock (``hold_bus``).
    """
    emu_cfg = emulator_config(cfg)
    _limits_within_the_model(cfg)
    with hold_bus(cfg.bus, "arm"):  # (two arms on one bus: two states a seq)
        return _emulate(cfg, emu_cfg, duration, truth)


def _emulate(
    cfg: ServiceConfig, emu_cfg: EmulatorConfig, duration: float | None, truth: Path | None
) -> dict[str, Any]:
    link = open_link(cfg.bus, "arm")
    try:
        emu = Emulator(emu_cfg, link)
    except EmulatorModelError as exc:
        link.close()
        raise ConfigError(f"robot.model: {exc}") from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    steps = None if duration is None else int(duration * cfg.control.rate_hz)
    # as on the service side: no collector pauses in the loop (the ground-truth record
    # grows by a few objects a cycle, and a full collection over it takes tens of ms,
    # which in realtime timing trips the drive watchdog); nothing per cycle is cyclic
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        while not stop.is_set() and (steps is None or emu.seq < steps):
            emu.step()
    finally:
        gc.enable()
        gc.unfreeze()
    link.close()
    if truth is not None:
        with create(truth) as fh:
            json.dump(vars(emu.truth), fh)
    return emu.summary()
