"""``meshimp bench controller``: one full update on the phantom, along a real motion.

States come from an in-process MuJoCo closed loop (the probe settling from 30 mm above
the phantom onto it), so the proxy moves as in use. The geometry share is the time of
the task evaluation (closest point + every task quantity) at the same states, timed
right after each update. The garbage collector is frozen and disabled during the timed
loop, as the service loop will run it while ACTIVE.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from control.controller import Gains, JointState, MeshImpedanceController, Setpoint
from control.scene import ROBOT_PATH, Scene, default_scene

DT = 1.0 / 3000.0


def _loop(
    cycles: int,
    ctl: MeshImpedanceController,
    scene: Scene,
    setpoint: Setpoint,
    m: mujoco.MjModel,
    d: mujoco.MjData,
    update: NDArray[np.float64],
    geometry: NDArray[np.float64],
    clock: Callable[[], int],
) -> None:
    for i in range(cycles):
        state = JointState(d.qpos.copy(), d.qvel.copy(), d.qfrc_actuator.copy())
        t = clock()
        cmd = ctl.update(state, setpoint)
        update[i] = clock() - t
        kin = scene.robot.kinematics(state.q, state.dq)
        t = clock()
        scene.task.evaluate_inplace(kin.p, kin.R, None)
        geometry[i] = clock() - t
        if cmd.fault is not None:
            raise RuntimeError(f"controller fault during the benchmark: {cmd.fault}")
        d.ctrl[:] = cmd.tau
        mujoco.mj_step(m, d)


def run(cycles: int = 6000) -> dict[str, Any]:
    scene = default_scene()
    m = mujoco.MjModel.from_xml_path(str(ROBOT_PATH))
    m.opt.timestep = DT
    d = mujoco.MjData(m)
    d.qpos[:] = scene.q_start
    mujoco.mj_forward(m, d)
    gains = Gains(stiffness=np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), q_null=scene.q_start)
    ctl = MeshImpedanceController(scene.robot, scene.task, gains, DT)
    rho_d = np.array([0.0, 0.0, 0.005, 0.0, 0.0])
    setpoint = Setpoint(rho_d, np.zeros(5))
    update = np.empty(cycles)
    geometry = np.empty(cycles)
    clock = time.perf_counter_ns
    # as the service loop runs while ACTIVE (bridge issue): collector frozen and off
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        _loop(cycles, ctl, scene, setpoint, m, d, update, geometry, clock)
    finally:
        gc.enable()
        gc.unfreeze()
    update /= 1e3

    geometry /= 1e3
    return {
        "cycles": cycles,
        "median_us": float(np.median(update)),
        "p99_us": float(np.percentile(update, 99)),
        "geometry_median_us": float(np.median(geometry)),
        "geometry_p99_us": float(np.percentile(geometry, 99)),
        "geometry_share": float(np.median(geometry) / np.median(update)),
    }
