"""The links' seams, session 18: one CAN FD MTU check for the three places that open or
check a CAN link (``check_link``, the socketcan and python-can transports), read in the
process's own network namespace; and ``meshimp run`` closing what it opened when a part
built after the link refuses."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from meshimp.bridge.pythoncan import PythonCanTransport
from meshimp.bridge.socketcan import SocketCanTransport
from meshimp.bridge.transport import TransportError
from tests.services import ROOT

# lo's MTU (65536) as the one CAN FD check words it, naming the field and the fix
LO_NOT_FD = (
    "bus.channel: 'lo': MTU 65536, not CAN FD (72): ip link set lo type can bitrate "
    "1000000 dbitrate 5000000 fd on (vcan: ip link set lo mtu 72)"
)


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
