"""Real-time hygiene of the loop, measured: what one ACTIVE cycle allocates, that the
heap does not grow, and that the collector never runs while ACTIVE."""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.control.controller import Gains, MeshImpedanceLaw
from meshimp.control.modes import Controller, HandsOn
from meshimp.control.scene import Scene, default_scene
from meshimp.run import gravity_torque


def _controller(scene: Scene) -> Controller:
    """Hands-on at d = -3 mm, 3 kHz, warmed up as the service warms it."""
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, 1 / 3000)
    controller = Controller(law, {"hands_on": HandsOn(law, gains.stiffness, -0.003)}, "hands_on")
    controller.warm_up(scene.q_start)
    return controller


def _enabled_loop(scene: Scene, controller: Controller) -> tuple[ServiceLoop, InprocTransport]:
    """The service loop on ``controller``, enabled, and the arm's end of its link."""
    ours, arm = InprocTransport.pair()
    # the budget is not under test here (docs/benchmarks.md: this VM's tails)
    loop = ServiceLoop(
        ours,
        controller,
        3000.0,
        WatchdogLimits(overrun_budget=0.01),
        hold_torque=gravity_torque(scene.robot),  # as meshimp run wires it
    )
    loop.configure()
    loop.enable(wait_for_arm=True)  # the frames are built after it
    return loop, arm


def test_an_active_cycle_allocates_little_leaks_nothing_and_never_collects() -> None:
    scene = default_scene(height=0.005, tilt_rad=0.0)
    loop, arm = _enabled_loop(scene, _controller(scene))
    rng = np.random.default_rng(0)
    frames = [
        P.encode_state(
            P.ArmState(
                k % 256,
                P.STATUS_ENABLED,
                scene.q_start + rng.normal(0, 1e-3, 7),
                np.zeros(7),
                np.zeros(7),
                np.zeros(6),
            )
        )
        for k in range(5000)
    ]

    def cycle(k: int) -> None:
        arm.send(P.STATE_ID, frames[k])
        loop.run_cycle()
        while arm.recv(0.0) is not None:
            pass

    for k in range(1000):  # into ACTIVE, caches and free lists warm
        cycle(k)
    assert loop.state is Lifecycle.ACTIVE and not gc.isenabled(), loop.status.last_fault
    collections = sum(s["collections"] for s in gc.get_stats())
    tracemalloc.start()
    try:
        transient = np.zeros(3000)
        for k in range(1000, 2000):  # traced from here: free lists fill, then the base
            cycle(k)
        base = tracemalloc.get_traced_memory()[0]
        for i, k in enumerate(range(2000, 5000)):
            before = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            cycle(k)
            transient[i] = tracemalloc.get_traced_memory()[1] - before
        grown = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    assert sum(s["collections"] for s in gc.get_stats()) == collections  # none while ACTIVE
    peak, median = transient.max(), np.median(transient)
    print(f"\nper cycle: at most {peak:.0f} B live (median {median:.0f} B), heap {grown:+d} B")
    assert peak < 16_384  # small arrays and frames, nothing big
    assert grown < 4_096  # no per-cycle growth: 3000 cycles leave (almost) nothing
    loop.shutdown()


def _kernel_signatures() -> dict[str, int]:
    """Compiled signatures of every numba kernel in the control and geometry packages."""
    import importlib
    import pkgutil

    import numba.core.registry

    import meshimp.control
    import meshimp.geometry

    found = {}
    for pkg in (meshimp.control, meshimp.geometry):
        for info in pkgutil.iter_modules(pkg.__path__, pkg.__name__ + "."):
            module = importlib.import_module(info.name)
            for name, obj in vars(module).items():
                if isinstance(obj, numba.core.registry.CPUDispatcher):
                    found[f"{obj.py_func.__module__}.{name}"] = len(obj.signatures)
    return found


def test_warm_up_compiles_every_kernel_the_loop_runs() -> None:
    """After ``Controller.warm_up`` the loop's cycles compile nothing: a kernel compiled
    on first use would stall the first ACTIVE cycles (seconds on a fresh install, minutes
    in the vcan tests' emulated guest, whose numba cache the host fills by warm_up)."""
    scene = default_scene(height=0.005, tilt_rad=0.0)
    controller = _controller(scene)
    before = _kernel_signatures()
    loop, arm = _enabled_loop(scene, controller)
    for k in range(20):
        arm.send(
            P.STATE_ID,
            P.encode_state(
                P.ArmState(
                    k, P.STATUS_ENABLED, scene.q_start, np.zeros(7), np.zeros(7), np.zeros(6)
                )
            ),
        )
        loop.run_cycle()
    assert loop.state is Lifecycle.ACTIVE, loop.status.last_fault
    loop.disable()
    after = _kernel_signatures()
    assert after == before, {k: (before.get(k), v) for k, v in after.items() if before.get(k) != v}
