"""Red team of what landed late in session 17: one controller per bus (``bridge.buslock``,
``transport.check_link``, ``meshimp run``) as a faulty drive, a hostile local user and a
careless operator would use it, and the teleop speed clamp. Real processes (forks turned
user nobody, ``meshimp run``) where the lock's point is another process."""

from __future__ import annotations

import fcntl
import math
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from meshimp.bridge import buslock
from meshimp.bridge import transport as transport_
from meshimp.bridge.transport import BusConfig, TransportError, check_link
from meshimp.schema import load
from tests import services
from tests.services import ROOT, meshimp, private_locks
from tests.test_redteam_s17_bus import (
    NOBODY,
    ScriptedArm,
    _as_nobody,
    _config,
    _one_line_naming,
    _stop,
)

CAN0 = BusConfig(transport="socketcan", channel="can0")
ROOT_ONLY = pytest.mark.skipif(
    os.geteuid() != 0, reason="needs root, to run a process as another user (nobody)"
)


@pytest.fixture()
def locks(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    return private_locks(monkeypatch, tmp_path)


@pytest.fixture(name="shared_locks")
def _shared_locks(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    with services.shared_locks(monkeypatch, "meshimp-s17late-") as path:
        yield path


def _flocked(path: Path, content: bytes, mode: int = 0o644) -> int:
    """A file at ``path`` with ``content``, held with flock by this process (a fresh open:
    another open of it, by hold_bus, is refused as another process's would be)."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, mode)
    os.write(fd, content)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


# -- the holder named ----------------------------------------------------------------


@pytest.mark.parametrize("kernel_says", [True, False])
def test_a_holder_whose_pid_is_no_c_long_is_a_refusal_not_a_traceback(
    locks: Path, monkeypatch: pytest.MonkeyPatch, kernel_says: bool
) -> None:
    """Another user's process holds the lock with 30 digits in its file (planted, or a
    torn write): os.kill(pid, 0) raised OverflowError out of hold_bus, a traceback
    instead of the refusal. Also where /proc/locks does not name the holder (another
    pid namespace's), the file's number the only clue."""
    if not kernel_says:
        monkeypatch.setattr(buslock, "_kernel_holder", lambda st: None)
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None
    fd = _flocked(path, b"9" * 30 + b"\n")
    try:
        with pytest.raises(buslock.BusLockError, match="another controller holds") as exc:
            buslock.hold_bus(CAN0, "controller")
        assert "\n" not in str(exc.value) and "9" * 30 not in str(exc.value)
        assert (f"pid {os.getpid()}" if kernel_says else "pid unknown") in str(exc.value)
    finally:
        os.close(fd)


def _hold_and_wait(pipe: Connection, bus: BusConfig) -> None:
    try:
        held = buslock.hold_bus(bus, "controller")
    except TransportError as exc:
        pipe.send(("refused", str(exc)))
        return
    pipe.send(("held", os.getpid()))
    pipe.recv()
    held.release()
    os._exit(0)


@ROOT_ONLY
def test_the_holder_named_is_the_one_holding_not_a_stale_pid_in_the_file(
    shared_locks: Path,
) -> None:
    """A file left by root's killed service (0644, its pid, since reused by a live
    process) is taken over by nobody's service, which cannot write its pid into it.
    Root's next service was refused naming the live stranger as the holder; the kernel
    knows who holds the flock (/proc/locks), and that one is named."""
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None
    stranger = subprocess.Popen(["sleep", "600"])  # the stale pid, reused
    try:
        path.write_text(f"{stranger.pid}\n")
        path.chmod(0o644)
        holder, pipe = _as_nobody(_hold_and_wait, CAN0)
        try:
            assert pipe.poll(60)
            what, pid = pipe.recv()
            assert what == "held", pid
            with pytest.raises(buslock.BusLockError) as exc:
                buslock.hold_bus(CAN0, "controller")
            assert f"pid {holder.pid}" in str(exc.value), str(exc.value)
            assert f"pid {stranger.pid}" not in str(exc.value)
            pipe.send("go")
            holder.join(30)
        finally:
            if holder.is_alive():
                holder.kill()
    finally:
        stranger.kill()
        stranger.wait()


@ROOT_ONLY
def test_a_read_only_file_planted_by_another_user(shared_locks: Path) -> None:
    """Another user's (here root's) file at the lock's place, mode 0444: held by its
    owner with flock, nobody's service is refused naming the holder's pid; not held,
    it is taken (a read-only open flocks as well) and refuses the next one."""
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None
    fd = _flocked(path, f"{os.getpid()}\n".encode(), 0o444)
    try:
        proc, pipe = _as_nobody(_hold_and_wait, CAN0)
        assert pipe.poll(60)
        what, said = pipe.recv()
        proc.join(30)
        assert what == "refused" and f"pid {os.getpid()}" in said and "\n" not in said, said
    finally:
        os.close(fd)
    proc, pipe = _as_nobody(_hold_and_wait, CAN0)
    try:
        assert pipe.poll(60)
        what, pid = pipe.recv()
        assert what == "held", pid
        with pytest.raises(buslock.BusLockError, match=rf"pid {proc.pid}\b"):
            buslock.hold_bus(CAN0, "controller")
        pipe.send("go")
        proc.join(30)
    finally:
        if proc.is_alive():
            proc.kill()
    assert path.stat().st_uid == 0  # root's file, in a sticky directory: left to root


def _plant_symlink(pipe: Connection, link: str, target: str) -> None:
    os.symlink(target, link)
    pipe.send("done")


@ROOT_ONLY
def test_a_lock_directory_that_is_another_users_symlink_is_refused(
    shared_locks: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """nobody plants /tmp/<name> -> the real lock directory and the operator points
    MESHIMP_LOCK_DIR at it: nobody could repoint it at their own directory between two
    services' starts (two locks, one bus). Refused, naming the link; root's own link to
    the same directory is fine."""
    theirs = Path(tempfile.gettempdir()) / f"meshimp-s17late-link-{os.getpid()}"
    proc, pipe = _as_nobody(_plant_symlink, str(theirs), str(shared_locks))
    assert pipe.poll(60) and pipe.recv() == "done"
    proc.join(30)
    try:
        assert theirs.lstat().st_uid == NOBODY
        monkeypatch.setenv(buslock.ENV, str(theirs))
        with pytest.raises(buslock.BusLockError, match=rf"{buslock.ENV}.*uid {NOBODY}") as exc:
            buslock.hold_bus(CAN0, "controller")
        assert "\n" not in str(exc.value)
    finally:
        theirs.unlink()
    ours = Path(tempfile.mkdtemp(prefix="meshimp-s17late-")) / "link"
    try:
        ours.symlink_to(shared_locks)
        monkeypatch.setenv(buslock.ENV, str(ours))
        with buslock.hold_bus(CAN0, "controller") as held:
            assert held.path is not None and (shared_locks / held.path.name).exists()
    finally:
        ours.unlink()
        ours.parent.rmdir()


# -- where the lock is ---------------------------------------------------------------


def test_an_empty_lock_dir_is_the_default_and_a_relative_one_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``Environment=MESHIMP_LOCK_DIR=`` (empty) put the lock in the working directory,
    as did a relative path: two services started from two directories each held can0.
    Empty is unset (as XDG's variables); relative is refused in one line."""
    monkeypatch.setenv(buslock.ENV, "")
    assert buslock.lock_dir()[0] in (buslock.OWN_DIR, buslock.DEFAULT_DIR, buslock.FALLBACK_DIR)
    for where in ("a", "b"):
        (tmp_path / where / "locks").mkdir(parents=True)
    monkeypatch.setenv(buslock.ENV, "locks")
    monkeypatch.chdir(tmp_path / "a")
    with pytest.raises(buslock.BusLockError, match=rf"{buslock.ENV} locks: not an absolute") as exc:
        buslock.hold_bus(CAN0, "controller")
    assert "\n" not in str(exc.value)
    assert list((tmp_path / "a" / "locks").iterdir()) == []


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("/proc", ["/proc"]),
        ("/dev/null", ["/dev/null", "Not a directory"]),
        ("/tmp/no\nsuch\x1b[2J", [r"'/tmp/no\nsuch\x1b[2J'", "No such"]),
    ],
)
def test_an_unfit_lock_dir_is_one_line_naming_it(
    monkeypatch: pytest.MonkeyPatch, value: str, words: list[str]
) -> None:
    monkeypatch.setenv(buslock.ENV, value)
    with pytest.raises(buslock.BusLockError) as exc:
        buslock.hold_bus(CAN0, "controller")
    said = str(exc.value)
    assert said.isprintable() and buslock.ENV in said, said
    for word in words:
        assert word in said, said


def test_meshimp_run_with_a_lock_dir_of_control_characters_says_one_escaped_line(
    tmp_path: Path,
) -> None:
    """The CLI end to end: exit 2, one line, the path quoted, no escape reaching the
    terminal, before the build."""
    config = _config(tmp_path)
    proc = meshimp("run", "--config", str(config), env={buslock.ENV: "/tmp/x\x1b[2J\ny"})
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, (out, err)
    line = _one_line_naming(err, buslock.ENV, repr("/tmp/x\x1b[2J\ny"))
    assert "\x1b" not in err, line


# -- bus identities ------------------------------------------------------------------


def test_a_python_can_channel_is_shown_escaped_in_every_message(locks: Path) -> None:
    """python-can's channel is free text (an slcan port, a pcan name): its escape
    sequences and newlines went raw into the refusal ('(python-can pcan ...)', '(CAN ...)')
    and into check_link's 'ip link add dev ...' hint."""
    hostile = "PCAN_USBBUS1\x1b[2J\nmeshimp run: ok"
    for bus in (
        BusConfig(transport="python-can", interface="pcan", channel=hostile),
        BusConfig(transport="python-can", interface="socketcan", channel="vcan\x1b[2J\n0"),
    ):
        with buslock.hold_bus(bus, "controller"):
            with pytest.raises(buslock.BusLockError) as exc:
                buslock.hold_bus(bus, "controller")
        assert str(exc.value).isprintable(), str(exc.value)
    with pytest.raises(TransportError) as exc:
        check_link(bus, "controller")
    assert str(exc.value).isprintable() and "bus.channel" in str(exc.value), str(exc.value)


def test_one_multicast_group_however_written_is_one_bus(locks: Path) -> None:
    """python-can's udp_multicast takes its group as an address (its IPv6 default
    ff15:7079:...): 'FF15:...' or a '::' form is the same group, the same bus."""
    group = "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"
    bus = {"transport": "python-can", "interface": "udp_multicast"}
    one = buslock.lock_path(BusConfig(**bus, channel=group), "controller")
    assert one == buslock.lock_path(BusConfig(**bus, channel=group.upper()), "controller")
    zeros = "ff15:0:0:0:0:0:0:1"
    assert buslock.lock_path(BusConfig(**bus, channel=zeros), "controller") == (
        buslock.lock_path(BusConfig(**bus, channel="FF15::1"), "controller")
    )
    assert one != buslock.lock_path(BusConfig(**bus, channel="ff15::1"), "controller")


def test_udp_identities(locks: Path, tmp_path: Path) -> None:
    """The arm's end, resolved: localhost is 127.0.0.1, and (session 18) 127.0.0.2 too:
    an arm on this machine bound to 0.0.0.0 hears both, and the lock cannot know what
    it binds (test_s18_buslock); another port is another arm; an IPv4-mapped IPv6 form
    is refused by the config, not a third name."""
    from pydantic import ValidationError

    from meshimp.bridge.udp import write_key

    key = tmp_path / "k"
    write_key(key)
    udp = {"transport": "udp", "key_file": str(key), "local": ("127.0.0.1", 47001)}
    a = buslock.lock_path(BusConfig(**udp, peer=("localhost", 47002)), "controller")
    assert a == buslock.lock_path(BusConfig(**udp, peer=("127.0.0.1", 47002)), "controller")
    assert a == buslock.lock_path(BusConfig(**udp, peer=("127.0.0.2", 47002)), "controller")
    assert a != buslock.lock_path(BusConfig(**udp, peer=("127.0.0.1", 47004)), "controller")
    with pytest.raises(ValidationError, match="IPv6"):
        BusConfig(**udp, peer=("::ffff:127.0.0.1", 47002))


# -- races ----------------------------------------------------------------------------


_RACER = """
import os, sys
from meshimp.bridge.buslock import hold_bus, BusLockError
from meshimp.bridge.transport import BusConfig
bus = BusConfig(transport="socketcan", channel="can0")
print("ready", flush=True)
for line in sys.stdin:
    if line.strip() != "go":
        break
    try:
        held = hold_bus(bus, "controller")
    except BusLockError as exc:
        print("refused", str(exc).replace(chr(10), " "), flush=True)
        held = None
    else:
        print("held", flush=True)
    how = sys.stdin.readline().strip()
    if held is not None:
        if how == "release":
            held.release()
        else:  # as if killed: the lock dropped, its file left behind
            for _, fd in held._held:
                os.close(fd)
            os.close(held._dir_fd)
    print("done", flush=True)
"""


def test_twenty_pairs_started_at_once_one_wins_each_time(locks: Path) -> None:
    """Two services told to take the bus at the same instant, twenty times, the file
    there (left by a killed one) or not (removed by a stop): exactly one holds it, and
    the other is refused in one line naming it."""
    env = {**os.environ, buslock.ENV: str(locks)}
    racers = [
        subprocess.Popen(
            [sys.executable, "-c", _RACER],
            cwd=ROOT,
            env=env,
            text=True,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        for _ in range(2)
    ]
    try:
        for r in racers:
            assert r.stdout is not None and r.stdout.readline().strip() == "ready"
        for round_ in range(20):
            for r in racers:
                assert r.stdin is not None
                r.stdin.write("go\n")
            for r in racers:
                assert r.stdin is not None
                r.stdin.flush()
            said = [r.stdout.readline().strip() for r in racers]  # type: ignore[union-attr]
            assert sorted(s.split()[0] for s in said) == ["held", "refused"], (round_, said)
            refusal = next(s for s in said if s.startswith("refused"))
            assert "another controller holds this bus" in refusal, refusal
            for r in racers:
                r.stdin.write("release\n" if round_ % 2 else "close\n")  # type: ignore[union-attr]
                r.stdin.flush()  # type: ignore[union-attr]
            for r in racers:
                assert r.stdout.readline().strip() == "done"  # type: ignore[union-attr]
    finally:
        for r in racers:
            r.kill()
            r.communicate()


def _churn(pipe: Connection, locks: str, marks: str, rounds: int) -> None:
    """Take, mark, unmark, release, as fast as it goes; a mark already there is a
    second holder."""
    os.environ[buslock.ENV] = locks
    held_n = overlaps = 0
    mark = os.path.join(marks, "holder")
    for _ in range(rounds):
        try:
            held = buslock.hold_bus(CAN0, "controller")
        except buslock.BusLockError:
            continue
        held_n += 1
        try:
            os.close(os.open(mark, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            overlaps += 1
        else:
            os.sched_yield()
            os.unlink(mark)
        held.release()
    pipe.send((held_n, overlaps))


def test_release_and_removal_racing_new_opens_never_makes_two_holders(
    locks: Path, tmp_path: Path
) -> None:
    """The unlink-after-release race: A releases and removes the file while B has it
    open; B's flock then succeeds on a file no longer at the path, while C creates and
    locks a new one. Three processes churning: never two holders at once."""
    marks = tmp_path / "marks"
    marks.mkdir()
    ctx = multiprocessing.get_context("fork")
    pipes, procs = [], []
    for _ in range(3):
        ours, theirs = ctx.Pipe()
        proc = ctx.Process(target=_churn, args=(theirs, str(locks), str(marks), 400))
        proc.start()
        pipes.append(ours)
        procs.append(proc)
    try:
        results = [p.recv() if p.poll(300) else None for p in pipes]
    finally:
        for proc in procs:
            proc.join(30)
            if proc.is_alive():
                proc.kill()
    assert None not in results, results
    assert sum(r[1] for r in results) == 0, results
    assert sum(r[0] for r in results) > 0, results


# -- meshimp run around its lock -----------------------------------------------------


def test_a_run_that_fails_after_taking_the_lock_releases_it(
    locks: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """check_link refusing the bus, or the build raising: the lock dropped and its file
    gone, so the fixed service starts."""
    from meshimp.run import run_service

    config = _config(tmp_path)
    cfg = load(config, {"bus": {"transport": "socketcan", "channel": "vcan-none9"}})
    with pytest.raises(TransportError, match="vcan-none9"):
        run_service(cfg, False, 0.05)
    assert list(locks.iterdir()) == []

    def build(*_: object) -> None:
        raise RuntimeError("the build failed")

    monkeypatch.setattr("meshimp.run.build_controller", build)
    cfg = load(config)
    with pytest.raises(RuntimeError, match="the build failed"):
        run_service(cfg, False, 0.05)
    assert list(locks.iterdir()) == []
    with buslock.hold_bus(cfg.bus, "controller"):
        pass


def test_a_service_killed_mid_run_starts_again(tmp_path: Path) -> None:
    """SIGKILL while it serves (its lock file and pid left behind): the next ``meshimp
    run`` on that bus takes it over and serves."""
    from meshimp.bridge.transport import open_link

    locks = tmp_path / "locks"
    locks.mkdir()
    env = {buslock.ENV: str(locks)}
    config = _config(tmp_path)
    link = open_link(load(config).bus, "arm")
    try:
        arm = ScriptedArm(link)
        for attempt in range(2):
            service = meshimp("run", "--config", str(config), env=env)
            try:
                assert link.connect(120.0), service.communicate()  # type: ignore[attr-defined]
                arm.until_answered(120.0, service)
                left = list(locks.iterdir())
                assert len(left) == 1 and left[0].read_text().strip() == str(service.pid)
                if attempt == 0:
                    service.send_signal(signal.SIGKILL)
                    service.communicate()
                    assert left[0].exists()
            finally:
                if attempt == 1:
                    _stop(service)
        assert service.returncode == 0
    finally:
        link.close()


# -- check_link ----------------------------------------------------------------------


def test_a_udp_port_busy_only_on_the_any_address_is_named(tmp_path: Path) -> None:
    """Another process holds 0.0.0.0:P; the service binds 127.0.0.1:P, which the kernel
    refuses: check_link names bus.local before the build."""
    from meshimp.bridge.udp import write_key

    key = tmp_path / "k"
    write_key(key)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("0.0.0.0", 0))
        port = squatter.getsockname()[1]
        bus = BusConfig(
            transport="udp",
            key_file=str(key),
            local=("127.0.0.1", port),
            peer=("127.0.0.1", port + 1 if port < 65535 else port - 1),
        )
        with pytest.raises(TransportError, match=rf"bus\.local: .*{port}.*in use") as exc:
            check_link(bus, "controller")
    assert "\n" not in str(exc.value)


def test_a_can_channel_that_is_no_can_interface_is_said_before_the_build() -> None:
    """``bus.channel: lo`` (or eth0): there, so check_link passed it, and the service
    was refused only after its ~10 s build (MTU 65536, or python-can's bind: ENODEV)."""
    for bus in (
        BusConfig(transport="socketcan", channel="lo"),
        BusConfig(transport="python-can", interface="socketcan", channel="lo"),
    ):
        with pytest.raises(TransportError, match=r"bus\.channel: 'lo'.*not a CAN") as exc:
            check_link(bus, "controller")
        assert "\n" not in str(exc.value)


def test_a_can_interface_that_is_down_is_said_before_the_build(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A CAN interface there but down (``can-setup`` not run, or failed): the service
    built, opened it and waited for states that never come. As the kernel reports it
    (no vcan module here to make one: lo, its flags and type as a down CAN's)."""
    real = transport_._interface

    def down_can(name: str) -> tuple[int, int, int]:
        kind, flags, mtu = real(name)
        return transport_.ARPHRD_CAN, flags & ~transport_.IFF_UP, transport_.CANFD_MTU

    monkeypatch.setattr(transport_, "_interface", down_can)
    bus = BusConfig(transport="socketcan", channel="lo")
    with pytest.raises(TransportError, match=r"bus\.channel: 'lo'.*down.*ip link set lo up"):
        check_link(bus, "controller")
    monkeypatch.setattr(transport_, "_interface", lambda name: (*down_can(name)[:1], 1, 16))
    with pytest.raises(TransportError, match=r"bus\.channel: 'lo'.*MTU 16"):
        check_link(bus, "controller")
    with pytest.raises(TransportError, match=r"bus\.channel: 'lo'.*MTU 16"):  # (s18: also)
        check_link(BusConfig(transport="python-can", interface="socketcan", channel="lo"), "arm")


# -- teleop --------------------------------------------------------------------------


def _teleop(v_max: float = 0.05) -> Any:
    from meshimp.control.modes import Teleop

    mode = Teleop.__new__(Teleop)  # only set_velocity's state
    mode.v_max = v_max
    mode.t_cmd = -np.inf
    mode.v = np.zeros(2)
    return mode


@pytest.mark.parametrize(
    "command",
    [
        [-0.0, 0.0],
        [5e-324, -5e-324],
        [1e308, 1e-308],
        [1.7e308, -1.7e308],
        [1e-300, 1e300],
        [0.03, 0.04],
        [0.0300001, 0.04],
    ],
)
def test_teleop_commands_at_the_edges_of_floats(command: list[float]) -> None:
    mode = _teleop()
    mode.set_velocity(1.0, np.array(command))
    v = mode.v
    assert np.all(np.isfinite(v)) and np.linalg.norm(v) <= 0.05 * (1 + 1e-12), v
    if math.hypot(*command) > 0.05:  # clamped: along its direction
        big = np.argmax(np.abs(command))
        assert np.sign(v[big]) == np.sign(command[big]) and abs(v[big]) > 0.035, v
    else:
        assert np.array_equal(v, command), v


@pytest.mark.parametrize("command", [[np.inf, 0.0], [0.0, -np.inf], [np.nan, 0.0], [1.0]])
def test_teleop_refuses_what_is_not_two_finite_numbers(command: list[float]) -> None:
    mode = _teleop()
    with pytest.raises(ValueError, match="2 finite numbers"):
        mode.set_velocity(1.0, np.array(command))
    assert np.array_equal(mode.v, [0.0, 0.0])


def test_teleop_keeps_its_own_copy_of_a_command() -> None:
    """A device driver that reuses its buffer: the command in force was the caller's
    array itself, so a later write into it (inf, or 10 m/s) bypassed the check and the
    clamp."""
    mode = _teleop()
    buffer = np.array([0.01, 0.0])
    mode.set_velocity(1.0, buffer)
    buffer[:] = [np.inf, 10.0]
    assert np.array_equal(mode.v, [0.01, 0.0]), mode.v


def test_without_run_lock_the_lock_is_in_tmp_not_a_users_tmpdir(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """No /run/lock (a minimal container): the fallback was tempfile.gettempdir(), which
    is $TMPDIR, a user's own (pam_tmpdir, a shell profile): two users' services on can0
    each held it in their own directory."""
    monkeypatch.delenv(buslock.ENV, raising=False)
    monkeypatch.setattr(buslock, "DEFAULT_DIR", tmp_path / "no-run-lock")
    mine = tmp_path / "my-tmp"
    mine.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(mine))
    assert buslock.lock_dir()[0] == Path("/tmp")


# -- the control socket's wording ----------------------------------------------------


def test_what_is_at_the_control_socket_is_named_by_its_kind(tmp_path: Path) -> None:
    """A FIFO or a device was 'a file'; a symlink removed between the lstat and the
    readlink (its owner's to remove) raised FileNotFoundError out of the check."""
    from meshimp.bridge.ctl import not_a_socket

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert not_a_socket(fifo, fifo.lstat()).startswith("a FIFO is there")
    assert not_a_socket(Path("/dev/null"), os.lstat("/dev/null")).startswith(
        "a character device is there"
    )
    link = tmp_path / "link"
    link.symlink_to("/run/x\n\x1b[2J")
    st = link.lstat()
    said = not_a_socket(link, st)
    assert said.isprintable() and said.startswith("a symbolic link to '/run/x\\n"), said
    link.unlink()
    said = not_a_socket(link, st)
    assert said.startswith("a symbolic link") and "not a socket" in said, said


@pytest.fixture()
def altname() -> Iterator[tuple[str, str]]:
    """An interface's alternative name (``ip link property add ... altname``): ifb0, idle
    here (down, no address), given one for the test and taken back."""
    name, alt = "ifb0", f"s17alt{os.getpid() % 10000}"
    if os.geteuid() != 0 or not Path(f"/sys/class/net/{name}").exists():
        pytest.skip(f"needs root and an idle interface {name} to give an altname")
    made = subprocess.run(
        ["ip", "link", "property", "add", "dev", name, "altname", alt],
        capture_output=True,
        text=True,
    )
    if made.returncode != 0:
        pytest.skip(f"ip link property add altname: {made.stderr.strip()}")
    try:
        yield name, alt
    finally:
        subprocess.run(["ip", "link", "property", "del", "dev", name, "altname", alt])


def test_a_can_interface_by_its_altname_is_the_same_bus(
    locks: Path, altname: tuple[str, str]
) -> None:
    """The kernel opens an interface by any of its names (udev gives adapters altnames
    by path or serial): can0 and its altname were two locks, two controllers on one bus."""
    name, alt = altname
    for transport in ("socketcan", "python-can"):
        extra = {"interface": "socketcan"} if transport == "python-can" else {}
        by_alt = BusConfig(transport=transport, channel=alt, **extra)
        assert buslock.lock_path(by_alt, "controller") == buslock.lock_path(
            BusConfig(transport="socketcan", channel=name), "controller"
        )
        with buslock.hold_bus(BusConfig(transport="socketcan", channel=name), "controller"):
            with pytest.raises(buslock.BusLockError, match=rf"{alt}.*another controller"):
                buslock.hold_bus(by_alt, "controller")
