"""The joint friction feed-forward (``control.friction_compensation``): exactly the
model's torque on top of the law's in every compiled step, nothing when off, the
schema's bounds and the build's wiring. Its energy argument: test_controller.py,
``test_passivity_energy_never_grows``."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import Lifecycle, ServiceLoop
from meshimp.build import build_controller
from meshimp.config import path as config_path
from meshimp.control.controller import Gains, JointState, MeshImpedanceLaw, Setpoint
from meshimp.control.modes import CartesianFeedForward
from meshimp.control.scene import Scene, default_scene
from meshimp.control.trajectory import Lissajous
from meshimp.hw_sim.realism import JointModel
from meshimp.run import bridge_limits, gravity_torque
from meshimp.schema import load
from tests.test_config_schema import _file, _refused, _with, minimal  # noqa: F401

DT = 1.0 / 3000.0
K = np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0])
COULOMB = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
VISCOUS = np.array([0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1])
V_SMOOTH = 0.02


@pytest.fixture(scope="module")
def scene() -> Scene:
    return default_scene(height=0.005, tilt_rad=0.02)


def _laws(scene: Scene) -> tuple[MeshImpedanceLaw, MeshImpedanceLaw]:
    """The law without and with the feed-forward, otherwise the same."""
    plain = Gains(stiffness=K, q_null=scene.q_start)
    compensated = dataclasses.replace(
        plain, friction_coulomb=COULOMB, friction_viscous=VISCOUS, friction_v_smooth=V_SMOOTH
    )
    return (
        MeshImpedanceLaw(scene.robot, scene.task, plain, DT),
        MeshImpedanceLaw(scene.robot, scene.task, compensated, DT),
    )


def _model(dq: np.ndarray) -> np.ndarray:
    """tau_f = c tanh(dq / v_smooth) + v dq, joint by joint in Python: math.tanh is the C
    library's, as the kernel's; numpy's vectorized tanh differs from it by an ulp on a
    quarter of the inputs."""
    return np.array(
        [c * math.tanh(x / V_SMOOTH) + v * x for c, v, x in zip(COULOMB, VISCOUS, dq, strict=True)]
    )


def _states(scene: Scene, n: int = 30) -> list[JointState]:
    """Random states near the start, speeds from well inside the tanh's turn to past it."""
    rng = np.random.default_rng(16)
    return [
        JointState(
            scene.q_start + rng.uniform(-0.05, 0.05, 7),
            rng.normal(0.0, 10.0 ** rng.uniform(-3.0, 0.0), 7),
            np.zeros(7),
        )
        for _ in range(n)
    ]


def test_the_mesh_law_adds_exactly_the_friction_model(scene: Scene) -> None:
    plain, compensated = _laws(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    setpoint = Setpoint(rho0 + np.array([0.003, -0.002, -0.004, 0.0, 0.0]), np.zeros(5))
    for state in _states(scene):
        a, b = plain.torque(state, setpoint), compensated.torque(state, setpoint)
        assert a.fault is None and b.fault is None
        assert np.array_equal(b.tau, a.tau + _model(state.dq)), b.tau - a.tau - _model(state.dq)
        assert np.array_equal(a.rho, b.rho)


def test_the_cartesian_law_adds_exactly_the_friction_model(scene: Scene) -> None:
    plain, compensated = _laws(scene)
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    traj = Lissajous(0.03, 0.5, (3.0, 4.0, 4.0), tuple(rho0[:2]), d0=0.0, d_amplitude=0.0)
    k = np.array([2500, 2500, 0, 50, 50, 50.0])
    modes = [CartesianFeedForward(law, k, traj, 2.0, approach=0.5) for law in (plain, compensated)]
    for mode in modes:
        mode.start(0.0, JointState(scene.q_start, np.zeros(7), np.zeros(7)))
    for i, state in enumerate(_states(scene)):
        a, b = (mode.command(0.01 * i, state) for mode in modes)
        assert a.fault is None and b.fault is None
        assert np.array_equal(b.tau, a.tau + _model(state.dq)), b.tau - a.tau - _model(state.dq)


def test_negative_or_non_finite_friction_or_a_zero_smoothing_speed_is_refused() -> None:
    for change, match in [
        ({"friction_coulomb": -COULOMB}, "friction_coulomb must be 7 finite values >= 0"),
        ({"friction_viscous": np.full(7, np.nan)}, "friction_viscous must be 7 finite"),
        ({"friction_coulomb": np.zeros(6)}, "friction_coulomb must be 7"),
        ({"friction_v_smooth": 0.0}, "friction_v_smooth must be > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            Gains(stiffness=K, **change)


FC = "control.friction_compensation"


@pytest.mark.parametrize(
    ("dotted", "value", "match"),
    [
        (f"{FC}.fraction", 1.5, r"^control.friction_compensation.fraction: 1.5 must be <= 1$"),
        (f"{FC}.fraction", -0.1, r"-0.1 must be >= 0"),
        (f"{FC}.coulomb", [0.3] * 6 + [-0.3], r"-0.3 must be >= 0"),
        (f"{FC}.viscous", [0.3] * 6, r"must be a list of 7 numbers"),
        (f"{FC}.v_smooth", 0.0, r"0.0 must be >= 0.002"),
        # one quantum of the wire's velocity (1 mrad/s) would flip the whole Coulomb torque
        (f"{FC}.v_smooth", 0.0005, r"0.0005 must be >= 0.002"),
    ],
)
def test_bad_compensation_is_one_line_naming_the_field(
    tmp_path: Path,
    minimal: dict[str, Any],  # noqa: F811 (the fixture, imported)
    dotted: str,
    value: Any,
    match: str,  # noqa: F811
) -> None:
    good = {"coulomb": [0.3] * 7, "viscous": [0.3] * 7, "fraction": 1.0}
    data = _with(_with(minimal, FC, good), dotted, value)
    error = _refused(_file(tmp_path, data))
    assert all(line.startswith(dotted) for line in error.problems), error.problems
    assert any(re.search(match, line) for line in error.problems), error.problems


def test_the_fraction_has_no_default_a_section_without_it_does_not_start(
    tmp_path: Path,
    minimal: dict[str, Any],  # noqa: F811
) -> None:
    """The fraction is the margin against identified values above the true friction
    (docs/derivations.md, "Joint friction compensation"): no number is right for every
    identification, and 1, the old default, is no margin at all (the passivity edge
    with a perfect identification). A config states it or is refused, in one line."""
    data = _with(minimal, FC, {"coulomb": [0.3] * 7, "viscous": [0.3] * 7})
    error = _refused(_file(tmp_path, data))
    assert len(error.problems) == 1, error.problems
    assert re.fullmatch(rf"{FC}.fraction: missing \(.*passive.*\)", error.problems[0])
    load(_file(tmp_path, _with(data, f"{FC}.fraction", 0.8)))


def _enable_moving(
    tmp_path: Path, data: dict[str, Any], dq: np.ndarray, cycles: int
) -> tuple[ServiceLoop, dict[int, np.ndarray], list[P.TorqueFrame], Any]:
    """The service loop as ``meshimp run`` builds it (bridge limits, the bridge's own
    gravity torque as the first command's reference) for config ``data``, enabled on
    its third state of an arm that moves at ``dq`` from q_start (pushed by hand)
    whatever the torque; returns the loop, q by seq, the torque frames sent enabled
    and the bridge's gravity."""
    # (the loop runs as fast as the test sends, on a shared machine: timing is not tested,
    # neither the update's nor a wait's, which a preempted read would stretch past 3
    # windows of 1/3 ms)
    watchdog = {"overrun_budget": 1.0, "wait_factor": 3000}
    # (the test is the lockstep arm: it sends the next state on the answer)
    lockstep = _with(_with(data, "watchdog", watchdog), "emulator.timing", "lockstep")
    cfg = load(_file(tmp_path, lockstep))
    ctl = build_controller(cfg)
    q0 = np.array(cfg.emulator.q_start)
    ctl.warm_up(q0)
    robot = ctl.law.robot
    ours, arm = InprocTransport.pair()
    gravity = gravity_torque(robot)
    loop = ServiceLoop(
        ours, ctl, cfg.control.rate_hz, bridge_limits(cfg.watchdog, robot), hold_torque=gravity
    )
    loop.configure()
    qs, sent = {}, []
    for i in range(cycles):
        if i == 2:
            loop.enable()
        q = q0 + dq * i / cfg.control.rate_hz
        state = P.ArmState(i % 256, P.STATUS_ENABLED, q, dq, np.zeros(7), np.zeros(6))
        frame = P.encode_state(state)
        qs.setdefault(i % 256, P.decode_state(frame).q)  # (the first 256: as the wire has it)
        arm.send(P.STATE_ID, frame)
        loop.run_cycle()
        while (f := arm.recv(0.0)) is not None:
            frame = P.decode(*f)
            if f[0] == P.TORQUE_ID and frame.flags & P.FLAG_ENABLE:  # type: ignore[union-attr]
                sent.append(frame)
    return loop, qs, sent, gravity


def test_enabling_while_the_arm_moves_brings_the_coulomb_torque_in_at_the_rate_limit(
    tmp_path: Path,
    minimal: dict[str, Any],  # noqa: F811
) -> None:
    """The arm already moving at enable (50 mrad/s a joint, pushed by hand):
    the feed-forward's Coulomb part is its whole 20 Nm (the schema's most) from the
    first ACTIVE cycle. The controller's torque limiter steps the first command from
    the gravity torque (control/limits.py), so the 20 Nm come in at control.tau_rate_max
    over about 60 cycles: no FAULT, the bridge's check (against its own gravity torque,
    then the last command) never trips, every step on the wire is within the rate limit
    (the bridge rounds to the wire's 0.01 Nm within it), and once in, the torque is the
    uncompensated loop's plus exactly the model."""
    dq = np.full(7, 0.05)
    fc = {"coulomb": [20.0] * 7, "viscous": [0.3] * 7, "fraction": 1.0}
    on = _enable_moving(tmp_path, _with(minimal, FC, fc), dq, 600)
    off = _enable_moving(tmp_path, minimal, dq, 600)
    for loop, qs, sent, gravity in (on, off):
        assert loop.state is Lifecycle.ACTIVE and loop.status.faults == 0, loop.status.last_fault
        assert len(sent) >= 590
        step = np.asarray(loop.limits.tau_rate_max) / 3000.0
        tau = np.array([f.tau for f in sent])
        first = tau[0] - gravity(qs[sent[0].seq])
        assert np.all(np.abs(first) <= step + 1e-9), first
        assert np.all(np.abs(np.diff(tau, axis=0)) <= step + 1e-9)
    added = np.array([f.tau for f in on[2]]) - np.array([f.tau for f in off[2]])
    assert np.abs(added[0]).max() <= 2 * 1000.0 / 3000.0 + 1e-9  # one step each from gravity
    assert np.abs(added[55]).max() < 20.0 and np.abs(added[60:62]).max() > 19.0  # ~60 steps
    model = 20.0 * math.tanh(0.05 / 0.01) + 0.3 * 0.05
    np.testing.assert_allclose(added[200:], model, atol=0.011)  # in full, to the rounding


def _torque(tmp_path: Path, data: dict[str, Any], state: JointState) -> np.ndarray:
    ctl = build_controller(load(_file(tmp_path, data)))
    law = ctl.law
    rho0 = law.task.evaluate(*law.robot.dynamics(state.q, np.zeros(7))[:2]).rho
    cmd = law.torque(state, Setpoint(rho0, np.zeros(law.task.dim)))
    assert cmd.fault is None
    return cmd.tau


def test_the_build_scales_the_model_by_the_fraction_and_none_or_zero_adds_nothing(
    tmp_path: Path,
    minimal: dict[str, Any],  # noqa: F811
) -> None:
    scene = default_scene(height=0.01)
    dq = np.random.default_rng(3).normal(0.0, 0.05, 7)
    state = JointState(scene.q_start, dq, np.zeros(7))
    fc = {"coulomb": COULOMB.tolist(), "viscous": VISCOUS.tolist(), "v_smooth": V_SMOOTH}
    off = _torque(tmp_path, minimal, state)
    zero = _torque(tmp_path, _with(minimal, FC, {**fc, "fraction": 0.0}), state)
    half = _torque(tmp_path, _with(minimal, FC, {**fc, "fraction": 0.5}), state)
    assert np.array_equal(zero, off)  # the feed-forward off adds exact zeros
    np.testing.assert_allclose(half - off, 0.5 * _model(dq), rtol=1e-12, atol=1e-13)


def test_the_experiments_compensate_the_emulated_friction_at_their_fraction() -> None:
    """Each experiment that compensates uses the friction its emulator has (the best case
    of an identification), so the two cannot drift apart."""
    joints = JointModel()
    seen = 0
    for name in ("III-A", "III-B1", "III-B2", "III-B3"):
        cfg = yaml.safe_load(config_path(f"experiments/{name}.yaml").read_text())
        fc = cfg["control"].get("friction_compensation")
        if fc is None:
            continue
        seen += 1
        realism = cfg["emulator"]["realism"]
        assert realism == {} or realism.get("joints", {}) == {}, name  # the defaults
        assert fc["coulomb"] == [joints.coulomb] * 7 and fc["viscous"] == [joints.viscous] * 7
        assert 0.0 < fc["fraction"] <= 1.0
    assert seen >= 1
