"""Service configuration: the bundled files load; every bad field is named."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from meshimp.bridge.transport import BACKENDS
from meshimp.bridge.udp import write_key
from meshimp.schema import ConfigError, load

CONFIG = Path(__file__).resolve().parent.parent / "config"


@pytest.fixture()
def write(tmp_path: Path):  # type: ignore[no-untyped-def]
    key = tmp_path / "udp.key"
    write_key(key)

    def _write(
        name: str, patch: dict[str, object] | None = None, drop: tuple[str, ...] = ()
    ) -> Path:
        data = yaml.safe_load((CONFIG / name).read_text())
        data["robot"]["model"] = str(CONFIG / "robots" / "miro.xml")
        data["surface"]["mesh"] = str(CONFIG / "phantoms" / "torso.obj")
        data["bus"]["key_file"] = str(key)
        for dotted, value in (patch or {}).items():
            node = data
            *parents, leaf = dotted.split(".")
            for k in parents:
                node = node.setdefault(k, {})
            node[leaf] = value
        for dotted in drop:
            *parents, leaf = dotted.split(".")
            node = data
            for k in parents:
                node = node[k]
            del node[leaf]
        p = tmp_path / name
        p.write_text(yaml.safe_dump(data))
        return p

    return _write


@pytest.mark.parametrize("name", ["hands_on.yaml", "autonomous.yaml"])
def test_bundled_configs_load(write, name: str) -> None:  # type: ignore[no-untyped-def]
    cfg = load(write(name))
    assert cfg.control.rate_hz == 3000 and cfg.control.initial_mode in cfg.control.modes


@pytest.mark.parametrize(
    ("patch", "drop", "match"),
    [
        ({"control.stiffness": [0, 0, -1, 50, 50]}, (), r"control.stiffness\[2\]: -1 must be >= 0"),
        ({"control.stiffness": [0, 0, 0, 50, 50]}, (), r"d stiffness must be > 0"),
        (
            {"control.stiffness": [1, 2, 3]},
            (),
            r"control.stiffness: \[1, 2, 3\] must be a list of 5",
        ),
        ({"control.modes": {"scan": {}}}, (), r"unknown mode 'scan'; modes: \['hands_on'"),
        ({"control.initial_mode": "scan"}, (), r"initial_mode: 'scan' is not configured"),
        ({"control.modes.autonomous": {}}, (), r"needs a trajectory"),
        ({"surface.mesh": "nope.stl"}, (), r"surface.mesh: file not found"),
        ({"surface.units": "inch"}, (), r"surface.units: 'inch'; allowed"),
        (
            {"bus.transport": "can"},
            (),
            re.escape(f"bus.transport: 'can'; allowed: {list(BACKENDS)}"),
        ),
        (
            {"bus.transport": "socketcan", "control.rate_hz": 4000},
            (),
            r"4000 Hz loads the CAN FD bus to 10[0-9]%",
        ),
        ({"bus.local": ["127.0.0.1", 99999]}, (), r"bus.local\[1\]: 99999 must be <= 65535"),
        ({"bus.local": [1, 99]}, (), r"bus.local: \[1, 99\] must be \[host, port\]"),
        (
            {"control.damping_ratio": "high"},
            (),
            r"control.damping_ratio: 'high' is not a finite number",
        ),
        ({"control.speed": 3}, (), r"control: unknown field\(s\) \['speed'\]"),
        ({}, ("bus.key_file",), r"bus.key_file: the udp transport needs a key file"),
        (
            {"control.modes.hands_on": {"force_n": 3}},
            (),
            r"control.modes.hands_on.force_n: 3.0 needs k_object in the same mode",
        ),
        (
            {"control.modes.hands_on": {"d": -0.003, "estimate_k_object": True}},
            (),
            r"hands_on.estimate_k_object: needs force_n, in hands_on or teleop",
        ),
        (
            {"control.modes.hands_on": {"estimate_k_object": "yes"}},
            (),
            r"estimate_k_object: 'yes'; true/false",
        ),
        ({"emulator.faults.drop_rate": 1.5}, (), r"emulator.faults.drop_rate: 1.5 must be <= 1"),
        (
            {"emulator.faults": {"gap_every": 5, "gap_cycles": 5}},
            (),
            r"emulator.faults: gap_cycles 5 needs gap_every > 5 \(got 5\)",
        ),
        ({"emulator.faults.burst": 1}, (), r"emulator.faults: unknown field\(s\) \['burst'\]"),
        (
            {"emulator.hand": [{"start": 1.0, "force": [0, 1, 0]}]},
            (),
            r"emulator.hand\[0\].end: missing",
        ),
        (
            {"emulator.hand": [{"start": 2.0, "end": 1.0, "force": [0, 1, 0]}]},
            (),
            r"emulator.hand\[0\].end: 1.0 must be > 2",
        ),
        (
            {"emulator.phantom_motion": [[1.0, 0.0], [0.5, -0.01]]},
            (),
            r"emulator.phantom_motion: phantom motion times must increase",
        ),
        ({"emulator.phantom_motion": [[1.0]]}, (), r"emulator.phantom_motion\[0\]: .* list of 2"),
        ({"emulator.hand": 3}, (), r"emulator.hand: 3; expected a list of \{start, end, force\}"),
        ({"emulator.phantom_motion": "up"}, (), r"emulator.phantom_motion: 'up'; expected a list"),
        ({"control_socket": 7}, (), r"control_socket: 7; expected a path"),
        ({"robot.tool_mass": -1}, (), r"robot.tool_mass: -1 must be >= 0"),
        # a quoted "false" is a true-ish string in Python: flags must be YAML booleans
        ({"realtime.mlockall": "false"}, (), r"realtime.mlockall: 'false'; true/false"),
        ({"surface.parametrize": "no"}, (), r"surface.parametrize: 'no'; true/false"),
        (
            {"realtime.busy_poll": True},
            (),
            r"realtime.busy_poll: spinning takes a whole core; set realtime.cpus",
        ),
        ({"realtime.cpu_latency_us": -1}, (), r"realtime.cpu_latency_us: -1 must be >= 0"),
        ({"realtime.cpu_latency_us": "0"}, (), r"realtime.cpu_latency_us: '0' is not an integer"),
        # counts and ids are integers: 80.5 or 1.5 was once silently truncated
        ({"realtime.priority": 80.5}, (), r"realtime.priority: 80.5 is not an integer"),
        ({"realtime.cpus": [1.5]}, (), r"realtime.cpus\[0\]: 1.5 is not an integer"),
        ({"realtime.cpus": []}, (), r"realtime.cpus: \[\] must be a list of 1 to 256"),
        ({"watchdog.missed_cycles": 2.5}, (), r"watchdog.missed_cycles: 2.5 is not an integer"),
        ({"telemetry_queue": 0}, (), r"telemetry_queue: 0 must be >= 1"),
    ],
)
def test_bad_configs_name_the_field(write, patch, drop, match) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError, match=match):
        load(write("autonomous.yaml", patch, drop))


def test_unreadable_and_bad_yaml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load(bad)


def test_busy_poll_reaches_the_service_link(write) -> None:  # type: ignore[no-untyped-def]
    """``realtime.busy_poll`` with its core: the service's link spins, the arm's does not."""
    from meshimp.bridge.transport import open_link

    cfg = load(write("hands_on.yaml", {"realtime.busy_poll": True, "realtime.cpus": [0]}))
    assert cfg.realtime.busy_poll and cfg.realtime.cpus == (0,)
    for side, spins in (("controller", True), ("arm", False)):
        link = open_link(cfg.bus, side, side == "controller" and cfg.realtime.busy_poll)
        try:
            assert link.busy_poll is spins  # type: ignore[attr-defined]
        finally:
            link.close()
    assert not load(write("hands_on.yaml")).realtime.busy_poll  # off by default


def test_cpu_latency_is_left_alone_unless_asked(write) -> None:  # type: ignore[no-untyped-def]
    assert load(write("hands_on.yaml")).realtime.cpu_latency_us is None
    cfg = load(write("hands_on.yaml", {"realtime.cpu_latency_us": 0}))
    assert cfg.realtime.cpu_latency_us == 0


def test_config_builds_a_working_controller(write) -> None:  # type: ignore[no-untyped-def]
    """Every mode of the bundled autonomous config runs one update from the scene pose."""
    import numpy as np

    from meshimp.build import build_controller
    from meshimp.control.controller import JointState
    from meshimp.control.scene import default_scene

    ctl = build_controller(load(write("autonomous.yaml")))
    q = default_scene(height=0.005, tilt_rad=0.0).q_start
    state = JointState(q, np.zeros(7), np.zeros(7))
    for i, name in enumerate(sorted(ctl.modes)):
        ctl.switch(name)
        cmd = ctl.update(state, 0.001 * i)
        assert cmd.fault is None and np.all(np.isfinite(cmd.tau)), name
    hands_on = build_controller(load(write("hands_on.yaml"))).modes["hands_on"]
    # 3 N on k_O = 3000 N/m with k_d = 1000 N/m: d_d = -3 (1/1000 + 1/3000) m = -4 mm
    assert hands_on.d == pytest.approx(-0.004)  # type: ignore[attr-defined]


def test_the_viewer_draws_the_surface_where_the_controller_has_it(write) -> None:  # type: ignore[no-untyped-def]
    """``bridge.viewer.scene_of``: the surface's vertices in the base frame, as the task places
    it (a moved and turned phantom), lie on the surface the controller sees: d = 0."""
    import numpy as np

    from meshimp.bridge.viewer import scene_of
    from meshimp.build import build_controller

    placed = {"surface.position": [0.5, 0.1, -0.05], "surface.rpy": [0.3, -0.2, 1.0]}
    cfg = load(write("hands_on.yaml", placed))
    ctl = build_controller(cfg)
    drawn = scene_of(ctl.law.robot, ctl.law.task)
    assert drawn.faces.shape == ctl.law.task.surface.F.shape
    assert drawn.task_names == ("s1", "s2", "d", "eps1", "eps2") and len(drawn.joint_names) == 7
    for v in drawn.vertices[:: len(drawn.vertices) // 50]:
        assert ctl.law.task.evaluate(v, np.eye(3)).rho[2] == pytest.approx(0.0, abs=1e-9)
    moved = drawn.vertices - np.array([0.5, 0.1, -0.05])
    assert not np.allclose(moved, ctl.law.task.surface.V)  # (turned: not only shifted)
