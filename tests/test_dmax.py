"""The distance limit d_max in closed loop: the seed's III-A (eq. 23 in s and d), whose
d set-point swings far beyond d_max, with the MuJoCo emulator (its compliant phantom
and friction) and the service loop with the real controller, in one process over the
in-process transport (docs/derivations.md, "Beyond d_max")."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import Lifecycle, ServiceLoop
from meshimp.build import build_controller
from meshimp.config import path as data_path
from meshimp.control.controller import JointState, TorqueCommand
from meshimp.control.modes import Controller
from meshimp.hw_sim.emulator import Emulator
from meshimp.schema import validate
from meshimp.sim import emulator_config
from tests.services import riding_out_stalls

CONTACT_N = 0.2  # N: the demo's threshold for "in contact"
SETTLE_S = 3.0  # s: the landing and the mode's approach, not scored (as the demo)


def seed_iii_a(**trajectory: float) -> dict[str, Any]:
    """A service config running the seed's III-A: eq. (23) in s and d (A = A_d = 45 mm,
    omega0 = 0.12 1/s, (3, 4, 4)), Table I's gains, on the bundled phantom, lockstep."""
    return {
        "robot": {"model": str(data_path("robots/miro.xml"))},
        "surface": {"mesh": str(data_path("phantoms/torso.obj")), "position": [0.55, 0.0, 0.0]},
        "control": {
            "rate_hz": 3000,
            "stiffness": [2500, 2500, 1000, 50, 50],
            "modes": {
                "autonomous": {
                    "trajectory": {
                        "type": "lissajous",
                        "amplitude": 0.045,
                        "omega0": 0.12,
                        "d0": 0.0,
                        "d_amplitude": 0.045,
                        **trajectory,
                    }
                }
            },
        },
        "bus": {"transport": "inproc"},
        "watchdog": {"missed_cycles": 3, "wait_factor": 300, "overrun_budget": 0.05},
        "emulator": {"timing": "lockstep", "wait_s": 0.1, "t_wd": 0.01},
    }


class Recorder:
    """The controller as the service calls it, keeping what each cycle commanded."""

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self.t: list[float] = []
        self.rho: list[NDArray[np.float64]] = []
        self.rho_d: list[NDArray[np.float64]] = []

    def restart(self) -> None:
        self.controller.restart()

    def update(self, state: JointState, t: float) -> TorqueCommand:
        cmd = self.controller.update(state, t)
        if cmd.fault is None:
            self.t.append(t)
            self.rho.append(cmd.rho)
            self.rho_d.append(cmd.rho_d)
        return cmd


class ArmEnd(InprocTransport):
    """The emulator's end: each state it sends is answered at once by one cycle of the
    service loop, so the two run in one thread, in lockstep, deterministically."""

    loop: ServiceLoop

    def _send_raw(self, frame_id: int, payload: bytes) -> None:
        super()._send_raw(frame_id, payload)
        if frame_id == P.STATE_ID:
            self.loop.run_cycle()


class Run(NamedTuple):
    t: NDArray[np.float64]  # (N,) s, the service's clock
    rho: NDArray[np.float64]  # (N, m) measured task coordinates
    rho_d: NDArray[np.float64]  # (N, m) the set-point the law used (d clamped)
    truth_t: NDArray[np.float64]
    contact_force: NDArray[np.float64]  # N, the emulator's phantom on the tip
    d_max: float
    faults: int


def closed_loop(cfg_data: dict[str, Any], seconds: float) -> Run:
    """Emulator and service loop (the config's controller, as ``meshimp run`` builds
    it) for ``seconds`` of arm time. With the waits that ride out a stall of this
    process (``tests.services.RIDE_OUT_S``): the service's clock runs on while it is not
    scheduled between two states, and counts that as misses."""
    cfg = validate(riding_out_stalls(cfg_data))
    controller = build_controller(cfg)
    q0 = np.array(cfg.emulator.q_start)
    controller.warm_up(q0)
    recorder = Recorder(controller)
    ours, theirs = InprocTransport.pair()
    arm = ArmEnd(theirs._inbox, theirs._outbox)
    robot = controller.law.robot
    # the bridge's torque-rate check takes the first command from g(q), as in the service
    gravity = lambda q: robot.dynamics(q, 0 * q).g  # noqa: E731
    arm.loop = ServiceLoop(ours, recorder, cfg.control.rate_hz, cfg.watchdog, hold_torque=gravity)
    loop = arm.loop
    emu = Emulator(emulator_config(cfg), arm)
    loop.configure()
    loop.enable()
    for _ in range(int(round(seconds * cfg.control.rate_hz))):
        emu.step()
        assert loop.state is not Lifecycle.FAULT, loop.snapshot()
    return Run(
        np.array(recorder.t),
        np.array(recorder.rho),
        np.array(recorder.rho_d),
        np.array(emu.truth.t),
        np.array(emu.truth.contact_force),
        controller.law.d_max,
        int(loop.snapshot()["faults"]),
    )


def scores(run: Run, settle: float = SETTLE_S) -> dict[str, float]:
    """III-A's numbers: s RMSE, d RMSE where d_d > 0 (against the clamped set-point the
    law used), d's peak, and contact losses (the demo's definition)."""
    scan = run.t > settle
    err = (run.rho - run.rho_d)[scan]
    lifted = run.rho_d[scan, 2] > 0.0
    f = run.contact_force[(run.truth_t > settle) & (run.truth_t <= run.t[-1])]
    touching = f > CONTACT_N
    return {
        "rmse_s1_mm": float(np.sqrt(np.mean(err[:, 0] ** 2)) * 1e3),
        "rmse_s2_mm": float(np.sqrt(np.mean(err[:, 1] ** 2)) * 1e3),
        "rmse_d_mm": float(np.sqrt(np.mean(err[lifted, 2] ** 2)) * 1e3),
        "d_peak_mm": float(run.rho[scan, 2].max() * 1e3),
        "d_max_mm": run.d_max * 1e3,
        "contact_loss_events": int(np.sum(touching[:-1] & ~touching[1:])),
    }


def _law_and_state(d_margin: float | None = None):  # type: ignore[no-untyped-def]
    from meshimp.control.controller import Gains, MeshImpedanceLaw
    from meshimp.control.scene import default_scene

    scene = default_scene(height=0.005, tilt_rad=0.05)
    margin = {} if d_margin is None else {"d_margin": d_margin}
    gains = Gains(stiffness=np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0]), **margin)
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, 1.0 / 3000.0)
    dq = np.linspace(-0.2, 0.3, 7)
    return law, JointState(scene.q_start, dq, np.zeros(7))


def test_a_clamped_distance_set_point_has_zero_rate() -> None:
    """Beyond the clamp the set-point stands still: its rate is the clamped
    trajectory's derivative (0), whatever rate the mode gave, on both sides; inside
    the clamp the rate is the mode's."""
    from meshimp.control.controller import Setpoint

    law, state = _law_and_state()
    limit = law.d_max - law.gains.d_margin
    assert 0.0 < limit < law.d_max
    rho_d = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    rate = np.array([0.01, -0.02, 0.0216, 0.0, 0.0])
    for d_d, expected in ((0.045, limit), (-0.045, -limit)):
        rho_d[2] = d_d
        moving = law.torque(state, Setpoint(rho_d.copy(), rate.copy()))
        assert moving.rho_d[2] == expected
        assert law.buffers.setpoint[1, 2] == 0.0 and law.buffers.setpoint[1, 0] == 0.01
        still = law.torque(state, Setpoint(rho_d.copy(), rate * np.array([1, 1, 0, 1, 1])))
        assert np.array_equal(moving.tau, still.tau)
    rho_d[2] = 0.5 * limit
    law.torque(state, Setpoint(rho_d.copy(), rate.copy()))
    assert law.buffers.setpoint[1, 2] == 0.0216 and law.buffers.setpoint[0, 2] == 0.5 * limit


def test_iii_a_holds_d_within_d_max_and_s_tracks_while_d_is_clamped() -> None:
    """The seed's III-A (eq. 23: d_d = 45 mm sin(4 omega0 t), far beyond d_max = 12.25 mm
    on the phantom) for one period of d after the landing: d never more than 2 mm past
    d_max, s tracked while the set-point is clamped, no fault."""
    run = closed_loop(seed_iii_a(), SETTLE_S + 2 * np.pi / (4 * 0.12))
    scan = run.t > SETTLE_S
    d = run.rho[scan, 2]
    assert d.max() < run.d_max + 2e-3, f"d peak {d.max() * 1e3:.2f} mm"
    assert run.faults == 0
    clamped = scan & (np.abs(run.rho_d[:, 2]) >= np.abs(run.rho_d[:, 2]).max() - 1e-12)
    assert clamped.sum() > 0.2 * scan.sum()  # (the clamp is at work a good part of it)
    err = run.rho[clamped, :2] - run.rho_d[clamped, :2]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    assert np.all(rmse < 2e-3), f"s RMSE while clamped {rmse * 1e3} mm"


def test_a_margin_not_inside_d_max_is_one_clear_config_error() -> None:
    from meshimp.schema import ConfigError

    data = seed_iii_a()
    data["control"]["d_margin"] = 0.02  # the phantom's d_max is 12.25 mm
    try:
        build_controller(validate(data))
    except ConfigError as exc:
        message = str(exc)
    else:
        raise AssertionError("a d_margin beyond d_max was taken")
    assert message.startswith("control.d_margin 0.02 m must be below the surface's d_max 0.01224")
    assert "\n" not in message


# -- the constant distance set-points against the clamp (issue 16) ---------------------

D_MARGIN_NEAR = 0.012  # the phantom's d_max is 12.25 mm: the clamp at +-0.25 mm


def _near_margin(mode: str, settings: dict[str, Any]) -> dict[str, Any]:
    data = seed_iii_a()
    data["control"]["d_margin"] = D_MARGIN_NEAR
    data["control"]["modes"] = {mode: settings}
    return data


def _refusal(data: dict[str, Any]) -> str:
    from meshimp.schema import ConfigError

    try:
        build_controller(validate(data))
    except ConfigError as exc:
        return str(exc)
    raise AssertionError("a set-point outside the clamp was taken")


def test_a_constant_distance_outside_the_clamp_is_refused_naming_mode_field_and_range(
    tmp_path: Any,
) -> None:
    """A d_margin close to d_max shrinks the commanded distance's range to +-(d_max -
    d_margin): III-B3's d_d = -10 mm would be clamped to -0.25 mm without a word. Each
    mode's constant set-point is refused by field, value and range: hands-on's and
    teleop's d (or the d their force_n asks for), a Lissajous's or raster's d0, a
    waypoint's d."""
    lissajous = {"type": "lissajous", "amplitude": 0.045, "omega0": 0.12, "d0": -0.010}
    raster = {"type": "raster", "width": 0.02, "height": 0.01, "spacing": 0.005, "d0": -0.004}
    csv = tmp_path / "path.csv"
    csv.write_text("s1,s2,d\n0,0,0\n0.01,0,-0.003\n")
    waypoints = {"type": "waypoints", "file": str(csv)}
    cases = [
        ("autonomous", {"trajectory": lissajous}, "trajectory.d0", "-0.01 m"),
        ("autonomous", {"trajectory": raster}, "trajectory.d0", "-0.004 m"),
        ("autonomous", {"trajectory": waypoints}, "trajectory.file: waypoint 2", "-0.003 m"),
        ("hands_on", {"d": -0.003}, "d", "-0.003 m"),
        ("teleop", {"d": 0.001}, "d", "0.001 m"),
        # 2 N on k_d 1000 N/m in series with 3000 N/m: d = -2.67 mm
        ("hands_on", {"force_n": 2.0, "k_object": 3000.0}, "force_n", "-0.00266667 m"),
    ]
    for mode, settings, field, value in cases:
        message = _refusal(_near_margin(mode, settings))
        assert message.startswith(f"control.modes.{mode}.{field}: "), message
        assert value in message, message
        assert "[-0.000246512, 0.000246512] m" in message, message  # the allowed range
        assert "control.d_margin 0.012" in message and "\n" not in message, message


def test_a_set_point_on_the_clamp_s_edge_as_written_is_taken() -> None:
    """d_max 9 mm less d_margin 2 mm is 6.999999999999999 mm in binary: a d of -7 mm was
    refused as 'outside [-0.007, 0.007] m, clamped to -0.007 m' (a round-off's move)."""
    data = seed_iii_a()
    data["surface"]["d_max"] = 0.009
    data["control"]["d_margin"] = 0.002
    data["control"]["modes"]["hands_on"] = {"d": -0.007}
    assert "hands_on" in build_controller(validate(data)).modes
    data["control"]["modes"]["hands_on"] = {"d": -0.00701}
    assert "outside [-0.007, 0.007] m" in _refusal(data)


def test_trajectory_swings_and_set_points_inside_the_clamp_are_taken() -> None:
    """III-A's d_d = 45 mm sin(...) swings beyond d_max on purpose (the clamp is the
    point): its amplitude is no constant set-point, whatever d_margin; a set-point on
    the clamp's edge is inside it."""
    data = seed_iii_a()
    data["control"]["d_margin"] = D_MARGIN_NEAR
    build_controller(validate(data))
    edge = seed_iii_a(d0=-0.002, d_amplitude=0.0)  # default d_margin 2 mm: 10.25 mm range
    edge["control"]["modes"]["hands_on"] = {"d": -0.01}
    assert set(build_controller(validate(edge)).modes) == {"autonomous", "hands_on"}
    # mesh_ff has no d spring (k_d = 0) and cartesian_ff no d: their d0 is not commanded
    for mode in ("mesh_ff", "cartesian_ff"):
        far = _near_margin(mode, {"trajectory": {"type": "lissajous", "d0": -0.01}})
        far["control"]["modes"] = {mode: far["control"]["modes"][mode]}
        build_controller(validate(far))
