"""One controller per bus (session 17): a second ``meshimp run`` on a bus another service
holds is refused before it builds, opens or sends anything, in one line naming the bus
and the holder's pid; the lock's file is not a place another user can plant a link or a
file for the service to write through; a bad bus is reported before the build."""

from __future__ import annotations

import importlib.util
import multiprocessing
import os
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from meshimp.bridge import protocol as P
from meshimp.bridge.transport import BusConfig, Transport, TransportError, open_link
from meshimp.bridge.udp import write_key
from meshimp.schema import load
from tests.services import free_port, hil_config, meshimp

ROOT = Path(__file__).resolve().parent.parent
GROUP = "239.74.163.2"  # python-can's IPv4 default group (TTL 1: the local segment only)
NOBODY = 65534


def _config(tmp_path: Path, bus: dict[str, Any] | None = None, name: str = "svc.yaml") -> Path:
    return hil_config(tmp_path, bus, name)


def _state(seq: int) -> bytes:
    z = np.zeros(7)
    return P.encode_state(P.ArmState(seq % 256, P.STATUS_BRAKED, np.full(7, 0.1), z, z, z[:6]))


class ScriptedArm:
    """The arm: one state at a time, the torque frames of its seq that come in the 30 ms
    after it counted (two controllers on the bus: two answers)."""

    def __init__(self, link: Transport) -> None:
        self.link = link
        self.seq = 0
        self.answers: list[int] = []  # torque frames of each state's seq
        self.lifecycle = 0  # Lifecycle frames heard (none: no service was enabled)

    def step(self) -> int:
        self.link.send(P.STATE_ID, _state(self.seq))
        got, end = 0, time.monotonic() + 0.03
        while (frame := self.link.recv(max(end - time.monotonic(), 0.0))) is not None:
            if frame[0] == P.TORQUE_ID and P.decode_torque(frame[1]).seq == self.seq % 256:
                got += 1
            elif frame[0] == P.LIFECYCLE_ID:
                self.lifecycle += 1
        self.seq += 1
        self.answers.append(got)
        return got

    def until_answered(self, timeout: float, service: subprocess.Popen[str]) -> None:
        """States until the service answers one (its build done, its link open)."""
        end = time.monotonic() + timeout
        while self.step() == 0:
            assert service.poll() is None, service.communicate()
            assert time.monotonic() < end, "the first service never answered a state"


def _refused_while_arm_steps(
    arm: ScriptedArm, second: subprocess.Popen[str], timeout: float
) -> tuple[str, str]:
    """The arm keeps stepping while the second service starts; its output once it ended,
    or what it said by ``timeout`` (killed: it was not refused)."""
    end = time.monotonic() + timeout
    while second.poll() is None and time.monotonic() < end:
        arm.step()
    if second.poll() is None:
        second.kill()
        out, err = second.communicate()
        pytest.fail(
            f"the second service was not refused within {timeout:g} s (answers to one "
            f"state: at most {max(arm.answers)}): {err[-2000:]}"
        )
    return second.communicate()


def _serves_on(arm: ScriptedArm, first: subprocess.Popen[str], answered: int) -> None:
    """The first service answers 20 more states, and no state since ``answered`` got two
    answers (the machine may lag: a state unanswered in its 30 ms is not the point, two
    answers are), no Lifecycle frame (none was enabled)."""
    served = len(arm.answers)
    while sum(arm.answers[served:]) < 20:
        arm.step()
        assert first.poll() is None and len(arm.answers) < served + 5000
    assert max(arm.answers[answered:]) == 1, arm.answers[answered:]
    assert arm.lifecycle == 0


def _stop(*procs: subprocess.Popen[str]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()


def _one_line_naming(err: str, *words: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def test_a_second_service_on_the_udp_arm_is_refused_naming_the_holder(tmp_path: Path) -> None:
    """Two ``meshimp run`` for one arm over UDP: the same config (today: refused by the
    bind, after the whole build, naming neither field nor holder) and one from another
    local port to the same arm (today: it runs, its hellos at the arm for ever). Both
    refused at once, one line with the arm's end and the first service's pid, exit 2;
    the first service serves on, no state answered twice."""
    config = _config(tmp_path)
    cfg = yaml.safe_load(config.read_text())
    other = _config(
        tmp_path, {**cfg["bus"], "local": ["127.0.0.1", free_port()]}, name="other-local.yaml"
    )
    peer = "127.0.0.1:{}".format(cfg["bus"]["peer"][1])
    first = meshimp("run", "--config", str(config))
    link = open_link(load(config).bus, "arm")
    try:
        arm = ScriptedArm(link)
        assert link.connect(120.0), first.communicate()  # type: ignore[attr-defined]
        arm.until_answered(120.0, first)
        answered = len(arm.answers)
        for second_config in (config, other):
            second = meshimp("run", "--config", str(second_config))
            out, err = _refused_while_arm_steps(arm, second, 120.0)
            assert second.returncode == 2, (out, err)
            _one_line_naming(err, peer, f"pid {first.pid}", "bus.peer")
        _serves_on(arm, first, answered)
    finally:
        link.close()
        _stop(first)
    assert first.returncode == 0


@pytest.mark.skipif(
    importlib.util.find_spec("msgpack") is None,
    reason="python-can's udp_multicast needs msgpack (python-can[multicast]); not installed",
)
def test_a_second_service_on_a_shared_can_bus_says_nothing_on_it(tmp_path: Path) -> None:
    """python-can's udp_multicast, a bus every process on it hears, as CAN: a second
    ``meshimp run`` while the first runs answered every state with a zero torque of the
    same seq (the arm saw two answers a seq). Now it is refused before it opens the bus,
    in one line naming the bus and the first's pid; no seq is answered twice."""
    from meshimp.bridge.pythoncan import PythonCanTransport

    port = free_port()
    bus = {
        "transport": "python-can",
        "interface": "udp_multicast",
        "channel": GROUP,
        "options": {"port": port},
    }
    config = _config(tmp_path, bus)
    first = meshimp("run", "--config", str(config))
    link = PythonCanTransport(
        "udp_multicast", GROUP, receive_from="CONTROLLER", options={"port": port}
    )
    try:
        arm = ScriptedArm(link)
        arm.until_answered(120.0, first)
        answered = len(arm.answers)
        second = meshimp("run", "--config", str(config))
        out, err = _refused_while_arm_steps(arm, second, 120.0)
        assert second.returncode == 2, (out, err)
        _one_line_naming(err, GROUP, str(port), f"pid {first.pid}")
        _serves_on(arm, first, answered)
    finally:
        link.close()
        _stop(first)
    assert first.returncode == 0


# -- in this process: run_service with the build made to fail loudly ---------------------


@pytest.fixture()
def no_build(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """``meshimp run`` may not get as far as building: whatever is wrong with the bus is
    said first. Locks in a directory of the test's own."""

    def build(*_: object) -> None:
        raise AssertionError("the controller was built before the bus was checked")

    monkeypatch.setattr("meshimp.run.build_controller", build)
    locks = tmp_path / "locks"
    locks.mkdir(mode=0o755)
    monkeypatch.setenv("MESHIMP_LOCK_DIR", str(locks))
    return locks


@pytest.fixture()
def signals() -> Iterator[None]:
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


def _run(config: Path, **bus: Any) -> None:
    from meshimp.run import run_service

    cfg = load(config, {"bus": bus} if bus else None)
    run_service(cfg, False, 0.05)


def test_a_bus_that_cannot_be_reached_is_said_before_the_build(
    no_build: Path, tmp_path: Path, signals: None
) -> None:
    """A host that does not resolve, a local port another process holds (naming the
    field, not just the addresses), a CAN interface that is not there: each said before
    the ~10 s build, not after it."""
    config = _config(tmp_path)
    cfg = yaml.safe_load(config.read_text())  # (a host elsewhere may be a real arm: its
    cfg["watchdog"]["wait_factor"] = 42  # windows within the seq's, as the schema asks)
    config.write_text(yaml.safe_dump(cfg))
    with pytest.raises(TransportError, match=r"bus\.peer: .*no-such-host\.invalid.*resolve"):
        _run(config, peer=["no-such-host.invalid", 47002])
    local = yaml.safe_load(config.read_text())["bus"]["local"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(tuple(local))
        with pytest.raises(TransportError, match=rf"bus\.local: .*{local[1]}.*in use") as exc:
            _run(config)
    assert "\n" not in str(exc.value)
    with pytest.raises(TransportError, match=r"bus\.channel: 'vcan-none9'.*no such"):
        _run(config, transport="socketcan", channel="vcan-none9")


def test_a_bus_held_in_this_process_refuses_the_service_before_the_build(
    no_build: Path, tmp_path: Path, signals: None
) -> None:
    from meshimp.bridge import buslock

    config = _config(tmp_path)
    bus = load(config).bus
    with buslock.hold_bus(bus, "controller") as held:
        assert held.path is not None and held.path.parent == no_build
        assert held.path.read_text().strip() == str(os.getpid())
        with pytest.raises(buslock.BusLockError, match=rf"pid {os.getpid()}\b") as exc:
            _run(config)
        assert "bus.peer" in str(exc.value) and str(held.path) in str(exc.value)
        with buslock.hold_bus(bus, "arm"):  # the other end's lock is not the controller's
            pass
    assert not held.path.exists()  # released: its file gone with it
    with buslock.hold_bus(bus, "controller"):
        pass


def test_a_symlink_planted_at_the_lock_path_is_refused_and_not_followed(
    no_build: Path, tmp_path: Path, signals: None
) -> None:
    """Another user plants a link where the lock goes, to a file the service's user may
    write: the service would open (create, truncate, write its pid into) the target.
    Refused in one line naming the link; the target unchanged."""
    from meshimp.bridge import buslock

    config = _config(tmp_path)
    path = buslock.lock_path(load(config).bus, "controller")
    assert path is not None and path.parent == no_build
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    path.symlink_to(victim)
    with pytest.raises(buslock.BusLockError, match="symbolic link") as exc:
        _run(config)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    assert victim.read_text() == "precious\n"
    path.unlink()
    path.symlink_to(tmp_path / "missing")  # a dangling one: not created through either
    with pytest.raises(buslock.BusLockError, match="symbolic link"):
        _run(config)
    assert not (tmp_path / "missing").exists()


def test_a_hard_link_or_a_fifo_at_the_lock_path_is_refused(
    no_build: Path, tmp_path: Path, signals: None
) -> None:
    from meshimp.bridge import buslock

    config = _config(tmp_path)
    path = buslock.lock_path(load(config).bus, "controller")
    assert path is not None
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    os.link(victim, path)
    with pytest.raises(buslock.BusLockError, match="link"):
        _run(config)
    assert victim.read_text() == "precious\n"
    path.unlink()
    os.mkfifo(path)  # an open of it for reading would wait for a writer for ever
    with pytest.raises(buslock.BusLockError, match="not a regular file"):
        _run(config)


def test_a_lock_directory_others_may_swap_files_in_is_refused(
    no_build: Path, tmp_path: Path, signals: None
) -> None:
    config = _config(tmp_path)
    os.chmod(no_build, 0o777)  # writable by all, not sticky: a lock file can be replaced
    with pytest.raises(TransportError, match=r"MESHIMP_LOCK_DIR.*sticky"):
        _run(config)
    os.chmod(no_build, 0o1777)  # as /run/lock and /tmp: each removes only its own files
    from meshimp.bridge import buslock

    with buslock.hold_bus(load(config).bus, "controller"):
        pass


def test_a_missing_lock_directory_is_one_clear_line(
    no_build: Path, tmp_path: Path, signals: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = _config(tmp_path)
    monkeypatch.setenv("MESHIMP_LOCK_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(TransportError, match=r"MESHIMP_LOCK_DIR.*nowhere.*No such") as exc:
        _run(config)
    assert "\n" not in str(exc.value)


def _as_nobody(target: Callable[..., None], *args: Any) -> tuple[Any, Connection]:
    """``target(pipe, *args)`` in a fork of this process turned user nobody (root only;
    a fork: this Python is under root's home, which nobody cannot enter)."""
    ctx = multiprocessing.get_context("fork")
    ours, theirs = ctx.Pipe()

    def child() -> None:
        os.setgroups([])
        os.setgid(NOBODY)
        os.setuid(NOBODY)
        target(theirs, *args)

    proc = ctx.Process(target=child, daemon=True)
    proc.start()
    return proc, ours


CAN0 = BusConfig(transport="socketcan", channel="can0")
ROOT_ONLY = pytest.mark.skipif(
    os.geteuid() != 0, reason="needs root, to run a process as another user (nobody)"
)


def _try_to_hold(pipe: Connection) -> None:
    from meshimp.bridge.buslock import hold_bus

    try:
        held = hold_bus(CAN0, "controller")
    except TransportError as exc:
        pipe.send(("refused", str(exc)))
        return
    pipe.send(("held", str(held.path)))
    pipe.recv()  # until told; then gone without a release, as if killed
    os._exit(0)


@pytest.fixture()
def shared_locks(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A lock directory outside root's tmp_path (which nobody cannot enter)."""
    locks = Path(tempfile.mkdtemp(prefix="meshimp-s17-"))
    monkeypatch.setenv("MESHIMP_LOCK_DIR", str(locks))
    yield locks
    for leftover in locks.iterdir():
        leftover.unlink()
    locks.rmdir()


@ROOT_ONLY
def test_an_unwritable_lock_directory_is_one_clear_line(shared_locks: Path) -> None:
    """(As nobody: root writes anywhere.) The directory is there, its owner's only."""
    shared_locks.chmod(0o755)
    proc, pipe = _as_nobody(_try_to_hold)
    assert pipe.poll(60)
    what, said = pipe.recv()
    proc.join(30)
    assert what == "refused" and "\n" not in said, said
    assert str(shared_locks) in said and "Permission denied" in said, said
    assert "MESHIMP_LOCK_DIR" in said
    assert os.listdir(shared_locks) == []


@ROOT_ONLY
def test_two_users_see_each_others_lock(shared_locks: Path) -> None:
    """The bus is the machine's: a service of another user (nobody) holding it, in the
    shared sticky directory, refuses this one with its pid; once it is gone, the lock
    file it left (its own, not writable here but for root) is taken, and held, by this
    one, and refuses nobody's next."""
    from meshimp.bridge import buslock

    shared_locks.chmod(0o1777)
    other, pipe = _as_nobody(_try_to_hold)
    try:
        assert pipe.poll(60)
        what, path = pipe.recv()
        assert what == "held" and Path(path).stat().st_uid == NOBODY
        with pytest.raises(buslock.BusLockError, match=rf"can0.*pid {other.pid}\b"):
            buslock.hold_bus(CAN0, "controller")
        pipe.send("go")
        other.join(30)
        assert Path(path).exists()
        with buslock.hold_bus(CAN0, "controller") as mine:
            assert mine.path == Path(path)
            again, pipe = _as_nobody(_try_to_hold)
            assert pipe.poll(60)
            what, said = pipe.recv()
            again.join(30)
            assert what == "refused" and f"pid {os.getpid()}" in said, said
    finally:
        if other.is_alive():
            other.kill()


def test_a_lock_left_by_a_killed_process_is_no_lock(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGKILL: nothing runs to release it, the kernel does; the file it leaves (with
    its dead pid) is taken over."""
    locks = tmp_path / "locks"
    locks.mkdir()
    monkeypatch.setenv("MESHIMP_LOCK_DIR", str(locks))
    code = textwrap.dedent("""
        import sys, time
        from meshimp.bridge.buslock import hold_bus
        from meshimp.bridge.transport import BusConfig
        held = hold_bus(BusConfig(transport="socketcan", channel="can0"), "controller")
        print(held.path, flush=True)
        time.sleep(600)
    """)
    holder = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, text=True, stdout=subprocess.PIPE
    )
    from meshimp.bridge import buslock

    bus = BusConfig(transport="socketcan", channel="can0")
    try:
        assert holder.stdout is not None
        path = Path(holder.stdout.readline().strip())
        with pytest.raises(buslock.BusLockError, match=rf"pid {holder.pid}\b"):
            buslock.hold_bus(bus, "controller")
    finally:
        holder.kill()
        holder.wait()
    assert path.read_text().strip() == str(holder.pid)  # left behind, unlocked
    with buslock.hold_bus(bus, "controller") as held:
        assert held.path == path and path.read_text() == f"{os.getpid()}\n"


def test_bus_identities(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """One bus, one lock, however the config names it; another bus, another lock."""
    from meshimp.bridge.buslock import lock_path

    monkeypatch.setenv("MESHIMP_LOCK_DIR", str(tmp_path))
    key = tmp_path / "k"
    write_key(key)
    can0 = lock_path(BusConfig(transport="socketcan", channel="can0"), "controller")
    assert can0 == lock_path(
        BusConfig(transport="python-can", interface="socketcan", channel="can0"), "controller"
    )
    assert can0 != lock_path(BusConfig(transport="socketcan", channel="can1"), "controller")
    assert can0 != lock_path(BusConfig(transport="socketcan", channel="can0"), "arm")
    udp = {"transport": "udp", "key_file": str(key)}
    a = lock_path(
        BusConfig(**udp, local=("127.0.0.1", 47001), peer=("localhost", 47002)), "controller"
    )
    b = lock_path(
        BusConfig(**udp, local=("0.0.0.0", 47003), peer=("127.0.0.1", 47002)), "controller"
    )
    assert a == b  # the arm's end is the bus: two controllers of one arm conflict
    assert a != lock_path(
        BusConfig(**udp, local=("127.0.0.1", 47001), peer=("127.0.0.1", 47004)), "controller"
    )
    multicast = {"transport": "python-can", "interface": "udp_multicast", "channel": GROUP}
    m1 = lock_path(BusConfig(**multicast, options={"port": 43113}), "controller")
    assert m1 == lock_path(BusConfig(**multicast), "controller")  # python-can's default port
    assert m1 != lock_path(BusConfig(**multicast, options={"port": 43114}), "controller")
    tty = lock_path(
        BusConfig(transport="python-can", interface="slcan", channel="/dev/ttyACM0"), "controller"
    )
    assert tty is not None and tty.parent == tmp_path and "/" not in tty.name
    # python-can's virtual bus is its process's own: another process never shares it
    assert lock_path(BusConfig(transport="python-can", interface="virtual"), "controller") is None
    for path in (can0, a, m1, tty):
        assert path is not None and stat.S_ISDIR(os.stat(path.parent).st_mode)


def test_a_second_emulator_on_a_bus_is_refused_before_it_sends(tmp_path: Path) -> None:
    """Two arms on one bus are as wrong as two controllers (two states a seq, each with
    its own q): ``meshimp sim`` holds the bus's arm lock, so a second one, here while
    this process holds it, is refused in one line naming the holder, exit 2, and sends
    nothing (today: it ran, its hellos and states at the service's end)."""
    from meshimp.bridge import buslock

    locks = tmp_path / "locks"
    locks.mkdir(mode=0o755)
    config = _config(tmp_path)
    cfg = load(config)
    service_end = open_link(cfg.bus, "controller")
    try:
        os.environ[buslock.ENV] = str(locks)
        try:
            with buslock.hold_bus(cfg.bus, "arm"):
                sim = meshimp("sim", "--config", str(config), "--duration", "1")
                out, err = sim.communicate(timeout=300)
        finally:
            del os.environ[buslock.ENV]
        assert sim.returncode == 2, (out, err)
        _one_line_naming(err, f"pid {os.getpid()}", "bus.peer", "another arm")
        assert service_end.recv(0.2) is None  # nothing sent by the refused emulator
    finally:
        service_end.close()
