"""The config schema: hostile files are one clear error, the JSON Schema editors read,
``meshimp config check``, fields by name, defaults from one place, and the bridge's own
torque-rate limit."""

from __future__ import annotations

import inspect
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from meshimp.bridge.service import WatchdogLimits
from meshimp.bridge.transport import BusConfig
from meshimp.bridge.udp import write_key
from meshimp.cli import main
from meshimp.cli.config import json_schema
from meshimp.control.trajectory import Lissajous, raster, waypoints_csv
from meshimp.hw_sim.faults import EmulatorSection, Injection, Push
from meshimp.hw_sim.realism import Realism
from meshimp.schema import (
    MAX_CONFIG_BYTES,
    ROLL_STIFFNESS,
    ConfigError,
    ControlConfig,
    LissajousConfig,
    ModeConfig,
    RasterConfig,
    RealtimeConfig,
    RobotConfig,
    ServiceConfig,
    SurfaceConfig,
    WaypointsConfig,
    load,
    parse_yaml,
    validate,
)

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
BUNDLED = sorted(CONFIG.glob("*.yaml"))
# what pydantic's own rendering of an error would show
NOISE = ("errors.pydantic.dev", "validation error", "Input should", "[type=", "Traceback")


@pytest.fixture()
def minimal(tmp_path: Path) -> dict[str, Any]:
    """The least a config needs (the rest: defaults)."""
    key = tmp_path / "udp.key"
    write_key(key)
    return {
        "robot": {"model": str(CONFIG / "robots" / "miro.xml")},
        "surface": {"mesh": str(CONFIG / "phantoms" / "torso.obj")},
        "bus": {"key_file": str(key)},
    }


def _file(tmp_path: Path, data: Any, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _with(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(data))
    node = out
    *parents, leaf = dotted.split(".")
    for k in parents:
        node = node.setdefault(k, {})
    node[leaf] = value
    return out


def _refused(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load(path)
    for line in info.value.problems:
        assert "\n" not in line and not any(n in line for n in NOISE), line
    return info.value


# ---- hostile files ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (bytes(range(256)) * 4, r"not valid YAML"),  # a binary file
        (b"robot: {model: caf\xe9.xml}\n", r"not valid YAML"),  # Latin-1, not UTF-8
        (b"robot: {model: !!binary aGVsbG8=}\n", r"robot.model: b'hello'; expected a path"),
        (b"robot: {model: !!python/object:os.system {}}\n", r"not valid YAML"),  # no objects
        (b"[" * 5000 + b"]" * 5000, r"not valid YAML|nested too deeply"),
        (b"- 1\n- 2\n", r"c.yaml: \[1, 2\]; expected a mapping"),  # a list, not a mapping
        (b"just words\n", r"c.yaml: 'just words'; expected a mapping"),
        (b"{1: 2}\n", r"c.yaml: key 1; keys are field names \(strings\)"),
    ],
)
def test_a_file_that_is_not_a_config_is_one_clear_error(
    tmp_path: Path, text: bytes, match: str
) -> None:
    p = tmp_path / "c.yaml"
    p.write_bytes(text)
    assert any(re.search(match, line) for line in _refused(p).problems)


HOSTILE = [
    # a list where a mapping is expected, at every level that is a mapping
    ("control", [1, 2], r"^control: \[1, 2\]; expected a mapping$"),
    ("emulator.faults", [1], r"^emulator.faults: \[1\]; expected a mapping$"),
    ("control.modes", ["hands_on"], r"^control.modes: \['hands_on'\] must map mode names"),
    ("control.modes.hands_on", [1], r"^control.modes.hands_on: \[1\]; expected a mapping$"),
    (
        "control.modes.autonomous",
        {"trajectory": [1]},
        r"^control.modes.autonomous.trajectory: \[1\]; expected a mapping$",
    ),
    ("emulator.hand", [[1, 2]], r"^emulator.hand\[0\]: \[1, 2\]; expected a mapping$"),
    # a mapping where a list is expected
    ("control.stiffness", {"d": 1}, r"^control.stiffness: \{'d': 1\}; expected a list of numbers"),
    # huge numbers
    ("realtime.priority", 10**30, r"^realtime.priority: 10+ must be <= 99$"),
    ("telemetry_queue", 10**30, r"^telemetry_queue: 10+ must be <= 1048576$"),
    ("realtime.cpus", [10**20], r"^realtime.cpus\[0\]: 10+ must be <= 65535$"),
    (
        "control.rate_hz",
        10**400,
        r"^control.rate_hz: \d+\.\.\.\d+ is not a finite number; allowed: \[100, 4000\]$",
    ),
    (
        "watchdog.wait_factor",
        1e308 * 10,
        r"^watchdog.wait_factor: inf is not a finite number; allowed: \[1, 10000\]$",
    ),
    # NaN and infinities (YAML's .nan, .inf, -.inf)
    ("control.damping_ratio", float("nan"), r"^control.damping_ratio: nan is not a finite"),
    ("control.stiffness", [float("inf"), 0, 1000, 50, 50], r"^control.stiffness\[0\]: inf is"),
    ("surface.position", [0.5, float("-inf"), 0], r"^surface.position\[1\]: -inf is not a finite"),
    ("emulator.faults.delay_s", float("nan"), r"^emulator.faults.delay_s: nan is not a finite"),
    # booleans for numbers, numbers for booleans, fractions for integers
    (
        "control.rate_hz",
        True,
        r"^control.rate_hz: True is not a finite number; allowed: \[100, 4000\]$",
    ),
    ("realtime.priority", True, r"^realtime.priority: True is not an integer; allowed: \[1, 99\]$"),
    (
        "watchdog.missed_cycles",
        False,
        r"^watchdog.missed_cycles: False is not an integer; allowed: \[1, 100\]$",
    ),
    ("watchdog.tau_rate_max", [True] * 7, r"^watchdog.tau_rate_max\[0\]: True is not a finite"),
    (
        "emulator.faults.seed",
        1.0,
        r"^emulator.faults.seed: 1.0 is not an integer; allowed: \[0, 2147483647\]$",
    ),
    ("surface.parametrize", 1, r"^surface.parametrize: 1; true/false$"),
    ("realtime.mlockall", 0, r"^realtime.mlockall: 0; true/false$"),
    ("bus.bitrate_data", "5e6", r"^bus.bitrate_data: '5e6' is a string, not a number \(YAML"),
    (
        "bus.peer",
        ["127.0.0.1", 47002.0],
        r"^bus.peer\[1\]: 47002.0 is not an integer; allowed: \[0, 65535\]$",
    ),
    ("bus.peer", ["127.0.0.1"], r"^bus.peer: \['127.0.0.1'\] must be \[host, port\]"),
    ("robot.tool_frame", 7, r"^robot.tool_frame: 7 is not a string$"),
    # shapes
    ("surface.rpy", [0, 0], r"^surface.rpy: \[0, 0\] must be a list of 3 numbers$"),
    ("emulator.q_start", [0] * 8, r"^emulator.q_start: .* must be a list of 7 numbers$"),
    ("realtime.cpus", [-1], r"^realtime.cpus\[0\]: -1 must be >= 0$"),
    ("surface.roll_axis", [0, 0, 0], r"^surface.roll_axis: \[0.0, 0.0, 0.0\] must be a non-zero"),
]


@pytest.mark.parametrize(("dotted", "value", "match"), HOSTILE)
def test_hostile_values_are_one_line_naming_the_field(
    tmp_path: Path, minimal: dict[str, Any], dotted: str, value: Any, match: str
) -> None:
    error = _refused(_file(tmp_path, _with(minimal, dotted, value)))
    assert re.search(match, error.problems[0]), error.problems[0]
    # one line for each wrong value (a list of them: one for each item)
    assert all(line.startswith(dotted) for line in error.problems), error.problems


SECTIONS: list[tuple[str, type[Any]]] = [
    ("", ServiceConfig),
    ("robot", RobotConfig),
    ("surface", SurfaceConfig),
    ("control", ControlConfig),
    ("control.modes.hands_on", ModeConfig),
    ("bus", BusConfig),
    ("watchdog", WatchdogLimits),
    ("realtime", RealtimeConfig),
    ("emulator", EmulatorSection),
    ("emulator.faults", Injection),
]


@pytest.mark.parametrize(("dotted", "section"), SECTIONS, ids=[d or "top" for d, _ in SECTIONS])
def test_unknown_keys_are_refused_at_every_level_with_what_is_allowed(
    tmp_path: Path, minimal: dict[str, Any], dotted: str, section: type[Any]
) -> None:
    data = _with(minimal, f"{dotted}.speeed" if dotted else "speeed", 1)
    error = _refused(_file(tmp_path, data))
    where = dotted or str(tmp_path / "c.yaml")
    assert error.problems == [
        f"{where}: unknown field(s) ['speeed']; allowed: {list(section.model_fields)}"
    ]


@pytest.mark.parametrize(
    ("trajectory", "match"),
    [
        ({"type": "lissajous", "file": "a.csv"}, r"trajectory: unknown field\(s\) \['file'\]"),
        ({"type": "spiral"}, r"trajectory.type: 'spiral'; allowed: \['lissajous', 'raster'"),
        ({"amplitude": 0.01}, r"trajectory.type: missing; allowed: \['lissajous'"),
        ({"type": "raster", "height": 0.01, "spacing": 0.01}, r"trajectory.width: missing"),
        (
            {"type": "raster", "width": 0, "height": 0, "spacing": 1},
            r"trajectory.width: 0 must be >",
        ),
        ({"type": "lissajous", "omega0": -1}, r"trajectory.omega0: -1 must be > 0$"),
        ({"type": "lissajous", "centre": [0]}, r"trajectory.centre: \[0\] must be a list of 2"),
        ({"type": "waypoints", "file": "none.csv"}, r"trajectory.file: file not found: .*none.csv"),
    ],
)
def test_each_trajectory_type_has_its_own_fields(
    tmp_path: Path, minimal: dict[str, Any], trajectory: dict[str, Any], match: str
) -> None:
    data = _with(minimal, "control.modes", {"autonomous": {"trajectory": trajectory}})
    (line,) = _refused(_file(tmp_path, data)).problems
    assert line.startswith("control.modes.autonomous.trajectory")
    assert re.search(match, line), line


def test_an_alias_bomb_is_refused_quickly_and_briefly(tmp_path: Path) -> None:
    """Nine levels of nine aliases are 9**9 leaves if anything expanded them."""
    levels = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    levels += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    p = tmp_path / "c.yaml"
    p.write_text(
        "\n".join(levels) + "\nrobot: {model: x}\nsurface: {mesh: y}\nemulator: {hand: *a8}\n"
    )
    error = _refused(p)
    assert sum(map(len, error.problems)) < 10_000


def test_all_problems_are_listed_and_the_message_is_the_first(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    data = _with(_with(minimal, "control.rate_hz", -1), "realtime.priority", 0)
    error = _refused(_file(tmp_path, data))
    assert error.problems == [
        "control.rate_hz: -1 must be >= 100",
        "realtime.priority: 0 must be >= 1",
    ]
    assert (
        str(error)
        == "control.rate_hz: -1 must be >= 100 (and 1 more: meshimp config check lists them)"
    )


# ---- fields by name, defaults in one place --------------------------------------------


def _reversed(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _reversed(node[k]) for k in reversed(list(node))}
    if isinstance(node, list):
        return [_reversed(x) for x in node]
    return node


@pytest.mark.parametrize("name", ["hands_on.yaml", "autonomous.yaml", "demo.yaml"])
def test_reordering_the_fields_shifts_no_value(tmp_path: Path, name: str) -> None:
    data = yaml.safe_load((CONFIG / name).read_text())
    data = _with(data, "robot.model", str(CONFIG / "robots" / "miro.xml"))
    data = _with(data, "surface.mesh", str(CONFIG / "phantoms" / "torso.obj"))
    write_key(tmp_path / "k")
    data = _with(data, "bus.key_file", str(tmp_path / "k"))
    data["watchdog"] = {"missed_cycles": 7, "wait_factor": 2.0, "overrun_consecutive": 5}
    data["emulator"] = {"faults": {"drop_rate": 0.1, "gap_every": 9, "gap_cycles": 2, "seed": 4}}
    as_written = load(_file(tmp_path, data, "a.yaml"))
    reordered = load(_file(tmp_path, _reversed(data), "b.yaml"))
    assert reordered == as_written
    # order-sensitive: the modes keep their order and the first is the initial one
    assert list(reordered.control.modes) == list(reversed(list(as_written.control.modes)))
    assert reordered.watchdog.missed_cycles == 7 and reordered.watchdog.overrun_consecutive == 5
    assert reordered.emulator.faults.gap_every == 9 and reordered.emulator.faults.gap_cycles == 2


@pytest.mark.parametrize(
    "section",
    [WatchdogLimits, BusConfig, ControlConfig, RealtimeConfig, EmulatorSection, Injection, Push],
)
def test_sections_are_built_by_name_only(section: type[Any]) -> None:
    with pytest.raises(TypeError):
        section(3)


def test_a_minimal_config_is_the_sections_defaults(tmp_path: Path, minimal: dict[str, Any]) -> None:
    cfg = load(_file(tmp_path, minimal))
    assert cfg.control == ControlConfig()
    assert cfg.bus == BusConfig(key_file=tmp_path / "udp.key")
    assert cfg.watchdog == WatchdogLimits()
    assert cfg.realtime == RealtimeConfig()
    assert cfg.emulator == EmulatorSection()
    assert cfg.surface == SurfaceConfig(mesh=CONFIG / "phantoms" / "torso.obj")
    assert cfg.robot == RobotConfig(model=CONFIG / "robots" / "miro.xml")
    # a section with nothing under it (YAML's null) is its defaults too
    empty = yaml.safe_load("watchdog:\nemulator:\n  faults:\ncontrol:\n  modes:\n    hands_on:\n")
    assert load(_file(tmp_path, {**minimal, **empty})) == cfg


def test_the_emulator_gets_its_section_by_name(tmp_path: Path, minimal: dict[str, Any]) -> None:
    from meshimp.sim import emulator_config

    data = _with(minimal, "emulator", {"t_wd": 0.02, "friction": 0.1, "k_object": 900})
    cfg = load(_file(tmp_path, data))
    emu = emulator_config(cfg)
    assert {k: getattr(emu, k) for k in EmulatorSection.model_fields} == dict(cfg.emulator)
    assert (emu.t_wd, emu.friction, emu.k_object) == (0.02, 0.1, 900.0)


def test_trajectories_take_their_defaults_from_the_schema_alone(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    """The constructors in control/ have no defaults; build passes every schema field."""
    from meshimp.build import trajectory

    for constructor in (Lissajous, raster, waypoints_csv):
        params = inspect.signature(constructor).parameters.values()
        assert all(p.default is inspect.Parameter.empty for p in params), constructor
    spec = LissajousConfig(type="lissajous")
    traj = trajectory(spec, "here")
    assert isinstance(traj, Lissajous)
    assert (traj.A, traj.w, traj.h, traj.c, traj.d0, traj.Ad) == (
        spec.amplitude,
        spec.omega0,
        spec.harmonics,
        spec.centre,
        spec.d0,
        spec.d_amplitude,
    )
    r = RasterConfig(type="raster", width=0.02, height=0.01, spacing=0.01, speed=0.05)
    assert trajectory(r, "here").W[0].tolist() == [-0.01, -0.005, r.d0]
    csv = tmp_path / "w.csv"
    csv.write_text("s1,s2,d\n0,0,0\n0.01,0,x\n")
    with pytest.raises(ConfigError, match=r"^here.trajectory: .*w.csv:3: not a number"):
        trajectory(WaypointsConfig(type="waypoints", file=csv), "here")


def test_roll_axis_takes_a_sixth_stiffness(tmp_path: Path, minimal: dict[str, Any]) -> None:
    rolled = _with(minimal, "surface.roll_axis", [1, 0, 0])
    cfg = load(_file(tmp_path, rolled))
    assert cfg.control.stiffness == (*ControlConfig().stiffness, ROLL_STIFFNESS)
    five = _with(rolled, "control.stiffness", [0, 0, 1000, 50, 50])
    (line,) = _refused(_file(tmp_path, five)).problems
    assert line.startswith("control.stiffness: [0.0, 0.0, 1000.0, 50.0, 50.0] must be a list of 6")
    six = _with(minimal, "control.stiffness", [0, 0, 1000, 50, 50, 50])
    (line,) = _refused(_file(tmp_path, six)).problems
    assert "must be a list of 5 numbers" in line and "needs surface.roll_axis" in line


def test_the_can_transports_are_checked_as_can(tmp_path: Path, minimal: dict[str, Any]) -> None:
    """python-can carries the same CAN FD frames: the bus load is checked at its bit
    rates, and it needs an interface."""
    can = _with(minimal, "bus", {"transport": "python-can", "interface": "virtual"})
    assert load(_file(tmp_path, can)).bus.interface == "virtual"
    (line,) = _refused(_file(tmp_path, _with(can, "control.rate_hz", 4000))).problems
    assert line.startswith("control.rate_hz: 4000 Hz loads the CAN FD bus to 10")
    (line,) = _refused(_file(tmp_path, _with(can, "bus.interface", None))).problems
    assert line.startswith("bus.interface: the python-can transport needs an interface")
    options = _with(can, "bus.options", {"rx_queue_size": 64, "app_name": "x"})
    assert load(_file(tmp_path, options)).bus.options == {"rx_queue_size": 64, "app_name": "x"}


def test_estimating_k_object_needs_the_tool_mass(tmp_path: Path, minimal: dict[str, Any]) -> None:
    mode = {"force_n": 3.0, "k_object": 3000.0, "estimate_k_object": True}
    data = _with(minimal, "control.modes", {"hands_on": mode})
    (line,) = _refused(_file(tmp_path, data)).problems
    assert line.startswith("control.modes.hands_on.estimate_k_object: needs robot.tool_mass")
    assert load(_file(tmp_path, _with(data, "robot.tool_mass", 0.4))).robot.tool_mass == 0.4


def test_a_relative_path_is_taken_from_the_config_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    shutil.copy(CONFIG / "robots" / "miro.xml", tmp_path / "sub" / "arm.xml")
    write_key(tmp_path / "sub" / "k")
    data = {
        "robot": {"model": "arm.xml"},
        "surface": {"mesh": str(CONFIG / "phantoms" / "torso.obj")},
        "bus": {"key_file": "k"},
        "control_socket": "ctl.sock",
    }
    cfg = load(_file(tmp_path / "sub", data))
    assert cfg.robot.model == tmp_path / "sub" / "arm.xml"
    assert cfg.bus.key_file == tmp_path / "sub" / "k"
    assert cfg.control_socket == tmp_path / "sub" / "ctl.sock"  # need not exist yet
    up = _refused(_file(tmp_path, data)).problems  # the same file one folder up
    assert up == [
        f"robot.model: file not found: {tmp_path / 'arm.xml'}",
        f"bus.key_file: file not found: {tmp_path / 'k'} (make one: meshimp config key "
        f"{tmp_path / 'k'})",
    ]


# ---- the bridge's own torque-rate limit ----------------------------------------------


def test_the_bridges_torque_rate_limit_is_its_own(tmp_path: Path, minimal: dict[str, Any]) -> None:
    cfg = load(_file(tmp_path, minimal))
    # both at libfranka's 1000 Nm/s by default (docs/protocol.md, "Torque limits")
    assert cfg.watchdog.tau_rate_max == WatchdogLimits().tau_rate_max == (1000.0,) * 7
    assert cfg.control.tau_rate_max == (1000.0,) * 7
    looser = _with(minimal, "watchdog.tau_rate_max", [2500] * 7)
    (line,) = _refused(_file(tmp_path, looser)).problems
    assert line == (
        "watchdog.tau_rate_max: [2500.0, 2500.0, 2500.0, 2500.0, 2500.0, 2500.0, 2500.0] "
        "exceeds libfranka's 1000 Nm/s; allowed: <= 1000 on every joint, or say why in "
        "watchdog.tau_rate_reason"
    )
    said_why = _with(looser, "watchdog.tau_rate_reason", "bench arm, no patient")
    set_alone = load(_file(tmp_path, said_why))
    assert set_alone.watchdog.tau_rate_max == (2500.0,) * 7
    equal = _with(
        _with(minimal, "watchdog.tau_rate_max", [900] * 7), "control.tau_rate_max", [900] * 7
    )
    assert load(_file(tmp_path, equal)).watchdog.tau_rate_max == (900.0,) * 7


@pytest.mark.parametrize(
    ("control", "watchdog", "joints"),
    [
        (None, [900.0] * 7, "[0, 1, 2, 3, 4, 5, 6]"),
        (None, [1000.0, 1000.0, 1000.0, 999.0, 1000.0, 1000.0, 1000.0], "[3]"),
        ([4000.0] * 7, None, "[0, 1, 2, 3, 4, 5, 6]"),  # the controller raised alone
    ],
)
def test_a_bridge_limit_tighter_than_the_controllers_is_refused(
    tmp_path: Path,
    minimal: dict[str, Any],
    control: list[float] | None,
    watchdog: list[float] | None,
    joints: str,
) -> None:
    data = minimal
    if control is not None:
        data = _with(data, "control.tau_rate_max", control)
    if watchdog is not None:
        data = _with(data, "watchdog.tau_rate_max", watchdog)
    (line,) = _refused(_file(tmp_path, data)).problems
    assert line.startswith("watchdog.tau_rate_max: ")
    assert "is below control.tau_rate_max" in line and f"at joint index(es) {joints}" in line
    assert "would fault on every command the controller rate-limits" in line
    assert line.endswith("allowed: >= control.tau_rate_max on every joint")


# ---- meshimp config schema / check, meshimp sim's flags --------------------------------


def test_the_json_schema_is_valid_and_covers_every_section(tmp_path: Path) -> None:
    out = tmp_path / "meshimp.schema.json"
    assert main(["config", "schema", "--out", str(out)]) == 0
    schema = json.loads(out.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    assert set(schema["properties"]) == set(ServiceConfig.model_fields)
    assert set(schema["required"]) == {"robot", "surface"}
    for section in (
        ControlConfig,
        ModeConfig,
        BusConfig,
        WatchdogLimits,
        RealtimeConfig,
        EmulatorSection,
        Injection,
        Push,
        LissajousConfig,
        RasterConfig,
        WaypointsConfig,
        RobotConfig,
        SurfaceConfig,
    ):
        defs = schema["$defs"][section.__name__]
        assert set(defs["properties"]) == set(section.model_fields), section
        assert defs["additionalProperties"] is False, section
    assert "Raises" not in json.dumps(schema)
    validator = jsonschema.Draft202012Validator(schema)
    for path in [*BUNDLED, ROOT / "deploy" / "service.yaml"]:  # what the schema says of them
        errors = list(validator.iter_errors(yaml.safe_load(path.read_text())))
        assert not errors, (path.name, [e.message for e in errors])
    bad = yaml.safe_load((CONFIG / "hands_on.yaml").read_text())
    for dotted, value in [
        ("control.speeed", 1),
        ("control.rate_hz", True),
        ("control.modes", {"scan": {}}),
        ("bus.transport", "can"),
        ("realtime.priority", 1.5),
    ]:
        assert list(validator.iter_errors(_with(bad, dotted, value))), dotted


def test_config_schema_to_stdout_is_the_same(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "schema"]) == 0
    assert json.loads(capsys.readouterr().out) == json_schema()


def test_config_schema_to_an_unwritable_place_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["config", "schema", "--out", str(tmp_path / "no" / "such" / "s.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot write" in err


@pytest.fixture()
def installed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """config/ as it ships, with the keys its files name (~/.config/meshimp/udp.key, and
    demo.key beside demo.yaml, which ``meshimp demo`` writes into its copy)."""
    here = tmp_path / "config"
    shutil.copytree(CONFIG, here)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home" / ".config" / "meshimp").mkdir(parents=True)
    write_key(tmp_path / "home" / ".config" / "meshimp" / "udp.key")
    write_key(here / "demo.key")
    return here


@pytest.mark.parametrize("name", [p.name for p in BUNDLED])
def test_config_check_passes_every_bundled_config(
    installed: Path, name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (installed / name).read_bytes() == (CONFIG / name).read_bytes()
    assert main(["config", "check", str(installed / name)]) == 0
    out = capsys.readouterr()
    assert out.err == ""
    (line,) = out.out.splitlines()
    cfg = load(installed / name)
    assert line.startswith(f"{installed / name}: OK: 3000 Hz over udp; modes ")
    assert f"{cfg.control.initial_mode} (initial)" in line and "faces, d_max" in line


@pytest.mark.parametrize(
    ("patch", "expected"),
    [
        (
            {"control.stiffness": [0, 0, 0, 50, 50]},
            "control.stiffness[2]: the d stiffness must be > 0 (positive definite on d)",
        ),
        ({"watchdog.missed_cycles": 0}, "watchdog.missed_cycles: 0 must be >= 1"),
        ({"surface.d_max": 0.4}, "surface: "),  # only shows when the surface is built
        (
            {"control.modes.autonomous": {"trajectory": {"type": "waypoints", "file": "w.csv"}}},
            "control.modes.autonomous.trajectory: ",  # the file's content: at build
        ),
    ],
)
def test_config_check_on_a_bad_file_is_one_line_naming_the_field(
    installed: Path, patch: dict[str, Any], expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    (installed / "w.csv").write_text("s1,s2\n0,0\n")
    data = yaml.safe_load((installed / "autonomous.yaml").read_text())
    for dotted, value in patch.items():
        data = _with(data, dotted, value)
    p = _file(installed, data, "bad.yaml")
    assert main(["config", "check", str(p)]) == 2
    out = capsys.readouterr()
    assert out.out == ""
    (line,) = out.err.splitlines()
    assert line.startswith(f"meshimp: error: {expected}"), line
    assert not any(n in line for n in NOISE), line


def test_config_check_lists_every_problem(
    installed: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = yaml.safe_load((installed / "hands_on.yaml").read_text())
    data = _with(_with(data, "control.rate_hz", 0), "emulator.faults.drop_rate", 2)
    assert main(["config", "check", str(_file(installed, data, "bad.yaml"))]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "meshimp: error: control.rate_hz: 0 must be >= 100",
        "meshimp: error: emulator.faults.drop_rate: 2 must be <= 1",
    ]


def test_sim_flags_are_validated_with_the_file(
    tmp_path: Path, minimal: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    data = _with(minimal, "emulator.faults", {"gap_every": 10, "gap_cycles": 2, "drop_rate": 0.2})
    p = _file(tmp_path, data)
    merged = load(p, overrides={"emulator": {"faults": {"gap_cycles": 4, "seed": 3}}})
    assert merged.emulator.faults == Injection(gap_every=10, gap_cycles=4, drop_rate=0.2, seed=3)
    # a gap as long as its period: refused before the emulator starts
    assert main(["sim", "--config", str(p), "--gap-cycles", "10"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (
        "meshimp: error: emulator.faults: gap_cycles 10 needs gap_every > 10 (got 10): the gap "
        "is part of every gap_every cycles"
    )


def test_busload_without_a_config_uses_the_sections_defaults(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["busload", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["rate_hz"] == ControlConfig().rate_hz
    assert (row["bitrate_nominal"], row["bitrate_data"]) == (
        BusConfig().bitrate_nominal,
        BusConfig().bitrate_data,
    )


# ---- files that are not files, and keys given twice (a review of the schema) --------


def test_a_config_that_is_a_device_or_a_fifo_or_huge_is_refused_without_reading_it(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    """/dev/zero would be read until memory ran out, a FIFO would block for ever, a
    50 MB file would take minutes to parse: none is a config."""
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    huge = _file(tmp_path, minimal, "huge.yaml")
    with open(huge, "a") as fh:
        fh.write("# " + "x" * (MAX_CONFIG_BYTES + 1) + "\n")
    for path, match in (
        (Path("/dev/zero"), r"not a regular file"),
        (fifo, r"not a regular file"),
        (huge, r"larger than"),
    ):
        with pytest.raises(ConfigError, match=match):
            load(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            "control:\n  damping_ratio: 0.7\n  damping_ratio: 0.9\n",
            r"control: damping_ratio.*twice",
        ),
        (
            "control:\n  modes:\n    hands_on: {d: -0.003}\n    hands_on: {d: -0.001}\n",
            r"control.modes: hands_on.*twice",
        ),
    ],
)
def test_a_key_given_twice_is_refused_naming_it(
    tmp_path: Path, minimal: dict[str, Any], text: str, match: str
) -> None:
    """YAML keeps the last of two equal keys: an operator who edits one copy would get
    the other's value without a word."""
    p = _file(tmp_path, minimal)
    p.write_text(p.read_text() + text)
    assert any(re.search(match, line) for line in _refused(p).problems)


def test_a_path_that_is_a_directory_or_a_symlink_loop_says_so(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    for value, match in ((str(tmp_path), r"not a regular file"), ("loop1", r"cannot resolve")):
        error = _refused(_file(tmp_path, _with(minimal, "surface.mesh", value)))
        assert re.search(rf"^surface.mesh: .*{match}", error.problems[0]), error.problems


def test_a_number_yaml_reads_as_a_string_says_how_to_write_it(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    """YAML 1.1 reads 1e300 (no dot) as a string: the message must not call it
    infinite."""
    p = _file(tmp_path, minimal)
    p.write_text(p.read_text().replace("control:", "") + "control: {damping_ratio: 1e300}\n")
    (line,) = _refused(p).problems
    assert re.search(r"control.damping_ratio: '1e300' is a string, not a number .*1.0+e\+300", line)


# ---- every number has a range ---------------------------------------------------------

SCHEMA = ServiceConfig.model_json_schema()


def _deref(node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = {
            **SCHEMA["$defs"][node["$ref"].split("/")[-1]],
            **{k: v for k, v in node.items() if k != "$ref"},
        }
    return node


def _numbers(
    node: dict[str, Any], path: tuple[str | int, ...] = (), kind: str | None = None
) -> Any:
    """Every number of the JSON Schema: (its location, its schema, the trajectory type
    it belongs to). A list's items are at index 0, a mapping's values at "*"."""
    node = _deref(node)
    if node.get("type") in ("number", "integer"):
        yield path, node, kind
        return
    for sub in node.get("anyOf", []):  # (``| None``)
        yield from _numbers(sub, path, kind)
    for sub in node.get("oneOf", []):  # a tagged union: each member with its tag
        tag = _deref(sub)["properties"]["type"]
        yield from _numbers(sub, path, tag.get("const", (tag.get("enum") or [None])[0]))
    for key, sub in node.get("properties", {}).items():
        yield from _numbers(sub, (*path, key), kind)
    for i, sub in enumerate(node.get("prefixItems", [])):
        yield from _numbers(sub, (*path, i), kind)
    if isinstance(node.get("items"), dict):
        yield from _numbers(node["items"], (*path, 0), kind)
    if isinstance(node.get("additionalProperties"), dict):
        yield from _numbers(node["additionalProperties"], (*path, "*"), kind)


def _dotted(path: tuple[str | int, ...]) -> str:
    return "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in path).lstrip(".")


NUMBERS = list(_numbers(SCHEMA))


def test_every_number_in_the_schema_has_both_bounds() -> None:
    """A field added without a range fails here (the schema is what editors and
    ``meshimp config check`` see)."""
    unbounded = {
        _dotted(path)
        for path, node, _ in NUMBERS
        if not ({"minimum", "exclusiveMinimum"} & set(node))
        or not ({"maximum", "exclusiveMaximum"} & set(node))
    }
    assert len(NUMBERS) > 80  # (the walk found them)
    assert sorted(unbounded) == []


# a valid example of what a location needs where the defaults have none (an optional
# list, a list of mappings, a trajectory of each type)
EXAMPLES: dict[str, Any] = {
    "surface.roll_axis": [0.0, 0.0, 1.0],
    "control.friction_compensation": {"coulomb": [0.3] * 7, "viscous": [0.3] * 7, "fraction": 1.0},
    "control.tracking_feedforward": {"force_max": 10.0, "torque_max": 1.0},
    "watchdog.tau_max": [100.0] * 7,
    "realtime.cpus": [0],
    "emulator.hand": [{"start": 0.0, "end": 1.0, "force": [0.0, 0.0, 1.0]}],
    "emulator.phantom_motion": [[0.0, 0.0]],
    "emulator.events": [{"kind": "estop", "at": 1.0}],
    "emulator.realism": Realism().model_dump(mode="json"),
    "lissajous": {"type": "lissajous"},
    "raster": {"type": "raster", "width": 0.1, "height": 0.05, "spacing": 0.01},
    "waypoints": {"type": "waypoints", "file": "w.csv"},  # (relative: written by _full)
}


def _full(minimal: dict[str, Any], tmp_path: Path) -> dict[str, Any]:
    """``minimal`` with every default written out (the locations to set a number at),
    and the waypoints file of the example in ``tmp_path``."""
    (tmp_path / "w.csv").write_text("s1,s2,d\n0,0,0\n0.01,0,0\n")
    data: dict[str, Any] = load(_file(tmp_path, minimal)).model_dump(mode="json")
    return data


def _set(
    data: dict[str, Any], path: tuple[str | int, ...], kind: str | None, value: Any, base: Path
) -> str:
    """Put ``value`` at ``path`` (a mode's "*": hands_on, or autonomous with a trajectory
    of type ``kind``, its file relative to ``base``); the dotted path the error names."""
    path = list(path)
    if path[:3] == ["control", "modes", "*"]:
        mode = "hands_on" if kind is None else "autonomous"
        path[2] = mode
        if kind is not None:
            model = {"lissajous": LissajousConfig, "raster": RasterConfig}.get(
                kind, WaypointsConfig
            )
            full = model.model_validate(EXAMPLES[kind], context={"base": base}).model_dump(
                mode="json"
            )
            data["control"]["modes"] = {"autonomous": {"trajectory": full}}
            data["control"]["initial_mode"] = "autonomous"
    node: Any = data
    for i, key in enumerate(path[:-1]):
        here = _dotted(tuple(path[: i + 1]))
        if node[key] is None or node[key] == []:
            node[key] = json.loads(json.dumps(EXAMPLES[here]))
        node = node[key]
    node[path[-1]] = value
    return _dotted(tuple(path))


def _bad_values(node: dict[str, Any]) -> list[tuple[Any, str]]:
    """Out-of-range and non-finite values for a number, with what the error must say."""
    integer = node["type"] == "integer"
    lo = node.get("minimum", node.get("exclusiveMinimum"))
    hi = node.get("maximum", node.get("exclusiveMaximum"))
    out: list[tuple[Any, str]] = []
    if lo is not None:
        below = lo if "exclusiveMinimum" in node else lo - max(1, abs(lo))
        op = ">" if "exclusiveMinimum" in node else ">="
        out.append((int(below) if integer else float(below), f"must be {op} {_fmt(lo)}"))
    if hi is not None:
        above = hi if "exclusiveMaximum" in node else hi + max(1, abs(hi))
        op = "<" if "exclusiveMaximum" in node else "<="
        out.append((int(above) if integer else float(above), f"must be {op} {_fmt(hi)}"))
    what = "is not an integer" if integer else "is not a finite number"
    allowed = _interval(node)
    for x in (float("nan"), float("inf"), float("-inf"), 1e300 if integer else None):
        if x is not None:
            out.append((x, what + (f"; allowed: {allowed}" if allowed else "")))
    return out


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(x)


def _interval(node: dict[str, Any]) -> str:
    lo = node.get("minimum", node.get("exclusiveMinimum"))
    hi = node.get("maximum", node.get("exclusiveMaximum"))
    if lo is not None and hi is not None:
        left = "(" if "exclusiveMinimum" in node else "["
        right = ")" if "exclusiveMaximum" in node else "]"
        return f"{left}{_fmt(lo)}, {_fmt(hi)}{right}"
    if lo is not None:
        return f"{'>' if 'exclusiveMinimum' in node else '>='} {_fmt(lo)}"
    if hi is not None:
        return f"{'<' if 'exclusiveMaximum' in node else '<='} {_fmt(hi)}"
    return ""


RANGE_CASES = [
    (path, kind, value, says) for path, node, kind in NUMBERS for value, says in _bad_values(node)
]


@pytest.mark.parametrize(
    ("path", "kind", "value", "says"),
    RANGE_CASES,
    ids=[f"{_dotted(p)}{'-' + k if k else ''}={v!r}" for p, k, v, _ in RANGE_CASES],
)
def test_each_number_out_of_range_or_not_finite_is_one_line_with_field_value_and_range(
    tmp_path: Path,
    minimal: dict[str, Any],
    path: tuple[str | int, ...],
    kind: str | None,
    value: Any,
    says: str,
) -> None:
    data = _full(minimal, tmp_path)
    dotted = _set(data, path, kind, value, tmp_path)
    with pytest.raises(ConfigError) as info:
        validate(data, base=tmp_path)
    (line,) = info.value.problems
    assert line.startswith(f"{dotted}: {value!r} {says}"), line  # (a unit may follow)


def test_the_written_out_defaults_are_a_valid_config(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    """(the base of the range cases above, and their examples)"""
    data = _full(minimal, tmp_path)
    assert validate(data, base=tmp_path) == load(_file(tmp_path, minimal))
    for key, example in EXAMPLES.items():
        if key in ("lissajous", "raster", "waypoints"):
            trial = _with(data, "control.modes", {"autonomous": {"trajectory": example}})
            trial["control"]["initial_mode"] = "autonomous"
        else:
            trial = _with(data, key, example)
            if key == "surface.roll_axis":
                trial["control"]["stiffness"] = [*trial["control"]["stiffness"], 50.0]
        validate(trial, base=tmp_path)


# ---- the control socket's path --------------------------------------------------------


def _symlink(d: Path) -> Path:
    (d / "ln").symlink_to(d / "f")
    return d / "ln"


def _dangling(d: Path) -> Path:
    (d / "ln").symlink_to(d / "gone")
    return d / "ln"


def _long_path(tmp_path: Path, size: int) -> Path:
    """A path of ``size`` bytes in ``tmp_path`` (whose directory exists)."""
    return tmp_path / ("s" * (size - len(os.fsencode(tmp_path)) - 1))


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda d: d / "no" / "ctl.sock", r"no such directory .*/no$"),
        (lambda d: d / "f" / "ctl.sock", r"not a directory: .*/f$"),  # (f: a file)
        (lambda d: d / "f", r"a file is there, not a socket; left as it is"),
        (lambda d: d, r"a directory is there, not a socket; left as it is"),
        (lambda d: _long_path(d, 108), r"108 bytes; a Unix socket's path holds at most 107"),
        (_symlink, r"a symbolic link to .*/f is there, not a socket; left as it is"),
        (_dangling, r"a symbolic link to .*/gone is there, not a socket; left as it is"),
    ],
    ids=[
        "missing-directory",
        "parent-a-file",
        "a-file",
        "a-directory",
        "too-long",
        "a-symlink",
        "a-dangling-symlink",
    ],
)
def test_a_control_socket_that_cannot_be_bound_is_refused_at_config_check(
    installed: Path,
    tmp_path: Path,
    minimal: dict[str, Any],
    make: Any,
    match: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "f").write_text("keep me\n")
    sock = make(tmp_path)
    p = _file(installed, _with(minimal, "control_socket", str(sock)), "bad.yaml")
    assert main(["config", "check", str(p)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert re.search(rf"^meshimp: error: control_socket: {re.escape(str(sock))}: {match}", line)
    assert (tmp_path / "f").read_text() == "keep me\n"  # untouched


def test_a_free_path_a_stale_socket_and_a_runtime_directory_are_accepted(
    tmp_path: Path, minimal: dict[str, Any]
) -> None:
    """A free path in an existing directory, a socket left by a previous run (the
    service removes it if nobody listens), the longest path there is room for, and one
    in a directory of /run that systemd's RuntimeDirectory= makes when the unit starts
    (deploy/meshimp.service)."""
    import socket

    stale = tmp_path / "stale.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.bind(str(stale))
    for path in (
        tmp_path / "ctl.sock",
        stale,
        _long_path(tmp_path, 107),
        Path("/run/meshimp-not-made-yet/ctl.sock"),
    ):
        cfg = validate(_with(minimal, "control_socket", str(path)), base=tmp_path)
        assert cfg.control_socket == path


# ---- python-can's options -------------------------------------------------------------

# PCAN's CAN FD bit timing at 1 and 5 Mbit/s (docs/protocol.md, "python-can")
PCAN_TIMING = {
    "f_clock_mhz": 80,
    "nom_brp": 1,
    "nom_tseg1": 63,
    "nom_tseg2": 16,
    "nom_sjw": 16,
    "data_brp": 1,
    "data_tseg1": 11,
    "data_tseg2": 4,
    "data_sjw": 4,
}


def _python_can(minimal: dict[str, Any], **bus: Any) -> dict[str, Any]:
    return {**minimal, "bus": {"transport": "python-can", "interface": "virtual", **bus}}


@pytest.mark.parametrize(
    ("bus", "expected"),
    [
        (
            {"options": {"bitrate": float("nan")}},
            "bus.options.bitrate: nan; set by bus.bitrate_nominal, not here",
        ),
        (
            {"options": {"data_bitrate": "fast"}},
            "bus.options.data_bitrate: 'fast'; set by bus.bitrate_data, not here",
        ),
        ({"options": {"fd": False}}, "bus.options.fd: False; set by the transport (always CAN FD)"),
        (
            {"options": {"rx_queue_size": float("inf")}},
            "bus.options.rx_queue_size: inf is not a finite number",
        ),
        (
            {"options": {"f_clock_mhz": "80"}},
            "bus.options.f_clock_mhz: '80' must be a positive integer (a bit-timing value)",
        ),
        (
            {"options": {"nom_brp": 1.5}},
            "bus.options.nom_brp: 1.5 must be a positive integer (a bit-timing value)",
        ),
        (
            {"options": {"data_sjw": 0}},
            "bus.options.data_sjw: 0 must be a positive integer (a bit-timing value)",
        ),
        (
            {"options": {"nom_tseg1": True}},
            "bus.options.nom_tseg1: True must be a positive integer (a bit-timing value)",
        ),
        ({"options": {"port": 70000}}, "bus.options.port: 70000 must be an integer in [1, 65534]"),
        (
            {"options": {"extra": {"a": 1}}},
            "bus.options.extra: {'a': 1}; expected a number, a string, true/false, null or a "
            "list of them",
        ),
        (
            {"options": {**PCAN_TIMING, "data_tseg1": 15}},
            "bus.options: the bit timing makes 1 / 4 Mbit/s; bus.bitrate_nominal / "
            "bus.bitrate_data say 1 / 5 Mbit/s (the bus load is checked at those)",
        ),
        (
            {"interface": "peak"},
            "bus.interface: 'peak' is not a python-can interface; valid: ",
        ),
    ],
    ids=lambda x: next(iter(x.get("options", x))) if isinstance(x, dict) else None,
)
def test_python_can_options_are_checked_as_python_can_reads_them(
    tmp_path: Path, minimal: dict[str, Any], bus: dict[str, Any], expected: str
) -> None:
    with pytest.raises(ConfigError) as info:
        validate(_python_can(minimal, **bus), base=tmp_path)
    (line,) = info.value.problems
    assert line.startswith(expected), line


def test_python_can_options_it_reads_pass_through(tmp_path: Path, minimal: dict[str, Any]) -> None:
    options = {**PCAN_TIMING, "rx_queue_size": 64, "app_name": "meshimp", "auto_reset": True}
    cfg = validate(_python_can(minimal, options=options), base=tmp_path)
    assert cfg.bus.options == options
    cfg = validate(_python_can(minimal, options={"port": 43113, "hop_limit": 1}), base=tmp_path)
    assert cfg.bus.options["port"] == 43113


def test_config_check_catches_a_python_can_option(
    installed: Path, minimal: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    p = _file(installed, _python_can(minimal, options={"nom_brp": 0.5}), "bad.yaml")
    p.write_text(p.read_text())
    assert main(["config", "check", str(p)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("meshimp: error: bus.options.nom_brp: 0.5 must be a positive integer")


# ---- what config check sees that the schema cannot ------------------------------------


def test_a_control_socket_a_live_service_listens_on_is_refused_at_config_check(
    installed: Path, tmp_path: Path, minimal: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """A second service would take over a live service's socket or fail at start:
    ``config check`` says so; a stale socket (nobody listening) passes and is kept
    (the service removes it when it starts, config check touches nothing)."""
    import socket

    live, stale = tmp_path / "live.sock", tmp_path / "stale.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listening:
        listening.bind(str(live))
        listening.listen(1)
        p = _file(installed, _with(minimal, "control_socket", str(live)), "live.yaml")
        assert main(["config", "check", str(p)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == f"meshimp: error: control_socket: another process is listening on {live}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.bind(str(stale))
    p = _file(installed, _with(minimal, "control_socket", str(stale)), "stale.yaml")
    assert main(["config", "check", str(p)]) == 0
    assert stale.is_socket()


def test_a_control_socket_under_the_home_directory_is_expanded_as_the_key_file_is(
    installed: Path, tmp_path: Path, minimal: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``~`` names the home directory in key_file, model and mesh: in control_socket it
    was a folder named '~' beside the config file ('no such directory .../~')."""
    monkeypatch.setenv("HOME", str(tmp_path))
    cfg = load(_file(installed, _with(minimal, "control_socket", "~/ctl.sock"), "home.yaml"))
    assert cfg.control_socket == tmp_path / "ctl.sock"


def test_a_control_socket_whose_listener_does_not_accept_is_refused_at_once(
    installed: Path, tmp_path: Path, minimal: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """A process listening without accepting (hung, or another user's, its backlog
    full): config check's probe blocked in connect() for as long as it listened."""
    import socket
    import threading

    live = tmp_path / "full.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listening:
        listening.bind(str(live))
        listening.listen(0)
        queued = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        queued.connect(str(live))  # the backlog full
        p = _file(installed, _with(minimal, "control_socket", str(live)), "full.yaml")
        codes: list[int] = []
        check = threading.Thread(target=lambda: codes.append(main(["config", "check", str(p)])))
        check.start()
        check.join(10.0)
        hung = check.is_alive()
        queued.close()
    check.join()
    assert not hung and codes == [2]
    (line,) = capsys.readouterr().err.splitlines()
    assert line == f"meshimp: error: control_socket: another process is listening on {live}"


@pytest.mark.parametrize("tree", ["/proc", "/sys", "/dev", "/dev/fd/.."])
def test_a_control_socket_in_the_kernels_trees_is_refused_naming_the_field(
    tree: str, minimal: dict[str, Any]
) -> None:
    """/proc, /sys and /dev are the kernel's (as root a socket can be bound in /dev,
    and nothing of the service belongs there); /dev/shm is a tmpfs for files."""
    path = f"{tree}/meshimp-ctl.sock"
    with pytest.raises(ConfigError) as exc:
        validate(_with(minimal, "control_socket", path))
    assert str(exc.value).startswith(f"control_socket: {path}: under /"), exc.value
    assert "the kernel's" in str(exc.value)
    ok = validate(_with(minimal, "control_socket", "/dev/shm/meshimp-ctl.sock"))
    assert ok.control_socket == Path("/dev/shm/meshimp-ctl.sock")


def test_a_drive_watchdog_shorter_than_a_period_is_refused_at_config_check(
    installed: Path, minimal: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """The rule ``meshimp sim`` applies (``EmulatorConfig``), said by config check too
    for a file with an emulator section; without one (a real arm's) the emulator's
    defaults are no part of it."""
    data = _with(_with(minimal, "control.rate_hz", 250), "emulator.t_wd", 0.003)
    assert main(["config", "check", str(_file(installed, data, "twd.yaml"))]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("meshimp: error: emulator.t_wd: 0.003 s is shorter than one period")
    assert "rate_hz 250 (0.004 s)" in line
    real_arm = _with(minimal, "control.rate_hz", 250)
    assert main(["config", "check", str(_file(installed, real_arm, "arm.yaml"))]) == 0


@pytest.mark.parametrize(
    ("mode", "content", "says"),
    [(0o644, b"k" * 64, "has mode 644"), (0o600, b"short", "key has 5 bytes, need >= ")],
)
def test_a_udp_key_the_service_would_refuse_is_refused_by_the_check(
    tmp_path: Path, minimal: dict[str, Any], mode: int, content: bytes, says: str
) -> None:
    """The check reads the key as ``meshimp run`` does: a world-readable or short key is
    refused here, not first at start."""
    key = Path(minimal["bus"]["key_file"])
    key.write_bytes(content)
    key.chmod(mode)
    (line,) = _refused(_file(tmp_path, minimal)).problems
    assert line.startswith("bus.key_file: UDP key file ") and says in line, line


# ---- YAML merge keys (yaml.org/type/merge.html) ---------------------------------------


def _yaml(text: str) -> Any:
    return parse_yaml(text, "m.yaml")


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # one mapping merged
        ("a: &a {kk: 1, d: 2}\nb: {<<: *a}\n", {"kk": 1, "d": 2}),
        # a list of mappings: an earlier one's key wins (one- and many-letter names alike)
        (
            "a: &a {kk: 1, d: 1}\nc: &c {kk: 3, d: 3, z: 3}\nb: {<<: [*a, *c]}\n",
            {"kk": 1, "d": 1, "z": 3},
        ),
        ("b:\n  <<: [{rate_hz: 1000}, {rate_hz: 3000}]\n", {"rate_hz": 1000}),
        # a key written in the mapping wins over a merged one, before or after the <<
        ("a: &a {kk: 1, d: 1}\nb: {<<: *a, kk: 2, d: 2}\n", {"kk": 2, "d": 2}),
        ("a: &a {kk: 1, d: 1}\nb: {kk: 2, d: 2, <<: *a}\n", {"kk": 2, "d": 2}),
        # a merged mapping that merges in turn: its own keys win inside it, as here
        (
            "a: &a {kk: 1, d: 1, y: 1}\nm: &m {<<: *a, kk: 2, d: 2}\nb: {<<: *m, y: 3}\n",
            {"kk": 2, "d": 2, "y": 3},
        ),
        ("a: &a {kk: 1}\nm: &m {<<: *a}\nb: {<<: [*m, {kk: 5, e: 5}]}\n", {"kk": 1, "e": 5}),
    ],
    ids=["one", "list", "list-named", "override", "override-before", "nested", "nested-list"],
)
def test_a_merge_has_the_meaning_yaml_gives_it(text: str, expected: dict[str, Any]) -> None:
    """Keys written in a mapping override merged ones; of a list of merged mappings, the
    earlier overrides the later (PyYAML 6.0.4 lets the later win unless the name is
    one letter, yaml/pyyaml#953, and drops a merged mapping's own one-letter key)."""
    assert _yaml(text)["b"] == expected


def test_a_merged_mapping_keeps_its_order_in_the_mapping() -> None:
    """(the first mode configured is the initial one: order is read)"""
    got = _yaml("a: &a {x1: 1, x2: 2}\nb: {y1: 0, <<: *a, y2: 3}\n")["b"]
    assert list(got) == ["y1", "x1", "x2", "y2"]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("b:\n  <<: 1\n", r"m\.yaml:2: .*, not 1$"),
        ("b:\n  <<:\n", r"m\.yaml:2: .*, not nothing$"),
        ("b:\n  <<: [{kk: 1},\n    2]\n", r"m\.yaml:2: .*, not 2 \(line 3\)$"),
        ("b:\n  <<: [{kk: 1}, [2]]\n", r"m\.yaml:2: .*, not a list$"),
        ("a: &a x\nb:\n  <<: *a\n", r"m\.yaml:3: .*, not x \(line 1\)$"),
    ],
)
def test_a_merge_of_what_is_not_a_mapping_is_refused_by_line(text: str, match: str) -> None:
    """(the line of the <<, and that of what it merges if another: an alias's anchor)"""
    with pytest.raises(ConfigError, match=r"^m\.yaml:\d+: a merge \(<<\) takes a mapping") as e:
        _yaml(text)
    assert re.search(match, str(e.value)), e.value


def test_a_merge_of_a_mapping_it_is_part_of_is_refused() -> None:
    """(which has no meaning: its keys would be those it has after the merge)"""
    with pytest.raises(ConfigError, match=r"^m\.yaml:2: a merge \(<<\) of a mapping it is part"):
        _yaml("a: &a\n  <<: *a\n  kk: 1\n")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            "a: &a {kk: 1}\nb:\n  <<: *a\n  kk: 2\n  kk: 3\n",
            r"^b: kk given twice \(lines 4 and 5\)",
        ),
        ("a: &a {kk: 1}\nb:\n  <<: *a\n  <<: {kk: 2}\n", r"^b: << given twice \(lines 3 and 4\)"),
        ("b:\n  <<: {kk: 1, kk: 2}\n", r"^b: kk given twice \(lines 2 and 2\)"),
    ],
)
def test_a_key_written_twice_beside_a_merge_is_still_refused(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _yaml(text)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("b:\n  <<: {rate_hz: 03000}\n", r"^m\.yaml:2: 03000 reads as an octal"),
        ("b:\n  <<: [{kk: 1}, {on: 1}]\n", r"^m\.yaml:2: on reads as a boolean"),
        ("b:\n  <<:\n    t: 50:00\n", r"^m\.yaml:3: 50:00 reads as a base 60"),
        ("b:\n  <<: {kk: 1" + "0" * 5000 + "}\n", r"^m\.yaml:2: an integer of 5001 digits"),
    ],
)
def test_yaml_11_readings_are_refused_inside_a_merged_mapping(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _yaml(text)


@pytest.mark.parametrize(
    "merges",
    ["b:\n" + "  - <<: *a\n" * 3000, f"b: {{<<: [{', '.join(['*a'] * 1000)}]}}\n"],
    ids=["into-many-mappings", "many-times-into-one"],
)
def test_merges_that_expand_without_end_are_refused_quickly(merges: str) -> None:
    """Each merge copies its keys: a mapping of many keys merged into many mappings is
    quadratic in the file's size (a 1 MB file, 10**9 keys to construct and validate);
    merged many times into one it copies nothing new, and the work is as large (a list
    of 10**5 aliases of 3000 keys took 82 s)."""
    keys = ", ".join(f"k{i}: 0" for i in range(3000))
    text = f"a: &a {{{keys}}}\n{merges}"
    with pytest.raises(
        ConfigError, match=r"^m\.yaml:\d+: merges \(<<\) give more than [\d,]+ keys"
    ):
        _yaml(text)


MERGED = """\
# the autonomous config, its shared settings written once
robot:
  model: robots/miro.xml
surface:
  mesh: phantoms/torso.obj
  position: [0.55, 0.0, 0.0]
control:
  rate_hz: 3000
  stiffness: [2500, 2500, 1000, 50, 50]
  initial_mode: autonomous
  modes:
    autonomous:
      trajectory: &scan {type: lissajous, amplitude: 0.045, omega0: 0.12, d0: -0.003}
    hands_on: &near {d: -0.003}
    teleop: {<<: *near, v_max: 0.03, deadman: 0.2}
    mesh_ff: &ff
      feedforward_n: 2.0
      trajectory: {<<: *scan, d0: 0.0}
    cartesian_ff:
      <<: *ff
      cartesian_stiffness: [2500, 2500, 0, 50, 50, 50]
bus:
  transport: udp
  local: [127.0.0.1, 47001]
  peer: [127.0.0.1, 47002]
  key_file: ~/.config/meshimp/udp.key
"""


def test_a_config_with_merges_is_the_config_written_out(
    installed: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """(autonomous.yaml, the trajectories and the distance written once)"""
    merged = installed / "merged.yaml"
    merged.write_text(MERGED)
    assert load(merged) == load(installed / "autonomous.yaml")
    assert main(["config", "check", str(merged)]) == 0
    assert "OK: 3000 Hz over udp" in capsys.readouterr().out


def test_experiment_set_reads_a_merge_as_a_file_does() -> None:
    from meshimp.cli.experiment import overrides
    from meshimp.experiment import OverrideError

    got = overrides(
        ["control={<<: [{rate_hz: 1000, ramp_time: 1}, {rate_hz: 3000}], ramp_time: 2}"]
    )
    assert got == {"control": {"rate_hz": 1000, "ramp_time": 2}}
    with pytest.raises(OverrideError, match=r"VALUE:1: a merge \(<<\) takes a mapping"):
        overrides(["control={<<: 1}"])
    with pytest.raises(OverrideError, match=r"given twice"):
        overrides(["control={<<: {rate_hz: 1}, ramp_time: 1, ramp_time: 2}"])
