"""Red team, session 16: a careless operator's robot, bus and watchdog settings, through
the real loader, ``meshimp config check`` and ``meshimp run``. Each must refuse with one
line naming the field and the value (cut short), exit 2, no traceback. The tests under
"Found" failed on the code before their fix."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from meshimp.cli import main
from meshimp.loopback import free_port
from meshimp.schema import ConfigError, load
from tests.test_config_schema import installed  # noqa: F401 (a fixture)
from tests.test_redteam_s15_config import _check, _config, _process, shipped  # noqa: F401

MIRO_LIMITS = (80.0, 80.0, 60.0, 60.0, 30.0, 30.0, 20.0)  # Nm, config/robots/miro.xml
BUS = "  local: [127.0.0.1, 47001]\n  peer: [127.0.0.1, 47002]"


def _watchdog(shipped: Path, tau_max: list[float]) -> Path:  # noqa: F811
    return _config(shipped, tail=f"watchdog:\n  tau_max: {tau_max}\n")


def _bus(shipped: Path, local: str, peer: str) -> Path:  # noqa: F811
    return _config(shipped, BUS, f"  local: {local}\n  peer: {peer}")


# ---- Found ------------------------------------------------------------------------------


def test_a_watchdog_clamp_above_the_models_effort_limits_is_refused(
    shipped: Path,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A bench's 50 Nm on every joint: the controller's limiter stops at the model's
    limits first, so the bridge's clamp never acts, and behind a faulty limiter it would
    pass 50 Nm to a joint the model says takes 20. Refused, one line a joint."""
    lines = _check(capsys, _watchdog(shipped, [50.0] * 7))
    assert len(lines) == 3, lines
    for line, (i, limit) in zip(lines, [(4, 30), (5, 30), (6, 20)], strict=True):
        assert line.startswith(
            f"watchdog.tau_max[{i}]: 50.0 Nm is above the effort limit of joint {i + 1} "
            f"('joint{i + 1}') in robot.model, {limit} Nm: "
        ), line
        assert line.endswith(f"allowed: <= {limit} Nm (none: the model's limits)"), line
    # at the model's limits, and below them (a tighter bench clamp), it passes
    for tau_max in (list(MIRO_LIMITS), [10.0] * 7):
        assert main(["config", "check", str(_watchdog(shipped, tau_max))]) == 0
        capsys.readouterr()


def test_run_refuses_a_watchdog_clamp_above_the_model_in_one_line(
    shipped: Path,  # noqa: F811
) -> None:
    p = _watchdog(shipped, [*MIRO_LIMITS[:6], 20.5])
    r = _process(shipped, "run", "--config", str(p), "--duration", "0.1")
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr, r
    assert r.stderr == (
        "meshimp: error: watchdog.tau_max[6]: 20.5 Nm is above the effort limit of joint 7 "
        "('joint7') in robot.model, 20 Nm: the controller's limiter stops at the model's limits, "
        "so this clamp would never act, and would pass torques the joint cannot take; "
        "allowed: <= 20 Nm (none: the model's limits)\n"
    )


BAD_HOSTS = [  # (bus.local, bus.peer, what the line starts with)
    ("[not a host, 47001]", "[127.0.0.1, 47002]", "bus.local: ['not a host', 47001]: "),
    ("[127.0.0.1, 47001]", "[arm pc, 47002]", "bus.peer: ['arm pc', 47002]: "),
    ("[127.0.0.1, 47001]", "['', 47002]", "bus.peer: ['', 47002]: "),
    ("[-arm, 47001]", "[127.0.0.1, 47002]", "bus.local: ['-arm', 47001]: "),
    ("[127.0.0.1, 47001]", "[300.1.2.3, 47002]", "bus.peer: ['300.1.2.3', 47002]: "),
    ("['::1', 47001]", "[127.0.0.1, 47002]", "bus.local: ['::1', 47001]: an IPv6 address"),
    ("[127.0.0.1, 47001]", "[0.0.0.0, 47002]", "bus.peer: ['0.0.0.0', 47002]: "),
    ("[127.0.0.1, 47001]", "[224.0.0.1, 47002]", "bus.peer: ['224.0.0.1', 47002]: "),
    ("[127.0.0.1, 47001]", "[127.0.0.1, 47001]", "bus.peer: ['127.0.0.1', 47001] is bus.l"),
    ("[127.0.0.1, 0]", "[127.0.0.1, 47002]", "bus.local: ['127.0.0.1', 0]: port 0 lets"),
    ("[127.0.0.1, 47001]", f"['{'a' * 100_000}', 1]", "bus.peer: ['aaaa"),
    # (these four held before)
    ("[47001, 127.0.0.1]", "[127.0.0.1, 47002]", "bus.local: [47001, '127.0.0.1'] must be"),
    ("[127.0.0.1, '47001']", "[127.0.0.1, 47002]", "bus.local[1]: '47001' is not an integ"),
    ("[127.0.0.1, 70000]", "[127.0.0.1, 47002]", "bus.local[1]: 70000 must be <= 65535"),
    ("127.0.0.1:47001", "[127.0.0.1, 47002]", "bus.local: '127.0.0.1:47001' must be [ho"),
]
# well-formed, refused by the machine: a name that does not resolve (``.invalid`` never
# does, RFC 2606), a local address this machine does not have (TEST-NET-1: nobody's)
ABSENT_HOSTS = [
    ("[127.0.0.1, 47001]", "[arm.invalid, 47002]", "bus.peer: ['arm.invalid', 47002]: cannot re"),
    ("[192.0.2.1, 47001]", "[127.0.0.1, 47002]", "bus.local: ['192.0.2.1', 47001]: not an addr"),
]
HOST_IDS = "words space empty hyphen octet ipv6 unspecified-peer multicast-peer local-is-peer"
HOST_IDS += " port-0 100-kB swapped port-text port-range host-colon-port unresolved not-here"


@pytest.mark.parametrize(("local", "peer", "says"), BAD_HOSTS + ABSENT_HOSTS, ids=HOST_IDS.split())
def test_a_bus_host_that_is_no_host_is_refused_naming_the_field(
    shipped: Path,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
    local: str,
    peer: str,
    says: str,
) -> None:
    """What is no IPv4 address nor a host name is refused when the file is read, as
    every other slip; a host the machine does not know, by the check. Before, both
    passed the check and ``meshimp run`` said "UDP ('not a host', 47001) -> ...: Name or
    service not known", naming no field."""
    p = _bus(shipped, local, peer)
    if (local, peer, says) in ABSENT_HOSTS:
        load(p)
    else:
        with pytest.raises(ConfigError):
            load(p)
    (line,) = _check(capsys, p)
    assert line.startswith(says) and len(line) < 400, line[:500]


@pytest.mark.parametrize(
    "channel", ["not a channel", "c" * 100_000, "can/0", "", "can0:1"], ids=str.__len__
)
def test_a_socketcan_channel_no_interface_can_be_named_is_refused_at_load(
    shipped: Path,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
    channel: str,
) -> None:
    """Before, the check passed it and the run said "socketcan: no interface '...' (ip
    link add dev ... type vcan ...)", quoting all of it twice and a command that fails
    too: the kernel names an interface in 1 to 15 bytes, no spaces, '/' or ':'."""
    p = _config(shipped, BUS, f'  channel: "{channel}"')
    p.write_text(p.read_text().replace("transport: udp", "transport: socketcan"))
    (line,) = _check(capsys, p)
    assert line.startswith("bus.channel: '") and len(line) < 300, line[:500]
    assert line.endswith(
        "is no network interface's name (1 to 15 bytes, no spaces, '/' or ':'; can0, vcan0)"
    )


def test_run_names_the_field_of_a_host_that_does_not_resolve(
    shipped: Path,  # noqa: F811
) -> None:
    """Before: "UDP ('arm.invalid', 47002) -> ...: Name or service not known" (the
    addresses, not the field). The run resolves when it opens the link, after the
    controller is built and compiled: a long timeout for a cold kernel cache."""
    p = _bus(shipped, "[127.0.0.1, 47001]", "[arm.invalid, 47002]")
    r = subprocess.run(
        [sys.executable, "-m", "meshimp", "run", "--config", str(p), "--duration", "0.1"],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "HOME": str(shipped.parent / "home")},
    )
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr, r
    assert r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("meshimp: error: bus.peer: ['arm.invalid', 47002]: cannot resolve (")


def test_a_100_kB_tool_frame_is_cut_short_in_its_message(
    shipped: Path,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Before: the robot model's error quoted all 100 kB of the frame's name."""
    p = _config(
        shipped, "model: robots/miro.xml", f"model: robots/miro.xml\n  tool_frame: {'x' * 100_000}"
    )
    (line,) = _check(capsys, p)
    assert re.match(r"robot\.tool_frame: .*miro\.xml: no frame 'x{10,60}\.\.\.x*'; frames", line)
    assert len(line) < 1000, len(line)


# ---- Found: the robot model a careless operator points at ------------------------------


def _urdf(joints: int, effort: float = 50.0) -> str:
    """A chain of ``joints`` revolute joints ending in a ``tool_tip`` link, as URDF."""
    inertial = (
        '<inertial><origin xyz="0 0 0.05"/><mass value="1"/><inertia ixx="0.01" iyy="0.01" '
        'izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    parts = [f'<link name="base">{inertial}</link>']
    parent = "base"
    for i in range(1, joints + 1):
        axis = "0 0 1" if i % 2 else "0 1 0"
        parts += [
            f'<link name="link{i}">{inertial}</link>',
            f'<joint name="joint{i}" type="revolute"><parent link="{parent}"/>'
            f'<child link="link{i}"/><origin xyz="0 0 0.1"/><axis xyz="{axis}"/>'
            f'<limit lower="-2.9" upper="2.9" effort="{effort}" velocity="2.0"/></joint>',
        ]
        parent = f"link{i}"
    parts += [
        '<link name="tool_tip"/>',
        f'<joint name="tip" type="fixed"><parent link="{parent}"/><child link="tool_tip"/>'
        '<origin xyz="0 0 0.14"/></joint>',
    ]
    return '<robot name="arm">' + "".join(parts) + "</robot>"


def _miro(shipped: Path, old: str, new: str) -> str:  # noqa: F811
    text = (shipped / "robots" / "miro.xml").read_text()
    assert old in text, old
    return text.replace(old, new)


VELOCITY = 'data="2.0 2.0 2.2 2.2 2.6 2.6 3.0"'
# (the file's name, its text from the shipped config/, what the line says); all but the
# last failed before (six joints held: only its hint changed, from the locked_joints a
# config cannot set)
ROBOTS = [
    pytest.param(
        "arm.xml",
        lambda c: _urdf(7),
        "arm.xml: URDF (root element <robot>) with the .xml of MJCF; name it .urdf",
        id="urdf-named-xml",
    ),
    pytest.param(
        "miro.urdf",
        lambda c: (c / "robots" / "miro.xml").read_text(),
        "miro.urdf: MJCF (root element <mujoco>) with the .urdf of URDF; name it .xml",
        id="mjcf-named-urdf",
    ),
    pytest.param(
        "arm.xml",
        lambda c: "\ufeff\x00\x01 not xml",
        "arm.xml: cannot parse: not XML (",
        id="not-xml",
    ),
    pytest.param(
        "free.xml",
        lambda c: re.sub(r' actuatorfrcrange="[^"]*"', "", (c / "robots" / "miro.xml").read_text()),
        "free.xml: joints ['joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6', "
        "'joint7'] have no torque limit (MJCF actuatorfrcrange, URDF <limit effort>), got "
        "[inf, inf, inf, inf, inf, inf, inf] Nm",
        id="no-torque-limits",
    ),
    pytest.param(
        "zero.urdf",
        lambda c: _urdf(7, effort=0.0),
        "zero.urdf: joints ['joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6', "
        "'joint7'] have no torque limit",
        id="urdf-effort-0",
    ),
    pytest.param(
        "degrees.xml",
        lambda c: _miro(c, VELOCITY, 'data="115 115 126 126 149 149 172"'),
        "degrees.xml: joint velocity limits must be 7 positive numbers of at most 10 rad/s "
        "(degrees per second are more), got [115.0, 115.0, ",
        id="velocity-in-degrees",
    ),
    pytest.param(
        "words.xml",
        lambda c: _miro(c, VELOCITY, 'data="2.0 2.0 2.2 2.2 2.6 2.6 fast"'),
        "words.xml: velocity_limit data '2.0 2.0 2.2 2.2 2.6 2.6 fast' is not 7 numbers",
        id="velocity-words",
    ),
    pytest.param(
        "six.urdf",
        lambda c: _urdf(6),
        "six.urdf: 6 DoF (['joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6']); "
        "meshimp needs 7 revolute joints",
        id="six-joints",
    ),
]


# what config check passes (pinocchio needs only the joints and the tool frame) and the
# emulator cannot run: MuJoCo on the MJCF's motors, probe tip sphere and F/T sensor (an
# IndexError before)
EMULATED = [  # (the model file, its text given the shipped directory, what the line names)
    ("arm.urdf", lambda d: _urdf(7), "a motor on each joint (0 of 0"),
    ("torn.xml", lambda d: _miro(d, "</mujoco>", ""), "MuJoCo cannot read it"),
    (
        "boxtip.xml",
        lambda d: _miro(d, 'name="probe_tip" type="sphere"', 'name="probe_tip" type="box"'),
        "'probe_tip' a sphere",
    ),
    ("noft.xml", lambda d: _miro(d, '<force name="ft_force" site="flange"/>', ""), "torque sensor"),
    ("nomotor.xml", lambda d: _miro(d, '<motor name="tau7" joint="joint7"/>', ""), "a motor"),
]


@pytest.mark.parametrize(
    ("command", "name", "text", "says"),
    [pytest.param("config", *p.values, id=p.id) for p in ROBOTS]
    + [pytest.param("sim", *e, id=f"sim-{e[0]}") for e in EMULATED],
)
def test_a_robot_model_that_cannot_be_used_is_one_line(
    shipped: Path,  # noqa: F811
    capfd: pytest.CaptureFixture[str],
    command: str,
    name: str,
    text: Callable[[Path], str],
    says: str,
) -> None:
    """Before, a URDF's parser printed its own lines about an MJCF named .urdf to the
    terminal (captured here at the descriptor: ``capfd``), an MJCF without torque limits
    was taken with none (the controller clamped nothing, the bridge at 327 Nm), degrees
    per second were taken for rad/s, a word among the velocity limits was a traceback,
    and ``meshimp sim`` crashed on a model without what the emulator runs."""
    (shipped / "robots" / name).write_text(text(shipped))
    p = _config(shipped, "model: robots/miro.xml", f"model: robots/{name}")
    if command == "config":
        assert main(["config", "check", str(p)]) == 2
    else:
        local, peer = free_port(), free_port()
        p.write_text(
            p.read_text().replace(
                BUS, f"  local: [127.0.0.1, {local}]\n  peer: [127.0.0.1, {peer}]"
            )
        )
        assert main(["sim", "--config", str(p), "--duration", "0.01"]) == 2
    out = capfd.readouterr()
    assert out.out == "" and out.err.count("\n") == 1, out.err
    assert out.err.startswith("meshimp: error: robot.model: ") and says in out.err, out.err


def test_a_seven_joint_urdf_is_a_robot_the_check_takes(
    shipped: Path,  # noqa: F811
    capfd: pytest.CaptureFixture[str],
) -> None:
    (shipped / "robots" / "arm.urdf").write_text(_urdf(7))
    p = _config(shipped, "model: robots/miro.xml", "model: robots/arm.urdf")
    assert main(["config", "check", str(p)]) == 0
    assert capfd.readouterr().err == ""


# ---- The catalogue: what held already --------------------------------------------------

MODEL = "model: robots/miro.xml"
HELD = [  # (replaced, by, appended, the line)
    (MODEL, f"{MODEL}\n  tool_frame: base", "", r"robot\.tool_frame: .* 'base' is not moved by"),
    (MODEL, f"{MODEL}\n  tool_frame: tip", "", r"robot\.tool_frame: .* no frame 'tip'; frames: \["),
    (MODEL, f"{MODEL}\n  tool_mass: 500", "", "robot.tool_mass: 500 must be <= 15$"),  # grams
    (
        "",
        "",
        "watchdog:\n  heartbeat_timeout: 50\n",
        "watchdog.heartbeat_timeout: 50 must be <= 1$",
    ),
]


@pytest.mark.parametrize("slip", HELD, ids=["base", "tip", "g", "ms"])
def test_a_careless_robot_or_watchdog_setting_held(
    shipped: Path,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
    slip: tuple[str, str, str, str],
) -> None:
    *edit, match = slip
    (line,) = _check(capsys, _config(shipped, *edit))
    assert re.match(match, line), line


def test_the_emulators_refusal_quotes_a_hostile_model_path_on_one_line(tmp_path: Path) -> None:
    """A model path with a newline (a hostile or careless file name) is quoted, so that
    the refusal cannot split or forge a line of the log."""
    from types import SimpleNamespace

    from meshimp.hw_sim.emulator import EmulatorModelError, build_model

    p = tmp_path / "arm\nmeshimp: error: forged.xml"
    p.write_text("<mujoco><worldbody/></mujoco>")
    with pytest.raises(EmulatorModelError) as exc:
        build_model(SimpleNamespace(robot=p), None)  # type: ignore[arg-type]
    assert "\n" not in str(exc.value) and "needs 7 hinge joints" in str(exc.value)
