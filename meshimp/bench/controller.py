"""``meshimp bench controller``: one full update on the phantom, along a real motion.

The update is the law's torque and the controller's torque and rate limits
(``MeshImpedanceLaw.torque``, then ``TorqueLimiter.apply``): what ``Controller.update``
runs for a mode, without the mode's own set-point code.

States come from an in-process MuJoCo closed loop (the probe settling from 30 mm above
the phantom onto it), so the proxy moves as in use. The geometry share is the time of
the task evaluation (closest point + every task quantity) at the same states, timed
right after each update. The garbage collector is frozen and disabled during the timed
loop, as the service loop will run it while ACTIVE.

The reference is the machine itself: a compiled loop of fixed work (no memory, no
branches, no calls), calibrated to the update's median and timed right after each
update in the same loop. Its spread is what the host adds to any code of that length
(interrupts, other tenants of a shared VM); the update's tail beyond it is ours.

A second, shorter pass writes a buffer of twice the L2 cache before each timed call:
the cost of a cycle that finds its code and data evicted, as after the host ran
something else on the core. The reference hardly changes there; the update's rise is
the part of its tail that comes from its memory footprint, not from the host's gap.
"""

from __future__ import annotations

import dataclasses
import gc
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from meshimp.bench import median_p99
from meshimp.bench.reference import calibrate, fixed_work, l2_bytes
from meshimp.control.controller import Gains, JointState, MeshImpedanceLaw, Setpoint
from meshimp.control.limits import TorqueLimiter
from meshimp.control.scene import ROBOT_PATH, Scene, default_scene

DT = 1.0 / 3000.0
COLD_CYCLES = 1000


def _loop(
    cycles: int,
    law: MeshImpedanceLaw,
    limiter: TorqueLimiter,
    scene: Scene,
    setpoint: Setpoint,
    m: mujoco.MjModel,
    d: mujoco.MjData,
    times: NDArray[np.float64],
    n_ref: int,
    clock: Callable[[], int],
    evict: NDArray[np.float64] | None = None,
) -> None:
    """Rows of ``times``: update, task evaluation, fixed-work reference (ns); with
    ``evict``, that buffer is written before each of them."""
    for i in range(cycles):
        state = JointState(d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator.copy())
        if evict is not None:
            evict += 1.0
        t = clock()
        cmd = limiter.apply(law.torque(state, setpoint))
        times[0, i] = clock() - t
        kin = scene.robot.dynamics_views(state.q, state.dq)
        if evict is not None:
            evict += 1.0
        t = clock()
        scene.task.evaluate_inplace(kin.p, kin.R, None)
        times[1, i] = clock() - t
        if evict is not None:
            evict += 1.0
        t = clock()
        fixed_work(n_ref)
        times[2, i] = clock() - t
        if cmd.fault is not None:
            raise RuntimeError(f"controller fault during the benchmark: {cmd.fault}")
        d.ctrl[:] = cmd.tau
        mujoco.mj_step(m, d)


def run(cycles: int = 6000, tracking: bool = False) -> dict[str, Any]:
    """With ``tracking``, the set-point moves (20 mm/s in s1 and s2, accelerating) and
    the tracking feed-forward is on: its share of the update is the difference."""
    scene = default_scene()
    m = mujoco.MjModel.from_xml_path(str(ROBOT_PATH))
    m.opt.timestep = DT
    d = mujoco.MjData(m)
    d.qpos[:] = scene.q_start
    mujoco.mj_forward(m, d)
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    rho_dot = np.zeros(5)
    if tracking:
        gains = dataclasses.replace(
            gains, tracking_window=0.005, tracking_force_max=20.0, tracking_torque_max=5.0
        )
        rho_dot = np.array([0.02, 0.02, 0.0, 0.0, 0.0])
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    limiter = TorqueLimiter.for_law(law)  # the controller's
    rho_d = np.array([0.0, 0.0, 0.005, 0.0, 0.0])
    setpoint = Setpoint(rho_d, rho_dot, None, None, 0.5 * rho_dot)
    clock = time.perf_counter_ns
    # a first pass: warms the caches and gives the length the reference is matched to
    warm = np.empty((3, 500))
    _loop(warm.shape[1], law, limiter, scene, setpoint, m, d, warm, 1, clock)
    n_ref = calibrate(float(np.median(warm[0])), clock)
    mujoco.mj_resetData(m, d)
    d.qpos[:] = scene.q_start
    mujoco.mj_forward(m, d)
    law.reset()
    limiter.reset()
    times = np.empty((3, cycles))
    cold = np.empty((3, min(cycles, COLD_CYCLES)))
    evict = np.zeros(2 * l2_bytes() // 8)
    # as the service loop runs while ACTIVE (bridge issue): collector frozen and off
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        _loop(cycles, law, limiter, scene, setpoint, m, d, times, n_ref, clock)
        _loop(cold.shape[1], law, limiter, scene, setpoint, m, d, cold, n_ref, clock, evict)
    finally:
        gc.enable()
        gc.unfreeze()
    update, geometry, reference = times / 1e3
    cold_update, cold_geometry, cold_reference = cold / 1e3
    return {
        "cycles": cycles,
        "tracking": tracking,
        # (that the timed path computed it: the last cycle's feed-forward, not zero)
        "tracking_active": bool(np.any(law.tracking)),
        **median_p99(update),
        **median_p99(geometry, "geometry_"),
        "geometry_share": float(np.median(geometry) / np.median(update)),
        **median_p99(reference, "reference_"),
        "evict_bytes": evict.nbytes,
        "cold_median_us": float(np.median(cold_update)),
        "geometry_cold_median_us": float(np.median(cold_geometry)),
        "reference_cold_median_us": float(np.median(cold_reference)),
    }
