"""Every watchdog and limit has a sane range in the service config: out of range is
refused with the field, the value and the range (issue 15, section 2)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from meshimp.bridge.service import Lifecycle
from meshimp.bridge.udp import write_key
from meshimp.config import path
from meshimp.schema import ConfigError, validate
from tests.test_service import RATE, _active
from tests.test_user_errors import _meshimp, _one_clear_line


def _config(**dotted: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "robot": {"model": str(path("robots/miro.xml"))},
        "surface": {"mesh": str(path("phantoms/torso.obj"))},
        "bus": {"transport": "inproc"},
    }
    for key, value in dotted.items():
        *head, last = key.split("__")
        node = data
        for part in head:
            node = node.setdefault(part, {})
        node[last] = value
    return data


def _refused(**dotted: Any) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        validate(_config(**dotted))
    return exc.value.problems


RANGES = [
    ({"control__rate_hz": 50.0}, "control.rate_hz: 50.0 must be >= 100"),
    ({"control__rate_hz": 5000.0}, "control.rate_hz: 5000.0 must be <= 4000"),
    ({"watchdog__missed_cycles": 0}, "watchdog.missed_cycles: 0 must be >= 1"),
    ({"watchdog__missed_cycles": 128}, "watchdog.missed_cycles: 128 must be <= 100"),
    ({"watchdog__wait_factor": 0.5}, "watchdog.wait_factor: 0.5 must be >= 1"),
    ({"watchdog__wait_factor": 20000.0}, "watchdog.wait_factor: 20000.0 must be <= 10000"),
    ({"watchdog__overrun_budget": 0.0}, "watchdog.overrun_budget: 0.0 must be > 0"),
    ({"watchdog__overrun_budget": 2.0}, "watchdog.overrun_budget: 2.0 must be <= 1"),
    ({"watchdog__overrun_consecutive": 0}, "watchdog.overrun_consecutive: 0 must be >= 1"),
    ({"watchdog__enable_timeout": 0.001}, "watchdog.enable_timeout: 0.001 must be >= 0.01"),
    ({"watchdog__enable_timeout": 60.0}, "watchdog.enable_timeout: 60.0 must be <= 10"),
    ({"watchdog__duplicate_cycles": 0}, "watchdog.duplicate_cycles: 0 must be >= 1"),
    ({"watchdog__out_of_order_cycles": 101}, "watchdog.out_of_order_cycles: 101 must be <= 100"),
    ({"watchdog__heartbeat_timeout": 0.01}, "watchdog.heartbeat_timeout: 0.01 must be >= 0.02"),
    ({"watchdog__tau_max": [400.0] + [50.0] * 6}, "watchdog.tau_max[0]: 400.0 must be <= 327"),
    ({"watchdog__tau_max": [50.0] * 6 + [0.0]}, "watchdog.tau_max[6]: 0.0 must be > 0"),
    (
        {"control__tau_rate_max": [1000.0] * 6 + [0.0]},
        "control.tau_rate_max[6]: 0.0 must be > 0",
    ),
    (
        {"watchdog__wait_factor": 5000.0},
        "watchdog.wait_factor: 5000.0 periods at 3000 Hz wait 1.66667 s for a state; "
        "allowed: <= 1 s (wait_factor <= 3000)",
    ),
    (
        {"control__stiffness": [2500.0, 2500.0, 1000.0, 0.0, 50.0]},
        "control.stiffness[3]: an orientation stiffness of 0 leaves the probe free to tilt "
        "about eps1; allowed: > 0, or 0 with control.free_orientation: true",
    ),
    (
        {"control__stiffness": [20000.0, 2500.0, 1000.0, 50.0, 50.0]},
        "control.stiffness[0]: 20000.0 must be <= 10000 (N/m)",
    ),
    (
        {"control__stiffness": [2500.0, 2500.0, 1000.0, 50.0, 600.0]},
        "control.stiffness[4]: 600.0 must be <= 500 (Nm/rad)",
    ),
]


@pytest.mark.parametrize(("dotted", "line"), RANGES, ids=[r[1].split(":")[0] for r in RANGES])
def test_out_of_range_is_refused_with_field_value_and_range(
    dotted: dict[str, Any], line: str
) -> None:
    assert _refused(**dotted) == [line]


def test_the_edges_of_each_range_are_accepted() -> None:
    cfg = validate(
        _config(
            control__rate_hz=100.0,
            watchdog__missed_cycles=100,
            watchdog__wait_factor=100.0,  # 1 s at 100 Hz
            emulator__timing="lockstep",  # (a streaming arm: SEQ_AMBIGUOUS periods)
            watchdog__overrun_budget=1.0,
            watchdog__enable_timeout=10.0,
            watchdog__heartbeat_timeout=1.0,
            watchdog__tau_max=[327.0] * 7,
        )
    )
    assert cfg.watchdog.missed_cycles == 100 and cfg.watchdog.tau_max == (327.0,) * 7


def test_a_zero_orientation_stiffness_is_accepted_when_the_config_says_so() -> None:
    cfg = validate(
        _config(
            control__stiffness=[2500.0, 2500.0, 1000.0, 0.0, 0.0], control__free_orientation=True
        )
    )
    assert cfg.control.stiffness[3:] == (0.0, 0.0)


def test_config_check_says_it_in_one_line_and_exits_2(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(_config(watchdog__missed_cycles=255)))
    run = _meshimp("config", "check", str(f))
    _one_clear_line(run, "watchdog.missed_cycles: 255 must be <= 100")


# at 3000 Hz one torque quantum (protocol.TAU_QUANTUM, 0.01 Nm) a cycle is 30 Nm/s: a rate
# limit below it would leave the wire's torque unable to change (the bridge refuses it)
SUB_QUANTUM = (
    "watchdog.tau_rate_max: [1000.0, 1000.0, 1000.0, 1000.0, 1000.0, 1000.0, 29.0] is below one "
)
SUB_QUANTUM_TAIL = (
    "torque quantum (0.01 Nm) a cycle at 3000 Hz at joint index(es) [6]: the torque on the "
    "wire could never change; allowed: >= 30 Nm/s on every joint"
)


@pytest.mark.parametrize(
    "control",
    [None, [1000.0] * 6 + [29.0]],  # alone (tighter than the controller too), and with it
    ids=["below-the-controller", "equal-to-the-controller"],
)
def test_a_rate_limit_below_one_quantum_a_cycle_is_refused(control: list[float] | None) -> None:
    dotted: dict[str, Any] = {"watchdog__tau_rate_max": [1000] * 6 + [29.0]}
    if control is not None:
        dotted["control__tau_rate_max"] = control
    assert _refused(**dotted) == [SUB_QUANTUM + SUB_QUANTUM_TAIL]


def test_a_rate_limit_of_one_quantum_a_cycle_is_accepted_and_the_bridge_builds() -> None:
    from meshimp.bridge.inproc import InprocTransport
    from meshimp.bridge.service import ServiceLoop

    at_one = [30.0] * 7
    cfg = validate(_config(watchdog__tau_rate_max=at_one, control__tau_rate_max=at_one))
    ours, _ = InprocTransport.pair()
    ServiceLoop(ours, None, cfg.control.rate_hz, cfg.watchdog)  # type: ignore[arg-type]


def test_config_check_refuses_a_sub_quantum_rate_in_one_line(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(_config(watchdog__tau_rate_max=[1000] * 6 + [29.0])))
    _one_clear_line(_meshimp("config", "check", str(f)), SUB_QUANTUM + SUB_QUANTUM_TAIL)


WIDE = (
    "watchdog.wait_factor: 300.0 periods a window, 3 windows (watchdog.missed_cycles): "
    "a streaming arm silent for 901 periods is not FAULTed, and past 128 the 8-bit seq "
    "wraps unseen (256 states lost read as a duplicate); allowed: 1 + missed_cycles * "
    "wait_factor <= 128, or more for the lockstep emulator (emulator.timing: lockstep) on "
    "a bus only it can be on (inproc, UDP to a loopback address, vcan, python-can's virtual "
    "or udp_multicast)"
)


def test_a_window_wider_than_the_seq_is_refused_for_a_streaming_arm() -> None:
    """1 + missed_cycles * wait_factor > SEQ_AMBIGUOUS: 256 states lost inside the windows
    read as a duplicate (the red team's burst: still ACTIVE, no miss counted), so a
    streaming arm's config refuses it, naming both fields; the lockstep emulator's may."""
    assert _refused(watchdog__wait_factor=300.0) == [WIDE]
    assert _refused(watchdog__wait_factor=300.0, emulator__timing="realtime") == [WIDE]
    validate(_config(watchdog__wait_factor=42.0))  # 1 + 3 * 42 = 127
    validate(_config(watchdog__wait_factor=1.0, watchdog__missed_cycles=100))
    validate(_config(watchdog__wait_factor=300.0, emulator__timing="lockstep"))
    # (timing's default, lockstep, does not count: a real arm's config may carry an
    # emulator section for its start pose alone)
    assert _refused(watchdog__wait_factor=300.0, emulator__wait_s=0.1) == [WIDE]
    # (one digit past what :g showed: 128 periods said while the limit was passed)
    (over,) = _refused(watchdog__wait_factor=42.33334)
    assert "silent for 128.00002 periods" in over


@pytest.mark.parametrize(
    "bus",
    [
        {"transport": "socketcan", "channel": "can0"},
        {"transport": "python-can", "interface": "pcan", "channel": "PCAN_USBBUS1"},
        {"transport": "python-can", "interface": "socketcan", "channel": "can1"},
        {"transport": "udp", "peer": ["192.168.1.20", 47002]},
        {"transport": "udp", "peer": ["robot.local", 47002]},
    ],
    ids=["socketcan", "pcan", "python-can-socketcan", "udp-lan", "udp-name"],
)
def test_an_emulator_section_does_not_widen_a_real_arms_window(
    bus: dict[str, Any], tmp_path: Path
) -> None:
    """demo.yaml with its bus changed to the robot's (the red team's: can0, config check
    OK, 901 periods of silence): the emulator section says how ``meshimp sim`` runs, not
    what is at the other end of a bus a real arm can be on."""
    if bus["transport"] == "udp":
        write_key(tmp_path / "k.key")
        bus = {**bus, "local": ["127.0.0.1", 47001], "key_file": str(tmp_path / "k.key")}
    data = _config(watchdog__wait_factor=300.0, emulator__timing="lockstep")
    with pytest.raises(ConfigError) as exc:
        validate({**data, "bus": bus})
    assert exc.value.problems == [WIDE]


@pytest.mark.parametrize(
    "bus",
    [
        {"transport": "socketcan", "channel": "vcan0"},
        {"transport": "udp", "peer": ["127.0.0.1", 47002]},
        {"transport": "udp", "peer": ["127.0.0.2", 47002]},
        {"transport": "udp", "peer": ["localhost", 47002]},
        {"transport": "python-can", "interface": "virtual"},
        {"transport": "python-can", "interface": "udp_multicast", "channel": "239.74.163.2"},
    ],
    ids=["vcan", "loopback", "loopback-2", "localhost", "virtual", "udp_multicast"],
)
def test_the_lockstep_emulators_buses_keep_its_wide_window(
    bus: dict[str, Any], tmp_path: Path
) -> None:
    if bus["transport"] == "udp":
        write_key(tmp_path / "k.key")
        bus = {**bus, "local": ["127.0.0.1", 47001], "key_file": str(tmp_path / "k.key")}
    data = _config(watchdog__wait_factor=300.0, emulator__timing="lockstep")
    assert validate({**data, "bus": bus}).watchdog.wait_factor == 300.0


def test_the_widest_window_allowed_faults_on_a_burst_the_seq_would_hide() -> None:
    """At 1 + missed_cycles * wait_factor = 127 periods, 256 states lost (their periods
    passing: 85 ms at 3 kHz) FAULT the service before the seq's wrap can hide them."""
    loop, arm = _active(missed_cycles=3, wait_factor=42.0)
    assert loop.state is Lifecycle.ACTIVE
    arm.seq += 256
    time.sleep(256 / RATE)
    for _ in range(3):
        arm.send_state()
        loop.run_cycle()
    assert loop.state is Lifecycle.FAULT
    assert "consecutive cycles" in (loop.status.last_fault or "")
