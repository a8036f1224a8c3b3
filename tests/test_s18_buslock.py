"""One bus, one lock however the config spells it (session 18): a UDP arm on this machine
by any of its addresses (127.0.0.1, localhost, 127.0.0.2), a host name of several
addresses whatever order the resolver gives them, a serial channel by a
/dev/serial/by-id link, another device node or another python-can interface; the lock
file's name stays inside the lock directory however hostile the channel. And meshimp's
own lock directory (deploy/tmpfiles.d/meshimp.conf, applied by systemd-tmpfiles) is the
default, shared by the service user, its group's operators and root, checked as any."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import shutil
import socket
import stat
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import pytest

from meshimp.bridge import buslock
from meshimp.bridge.transport import BusConfig
from meshimp.bridge.udp import write_key
from tests.services import hold_and_report, private_locks

# documentation addresses (RFC 5737; this VM has one of 192.0.2.0/24): no machine's
ARM_A, ARM_B = "198.51.100.7", "198.51.100.8"


@pytest.fixture()
def locks(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    return private_locks(monkeypatch, tmp_path)


@pytest.fixture()
def udp(tmp_path: Path) -> dict[str, Any]:
    key = tmp_path / "k"
    write_key(key)
    return {"transport": "udp", "key_file": str(key)}


def _udp(udp: dict[str, Any], local: tuple[str, int], peer: tuple[str, int]) -> BusConfig:
    return BusConfig(**udp, local=local, peer=peer)


def _serial(channel: str, interface: str = "slcan") -> BusConfig:
    return BusConfig(transport="python-can", interface=interface, channel=channel)


def test_an_arm_on_this_machine_is_one_bus_by_any_of_its_addresses(
    locks: Path, udp: dict[str, Any]
) -> None:
    """The emulator bound to 0.0.0.0 (or a loopback address: all of 127/8 is this
    machine's) hears a controller at 127.0.0.1, localhost and 127.0.0.2 alike: three
    spellings of one arm gave three locks, so two controllers drove it."""
    port = 47002
    spellings = ["127.0.0.1", "localhost", "127.0.0.2", "127.1.2.3"]
    paths = {
        buslock.lock_path(_udp(udp, ("127.0.0.1", 47001), (host, port)), "controller")
        for host in spellings
    }
    assert len(paths) == 1, paths
    with buslock.hold_bus(_udp(udp, ("127.0.0.1", 47001), ("127.0.0.1", port)), "controller"):
        with pytest.raises(buslock.BusLockError, match="another controller holds") as exc:
            buslock.hold_bus(_udp(udp, ("127.0.0.1", 47003), ("127.0.0.2", port)), "controller")
    said = str(exc.value)
    assert "\n" not in said and "127.0.0.2" in said and "this machine" in said, said
    # the emulator's own lock (it binds bus.peer): one arm end by any of its spellings
    arms = {
        buslock.lock_path(_udp(udp, ("127.0.0.1", 47001), (host, port)), "arm")
        for host in spellings
    }
    assert len(arms) == 1, arms
    # another port is another arm; a remote address another machine's arm
    assert (
        buslock.lock_path(_udp(udp, ("127.0.0.1", 47001), ("127.0.0.1", port + 2)), "controller")
        not in paths
    )
    assert buslock.lock_path(_udp(udp, ("127.0.0.1", 47001), (ARM_A, port)), "controller") not in (
        paths
    )


@pytest.fixture()
def rotating(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """``arm.example`` resolves to ARM_A and ARM_B, in an order that turns at each call
    (round-robin DNS; glibc's sorting of equal addresses). The list counts the calls."""
    real = socket.getaddrinfo
    calls = [0]

    def getaddrinfo(host: Any, port: Any, *args: Any, **kwargs: Any) -> Any:
        if host != "arm.example":
            return real(host, port, *args, **kwargs)
        calls[0] += 1
        order = [ARM_A, ARM_B] if calls[0] % 2 else [ARM_B, ARM_A]
        return [(socket.AF_INET, socket.SOCK_DGRAM, 17, "", (ip, port)) for ip in order]

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    return calls


def test_a_name_of_several_addresses_is_one_bus_in_any_order_and_by_each_address(
    locks: Path, udp: dict[str, Any], rotating: list[int]
) -> None:
    """The service sends to the first address the resolver gives when the link opens,
    which may be either: the lock was the first address's at hold_bus, so a second
    service of the same name, given the other order, held another lock; and a service
    naming the arm by one of its addresses did not see one naming it by its name."""
    name = _udp(udp, ("127.0.0.1", 47001), ("arm.example", 47002))
    with buslock.hold_bus(name, "controller"):
        with pytest.raises(buslock.BusLockError, match="another controller holds") as exc:
            buslock.hold_bus(_udp(udp, ("127.0.0.1", 47003), ("arm.example", 47002)), "controller")
        said = str(exc.value)
        assert "\n" not in said and ARM_A in said and ARM_B in said, said
        for ip in (ARM_A, ARM_B):
            with pytest.raises(buslock.BusLockError, match="another controller holds"):
                buslock.hold_bus(_udp(udp, ("127.0.0.1", 47003), (ip, 47002)), "controller")
        assert len(os.listdir(locks)) == 2, os.listdir(locks)  # one an address
    assert os.listdir(locks) == []  # all released, all removed
    # and the other way round: an address held, the name refused, nothing left held
    with buslock.hold_bus(_udp(udp, ("127.0.0.1", 47003), (ARM_B, 47002)), "controller"):
        with pytest.raises(buslock.BusLockError, match=ARM_B):
            buslock.hold_bus(name, "controller")
        assert len(os.listdir(locks)) == 1, os.listdir(locks)  # ARM_A's not left behind
    with buslock.hold_bus(name, "controller"):
        pass


def test_a_serial_channel_is_its_device_by_any_path_or_interface(
    locks: Path, tmp_path: Path
) -> None:
    """/dev/serial/by-id/... is a link to /dev/ttyACM0: the two spellings gave two locks,
    and so did slcan and python-can's serial interface on one tty, and slcan's
    ``@baud`` suffix. A char device stands in for the adapter (/dev/null here; the
    identity is the device, not its name)."""
    by_id = tmp_path / "serial" / "by-id"
    by_id.mkdir(parents=True)
    link = by_id / "usb-CANable_canable_gs_usb_0123-if00"
    link.symlink_to("/dev/null")
    direct = buslock.lock_path(_serial("/dev/null"), "controller")
    assert direct is not None and direct.parent == locks
    assert buslock.lock_path(_serial(str(link)), "controller") == direct
    assert buslock.lock_path(_serial(f"{link}@115200"), "controller") == direct
    # (robotell's port@baud too: red team helper-68 found it keyed by the text)
    assert buslock.lock_path(_serial("/dev/null@115200", "robotell"), "controller") == direct
    assert buslock.lock_path(_serial("/dev/../dev/null"), "controller") == direct
    assert buslock.lock_path(_serial("/dev/null", "serial"), "controller") == direct
    with buslock.hold_bus(_serial(str(link)), "controller"):
        with pytest.raises(buslock.BusLockError, match="another controller holds") as exc:
            buslock.hold_bus(_serial("/dev/null"), "controller")
    said = str(exc.value)
    assert "\n" not in said and "/dev/null" in said, said
    assert buslock.lock_path(_serial("/dev/zero"), "controller") != direct
    # an adapter not plugged in: its path, without the links of its directories
    (tmp_path / "real").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "real")
    assert buslock.lock_path(_serial(str(tmp_path / "alias" / "ttyACM9")), "controller") == (
        buslock.lock_path(_serial(str(tmp_path / "real" / "ttyACM9")), "controller")
    )


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root, to make a device node (mknod)")
def test_a_second_device_node_of_the_adapter_is_the_same_bus(locks: Path, tmp_path: Path) -> None:
    """A node made with mknod (a container's /dev, a copy) reaches the same tty."""
    rdev = os.stat("/dev/null").st_rdev
    node = tmp_path / "ttyCopy"
    os.mknod(node, stat.S_IFCHR | 0o600, rdev)
    assert buslock.lock_path(_serial(str(node)), "controller") == buslock.lock_path(
        _serial("/dev/null"), "controller"
    )


@pytest.mark.parametrize(
    "channel",
    ["../../etc/passwd", "/../../etc/cron.d/x", "a/../../b", "..", ".", "x\x00y", "/dev/x\x00y"]
    + ["\n/" * 300],
)
def test_a_hostile_channel_names_a_file_inside_the_lock_directory(
    locks: Path, channel: str
) -> None:
    for bus in (_serial(channel, "pcan"), _serial(channel)):
        path = buslock.lock_path(bus, "controller")
        assert path is not None and path.parent == locks, path
        assert "/" not in path.name and "\x00" not in path.name and len(path.name) <= 255
        assert path.name.startswith("meshimp-controller-") and path.name.endswith(".lock")


# -- meshimp's own lock directory (deploy/tmpfiles.d/meshimp.conf) --------------------

TMPFILES = Path(__file__).resolve().parent.parent / "deploy" / "tmpfiles.d" / "meshimp.conf"
CAN0 = BusConfig(transport="socketcan", channel="can0")
SERVICE, OPERATOR, STRANGER = 65534, 65533, 65532  # nobody (group nogroup), two more
ROOT_ONLY = pytest.mark.skipif(
    os.geteuid() != 0, reason="needs root, to make files root's and run processes as others"
)


def _as(uid: int, groups: list[int], target: Callable[[Connection], None]) -> Any:
    """``target(pipe)`` in a fork turned user ``uid`` (its primary group ``groups[0]``,
    the rest supplementary); the process and this end of the pipe."""
    ctx = multiprocessing.get_context("fork")
    ours, theirs = ctx.Pipe()

    def child() -> None:
        os.setgroups(groups[1:])
        os.setgid(groups[0])
        os.setuid(uid)
        target(theirs)

    proc = ctx.Process(target=child, daemon=True)
    proc.start()
    return proc, ours


def _attempt(uid: int, groups: list[int]) -> tuple[str, str]:
    proc, pipe = _as(uid, groups, hold_and_report)
    assert pipe.poll(60), "the child said nothing"
    what, said = pipe.recv()
    if what == "held":
        pipe.send("go")
    proc.join(30)
    return what, said


@contextlib.contextmanager
def applied_tmpfiles(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """deploy/tmpfiles.d/meshimp.conf applied by systemd-tmpfiles under a root of its
    own (the unit's group there the service user's, nogroup, as useradd --system makes
    a group of the user's name), and buslock's default pointed at the result: the
    machine's /run/lock/meshimp is not this test's to make (other services here would
    move their locks to it). ``$MESHIMP_LOCK_DIR`` unset."""
    tool = shutil.which("systemd-tmpfiles")
    if tool is None:
        pytest.skip("no systemd-tmpfiles here (Debian: apt-get install systemd)")
    root = Path(tempfile.mkdtemp(prefix="meshimp-s18-"))
    try:
        os.chmod(root, 0o755)  # (mkdtemp's 0700: the other users must get in)
        (root / "etc").mkdir()
        (root / "etc" / "group").write_text(f"root:x:0:\nmeshimp:x:{SERVICE}:\n")
        (root / "etc" / "passwd").write_text("root:x:0:0::/root:/bin/sh\n")
        (root / "run" / "lock").mkdir(parents=True)
        os.chmod(root / "run", 0o755)
        os.chmod(root / "run" / "lock", 0o755)  # a distribution's root-only /run/lock
        run = subprocess.run(
            [tool, "--create", f"--root={root}", str(TMPFILES)], capture_output=True, text=True
        )
        assert run.returncode == 0, run.stderr
        made = root / "run" / "lock" / "meshimp"
        monkeypatch.setattr(buslock, "OWN_DIR", made, raising=False)
        monkeypatch.delenv(buslock.ENV, raising=False)
        yield made
    finally:
        shutil.rmtree(root)


@pytest.fixture()
def own_dir(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    with applied_tmpfiles(monkeypatch) as made:
        yield made


@ROOT_ONLY
def test_meshimps_own_lock_directory_is_the_default_for_the_bus_users_and_root(
    own_dir: Path,
) -> None:
    """Where /run/lock is root's alone, the service user could take no lock but with a
    hand-made directory and MESHIMP_LOCK_DIR set in every user's environment. Now the
    directory tmpfiles.d makes at boot is the default: the service user, an operator
    in its group and root share it and see each other's lock; a user outside the group
    is refused in one line naming the group, not sent to another directory."""
    st = os.lstat(own_dir)
    assert (st.st_uid, st.st_gid, stat.S_IMODE(st.st_mode)) == (0, SERVICE, 0o3775)
    assert buslock.lock_dir()[0] == own_dir
    what, path = _attempt(SERVICE, [SERVICE])
    assert what == "held" and Path(path).parent == own_dir, path
    assert Path(path).stat().st_uid == SERVICE
    with buslock.hold_bus(CAN0, "controller") as mine:  # root: the one it left, unlocked
        assert mine.path == Path(path)
        what, said = _attempt(OPERATOR, [OPERATOR, SERVICE])
        assert what == "refused" and f"pid {os.getpid()}" in said, said
    Path(path).unlink(missing_ok=True)  # (the service user's: root's release left it)
    what, said = _attempt(STRANGER, [STRANGER])
    assert what == "refused" and "\n" not in said, said
    assert str(own_dir) in said and "Permission denied" in said and "group" in said, said
    assert "nogroup" in said or str(SERVICE) in said, said
    what, path = _attempt(OPERATOR, [OPERATOR, SERVICE])
    assert what == "held" and Path(path).parent == own_dir, path


@ROOT_ONLY
def test_an_own_lock_directory_that_is_not_roots_is_passed_over_by_everyone(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Made by a user where /run/lock is writable by all (or a symlink of theirs), it
    would be that user's: each user's choice would differ (theirs taken, others'
    refused). Passed over alike by all, whoever asks: /run/lock (or /tmp) as before."""
    made = tmp_path / "meshimp"
    made.mkdir()
    os.chown(made, SERVICE, SERVICE)
    monkeypatch.setattr(buslock, "OWN_DIR", made, raising=False)
    monkeypatch.delenv(buslock.ENV, raising=False)
    assert buslock.lock_dir()[0] in (buslock.DEFAULT_DIR, buslock.FALLBACK_DIR)
    link = tmp_path / "link"
    theirs = tmp_path / "roots"
    theirs.mkdir()
    link.symlink_to(theirs)
    monkeypatch.setattr(buslock, "OWN_DIR", link, raising=False)
    assert buslock.lock_dir()[0] in (buslock.DEFAULT_DIR, buslock.FALLBACK_DIR)


@ROOT_ONLY
def test_the_own_directory_is_checked_as_any_lock_directory(own_dir: Path) -> None:
    """Root's, so chosen; but writable by all without the sticky bit (a hand edit of the
    tmpfiles line), anyone could swap the lock file: refused, one line. A link planted
    at the lock's place in it: refused, not followed."""
    os.chmod(own_dir, 0o777)
    with pytest.raises(buslock.BusLockError, match=r"not sticky") as exc:
        buslock.hold_bus(CAN0, "controller")
    assert "\n" not in str(exc.value) and str(own_dir) in str(exc.value)
    os.chmod(own_dir, 0o3775)
    target = own_dir.parent / "target"
    target.write_text("")
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None and path.parent == own_dir
    path.symlink_to(target)
    with pytest.raises(buslock.BusLockError, match="symbolic link"):
        buslock.hold_bus(CAN0, "controller")
    assert target.read_text() == ""
