"""``meshimp run``: the service process (config -> controller -> service loop)."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from meshimp import realtime
from meshimp.bridge.buslock import hold_bus
from meshimp.bridge.ctl import ControlServer
from meshimp.bridge.service import ServiceLoop, WatchdogLimits
from meshimp.bridge.telemetry_writer import TelemetryWriter
from meshimp.bridge.transport import check_link, open_link
from meshimp.bridge.viewer import scene_of
from meshimp.build import build_controller, build_monitors
from meshimp.control.controller import JointState
from meshimp.control.robot import RobotModel
from meshimp.notify import Notifier
from meshimp.schema import ServiceConfig

log = logging.getLogger("meshimp.bridge")


def run_service(
    cfg: ServiceConfig, enable: bool, duration: float | None, telemetry: Sequence[str] = ()
) -> dict[str, Any]:
    """Run until SIGINT/SIGTERM or ``duration`` seconds of arm time; returns the status.
    ``enable``: enable at the arm's first state, however late it comes (a unit started
    with the arm; an operator's ``ctl enable`` expires without a state within
    ``watchdog.enable_timeout``). ``telemetry``: where records go, each a JSON-lines
    file, a Rerun ``.rrd`` file or a Rerun viewer's address.

    Raises:
        BusLockError: another controller holds the bus (its pid named), before anything
            is built, opened or sent.
        TransportError: the bus cannot be reached (a host, a busy port, an interface),
            said before the build, naming the field.
    """
    # One controller per bus, held until everything that sends is closed; and what is
    # wrong with the bus said now, not after the build. The link itself opens after the
    # build: opened now, it would queue the arm's states unread until the loop starts.
    with hold_bus(cfg.bus, "controller"):
        check_link(cfg.bus, "controller")
        return _serve(cfg, enable, duration, telemetry)


def _serve(
    cfg: ServiceConfig, enable: bool, duration: float | None, telemetry: Sequence[str]
) -> dict[str, Any]:
    controller = build_controller(cfg)
    controller.warm_up(np.array(cfg.emulator.q_start))  # compile before any state arrives
    monitors = build_monitors(cfg, controller)
    q0 = np.array(cfg.emulator.q_start)
    for monitor in monitors:  # their first call compiles and allocates too
        monitor.check(JointState(q0, np.zeros_like(q0), np.zeros_like(q0)), 0.0)
    controller.set_extra_damping(0.0)
    # every part opened is closed, in the reverse order, however the run ends: one that
    # refuses (a telemetry file, the control socket in use) leaves nothing open behind it
    with contextlib.ExitStack() as opened:
        link = open_link(cfg.bus, "controller", cfg.realtime.busy_poll)
        opened.callback(link.close)  # (the loop's shutdown closes it first once there)
        writer = None
        if telemetry:
            law = controller.law
            writer = TelemetryWriter(telemetry, cfg.telemetry_queue, scene_of(law.robot, law.task))
            opened.callback(writer.close)
        ring = None if writer is None else writer.ring
        robot = controller.law.robot
        if cfg.lockstep_emulator:
            log.info("the arm is the lockstep emulator (emulator.timing): no rate check")
        loop = ServiceLoop(
            link,
            controller,
            cfg.control.rate_hz,
            bridge_limits(cfg.watchdog, robot),
            ring,
            monitors,
            hold_torque=gravity_torque(robot),
            check_rate=not cfg.lockstep_emulator,
        )
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        if cfg.control_socket is not None:
            server = ControlServer(cfg.control_socket, loop.snapshot)
            opened.callback(server.close)
            loop.requests = server.requests
        notifier = Notifier()  # systemd's Type=notify and WatchdogSec (no-op without systemd)
        opened.callback(notifier.close)
        opened.callback(loop.shutdown)  # (brake request and link closed, whatever ended it)
        opened.callback(notifier.stopping)
        loop.configure()
        realtime.apply(cfg.realtime)
        if writer is not None and cfg.realtime.cpus is not None:
            writer.keep_off(cfg.realtime.cpus)
        with realtime.cpu_latency(cfg.realtime.cpu_latency_us):
            if enable:
                loop.enable(wait_for_arm=True)
            state, reason = loop.state, loop.status.last_fault
            notifier.ready(_status_line(loop))  # INACTIVE, the link open: reading states
            while not stop.is_set() and (duration is None or loop.arm_time < duration):
                loop.run_cycle()
                # from this thread, after a completed cycle: a hung loop stops petting
                notifier.pet()
                if loop.state is not state or loop.status.last_fault is not reason:
                    news = loop.status.last_fault is not reason
                    state, reason = loop.state, loop.status.last_fault
                    notifier.status(_status_line(loop, news))
    return loop.snapshot()


def bridge_limits(limits: WatchdogLimits, robot: RobotModel) -> WatchdogLimits:
    """The watchdog section with the bridge's absolute clamp: the config's, else the
    robot model's joint torque limits (within the frame's range)."""
    if limits.tau_max is not None:
        return limits
    tau_max = tuple(min(float(t), 327.0) for t in robot.tau_max)
    return WatchdogLimits.model_validate({**limits.model_dump(), "tau_max": tau_max})


def gravity_torque(robot: RobotModel) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """``q -> g(q)`` on pinocchio data of its own: the bridge's reference for a first
    ACTIVE command, computed apart from the controller's (which it checks)."""
    model = robot.model
    data = model.createData()

    def gravity(q: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(pin.computeGeneralizedGravity(model, data, q))

    return gravity


def _status_line(loop: ServiceLoop, news: bool = False) -> str:
    """systemd's STATUS= (``systemctl status``): the lifecycle state, with the fault's
    reason, or with a reason that is ``news`` without one (an enable request that
    expired: ``inactive: enable request expired: ...``)."""
    if news or loop.state.value == "fault":
        return f"{loop.state.value}: {loop.status.last_fault}"
    return loop.state.value
