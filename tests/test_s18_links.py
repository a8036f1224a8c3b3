"""The links' seams, session 18: one CAN FD MTU check for the three places that open or
check a CAN link (``check_link``, the socketcan and python-can transports), read in the
process's own network namespace; and ``meshimp run`` closing what it opened when a part
built after the link refuses (a real UDP link)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NoReturn

import can
import numpy as np
import pytest

from meshimp.bridge import transport as transport_
from meshimp.bridge.pythoncan import PythonCanTransport
from meshimp.bridge.socketcan import SocketCanTransport
from meshimp.bridge.telemetry_writer import TelemetryWriter
from meshimp.bridge.transport import BusConfig, TransportError, check_link
from tests.services import ROOT, hil_config

# lo's MTU (65536) as the one CAN FD check words it, naming the field and the fix
LO_NOT_FD = (
    "bus.channel: 'lo': MTU 65536, not CAN FD (72): ip link set lo type can bitrate "
    "1000000 dbitrate 5000000 fd on (vcan: ip link set lo mtu 72)"
)


@pytest.fixture()
def lo_as_can(monkeypatch: pytest.MonkeyPatch) -> None:
    """lo as the kernel reports it, but of CAN's link type (no vcan module here): its
    real MTU, read by the ioctl, is no CAN FD one."""
    real = transport_._interface
    monkeypatch.setattr(
        transport_, "_interface", lambda name: (transport_.ARPHRD_CAN, *real(name)[1:])
    )


def test_check_link_refuses_a_classic_can_interface_for_python_can_too(lo_as_can: None) -> None:
    """python-can always opens CAN FD (``PYTHON_CAN_SET_BY["fd"]``): on its socketcan
    interface a classic-CAN MTU makes the kernel refuse every frame, so check_link says
    so before the build, as it does for the socketcan transport. Before, it passed it."""
    for bus in (
        BusConfig(transport="socketcan", channel="lo"),
        BusConfig(transport="python-can", interface="socketcan", channel="lo"),
    ):
        with pytest.raises(TransportError) as exc:
            check_link(bus, "controller")
        assert str(exc.value) == LO_NOT_FD, bus.transport


def test_the_transports_refuse_a_non_fd_interface_in_the_same_words(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The socketcan transport refuses lo by its MTU before it needs AF_CAN (which this
    kernel has not), and python-can's socketcan interface after its bus opened (a
    virtual bus in its place here), which it shuts down again. Before, each had its own
    line, neither naming bus.channel."""
    with pytest.raises(TransportError) as exc:
        SocketCanTransport("lo")
    assert str(exc.value) == LO_NOT_FD
    opened: list[can.BusABC] = []
    virtual = can.Bus

    def bus(**kwargs: object) -> can.BusABC:
        opened.append(virtual(interface="virtual", protocol=can.CanProtocol.CAN_FD))
        return opened[-1]

    monkeypatch.setattr(can, "Bus", bus)
    with pytest.raises(TransportError) as exc:
        PythonCanTransport("socketcan", "lo")
    assert str(exc.value) == f"python-can interface 'socketcan' on channel 'lo': {LO_NOT_FD}"
    assert len(opened) == 1 and opened[0]._is_shutdown


def _not_here() -> str:
    """An interface /sys lists that a new network namespace has not (it has only lo),
    and the command that runs in one; skips, saying why, where there is none."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1) to make a network namespace")
    if subprocess.run(["unshare", "-n", "true"], capture_output=True).returncode != 0:
        pytest.skip("unshare -n is not permitted here (needs CAP_SYS_ADMIN)")
    names = sorted(set(os.listdir("/sys/class/net")) - {"lo"})
    if not names:
        pytest.skip("no network interface here but lo")
    return names[0]


def test_the_socketcan_transport_reads_the_interface_of_its_own_network_namespace() -> None:
    """/sys/class/net is the namespace's that mounted /sys: in a container or a unit
    with PrivateNetwork= it lists the host's interfaces, which the socket cannot bind.
    Before, the transport read the host's interface's MTU there and refused it by that;
    the kernel's answer in the process's namespace is that there is none."""
    name = _not_here()
    code = (
        "import sys\n"
        "from meshimp.bridge.socketcan import SocketCanTransport\n"
        "from meshimp.bridge.transport import TransportError\n"
        "try:\n"
        "    SocketCanTransport(sys.argv[1])\n"
        "except TransportError as exc:\n"
        "    print(exc)\n"
    )
    run = subprocess.run(
        ["unshare", "-n", sys.executable, "-c", code, name],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith(f"socketcan: no interface '{name}' "), run.stdout
    assert "MTU" not in run.stdout, run.stdout
    assert Path(f"/sys/class/net/{name}/mtu").exists()  # (what it read before)


@pytest.fixture(scope="module")
def controller(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The HIL config's controller, built and compiled once for the module (a build per
    case took minutes on a loaded machine); its ports and key play no part in it."""
    from meshimp.build import build_controller
    from meshimp.schema import load

    cfg = load(hil_config(tmp_path_factory.mktemp("build")))
    built = build_controller(cfg)
    built.warm_up(np.array(cfg.emulator.q_start))
    return built


@pytest.fixture()
def service(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, controller: Any
) -> Iterator[tuple[Any, list[TelemetryWriter]]]:
    """(the HIL config with a control socket, the telemetry writers ``run`` made) for
    ``run.run_service`` in this process, with the module's controller; the signal
    handlers it sets are put back after."""
    from meshimp import run
    from meshimp.schema import load

    monkeypatch.setenv("MESHIMP_LOCK_DIR", str(tmp_path))
    cfg = load(hil_config(tmp_path), {"control_socket": str(tmp_path / "ctl.sock")})
    monkeypatch.setattr(run, "build_controller", lambda _: controller)
    writers: list[TelemetryWriter] = []

    class Kept(TelemetryWriter):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            writers.append(self)

    monkeypatch.setattr(run, "TelemetryWriter", Kept)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield cfg, writers
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


@pytest.mark.parametrize("refuses", ["TelemetryWriter", "ServiceLoop", "ControlServer"])
def test_a_part_that_refuses_after_the_link_opened_leaves_nothing_open(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    service: tuple[Any, list[TelemetryWriter]],
    refuses: str,
) -> None:
    """``meshimp run`` opens the link after the build, then the telemetry writer, the
    loop and the control socket: one that refuses (a file it cannot write, a socket in
    use) must leave the UDP port free and the writer's process ended. Before, the
    writer's or the loop's refusal left both open until the process ended."""
    from meshimp import run

    cfg, writers = service

    def refused(*args: Any, **kwargs: Any) -> NoReturn:
        raise OSError(f"{refuses} refused")

    monkeypatch.setattr(run, refuses, refused)
    with pytest.raises(OSError, match=f"^{refuses} refused$") as exc:
        run.run_service(cfg, False, 0.0, [str(tmp_path / "telemetry.jsonl")])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(tuple(cfg.bus.local))  # (exc, held, keeps the failed frames alive)
    assert [w._proc.is_alive() for w in writers] == [False] * (refuses != "TelemetryWriter")
    assert exc.value is not None


def test_a_run_that_ends_brakes_then_closes_every_part(
    tmp_path: Path, service: tuple[Any, list[TelemetryWriter]]
) -> None:
    """The order of the end, kept: the brake request goes out on the open link, then the
    link, the control socket and the telemetry writer close (the port free, the socket
    file gone, the writer's process ended, its file written)."""
    from meshimp import run
    from meshimp.bridge import protocol as P
    from tests.test_run import Arm

    cfg, writers = service
    sock, records = tmp_path / "ctl.sock", tmp_path / "telemetry.jsonl"
    arm = Arm(cfg, lambda arm: None)
    arm.start()
    status = run.run_service(cfg, True, 0.05, [str(records)])
    arm.join(30.0)
    assert arm.error is None, arm.error
    assert status["faults"] == 0 and arm.enabled > 0, status
    assert arm.commands[-1] == P.CMD_BRAKE, arm.commands
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(tuple(cfg.bus.local))
    assert not sock.exists()
    assert len(writers) == 1 and not writers[0]._proc.is_alive()
    assert records.read_text().count("\n") > 0
