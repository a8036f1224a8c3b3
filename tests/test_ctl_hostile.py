"""The control socket against hostile and careless clients (real Unix sockets, a running
service loop): malformed requests, idle and many clients, a fuzz; the operator's
``status`` and ``disable`` are answered whatever else is connected."""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meshimp.bridge import ctl
from meshimp.bridge.service import Lifecycle, ServiceLoop
from meshimp.bridge.transport import TransportError
from tests.test_ctl import running  # noqa: F401 - the fixture

CLIENT_TIMEOUT = 10.0  # s a test client waits for an answer (generous: a shared machine)


def _ask(path: Path, raw: bytes, shut: bool = False) -> list[bytes]:
    """Send ``raw`` (optionally closing our sending half); every line answered."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(CLIENT_TIMEOUT)
        s.connect(str(path))
        try:
            s.sendall(raw)
            if shut:
                s.shutdown(socket.SHUT_WR)
        except OSError:
            pass  # the server answered and closed before taking it all (a huge request)
        return s.makefile("rb").readlines()


def _server_thread() -> threading.Thread | None:
    return next((t for t in threading.enumerate() if t.name == "meshimp-ctl"), None)


MALFORMED = [
    pytest.param(b"[" * 5000 + b"\n", False, id="5000-brackets"),
    pytest.param(b'{"a":' * 3000 + b"1" + b"}" * 3000 + b"\n", False, id="deep-object"),
    pytest.param(b"[" * 2000, True, id="brackets-half-line"),
    pytest.param(b'{"cmd": "sta', True, id="half-line"),
    pytest.param(bytes(range(256)) + b"\n", False, id="binary"),
    pytest.param(b"\xff\xfe\x00\x01\n", False, id="not-utf8"),
    pytest.param(b"x" * 200_000, False, id="huge"),
    pytest.param(b'{"cmd": "status"' + b" " * 100_000 + b"}\n", False, id="huge-valid-looking"),
    pytest.param(b"\n", False, id="empty-line"),
    pytest.param(b"", True, id="nothing"),
    pytest.param(b'{"cmd": "teleop", "v": [NaN, 0]}\n', False, id="nan"),
    pytest.param(b'{"cmd": "teleop", "v": [1e999, 0]}\n', False, id="inf"),
    pytest.param(b'{"cmd": "teleop", "v": [' + b"9" * 5000 + b", 0]}\n", False, id="long-int"),
    pytest.param(b'{"cmd": ["status"]}\n', False, id="cmd-a-list"),
    pytest.param(b'{"cmd": "mode", "name": {"x": 1}}\n', False, id="name-an-object"),
    pytest.param(b'"status"\n', False, id="a-string"),
]


@pytest.mark.parametrize(("raw", "shut"), MALFORMED)
def test_a_malformed_request_is_one_error_answer_and_the_server_lives(
    running: tuple[Path, ServiceLoop],  # noqa: F811
    raw: bytes,
    shut: bool,
) -> None:
    """``shut``: the client closes its sending half after the bytes (a half line)."""
    path, loop = running
    answer = _ask(path, raw, shut)
    assert len(answer) == 1, answer
    parsed = json.loads(answer[0])
    assert parsed["ok"] is False and parsed["error"], parsed
    # the server still serves, and nothing was done
    assert ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["ok"]
    assert ctl.send(path, {"cmd": "disable"}, CLIENT_TIMEOUT) == {"ok": True, "state": "inactive"}
    assert loop.state is Lifecycle.INACTIVE


def test_idle_and_many_clients_do_not_lock_out_the_operator(
    running: tuple[Path, ServiceLoop],  # noqa: F811
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """More idle connections (some with half a line) than the server keeps, all held
    open: ``status`` and ``disable`` are answered while they are still connected."""
    path, loop = running
    monkeypatch.setattr(
        ctl, "REQUEST_TIMEOUT", 60.0, raising=False
    )  # they stay idle for the whole test
    idle = []
    for i in range(getattr(ctl, "MAX_CLIENTS", 32) + 20):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(path))
        if i % 3 == 0:
            s.sendall(b'{"cmd": "ena')
        idle.append(s)
    try:
        assert ctl.send(path, {"cmd": "enable"}, CLIENT_TIMEOUT)["ok"]
        assert ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["ok"]
        assert ctl.send(path, {"cmd": "disable"}, CLIENT_TIMEOUT) == {
            "ok": True,
            "state": "inactive",
        }
        # the newest idle ones are still waiting, unanswered (the operator was not
        # served after them); the oldest were told why they were dropped
        newest = idle[-1]
        newest.setblocking(False)
        with pytest.raises(BlockingIOError):
            newest.recv(1)
        idle[0].settimeout(CLIENT_TIMEOUT)
        dropped = json.loads(idle[0].makefile("rb").readline())
        assert dropped["ok"] is False and "too many clients" in dropped["error"]
    finally:
        for s in idle:
            s.close()
    assert _server_thread() is not None


def test_an_idle_client_times_out_with_the_reason(
    running: tuple[Path, ServiceLoop],  # noqa: F811
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    path, _ = running
    monkeypatch.setattr(ctl, "REQUEST_TIMEOUT", 0.2, raising=False)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(CLIENT_TIMEOUT)
        s.connect(str(path))
        s.sendall(b'{"cmd": ')
        answer = json.loads(s.makefile("rb").readline())
    assert answer["ok"] is False and "no complete request line within 0.2 s" in answer["error"]


def test_a_seeded_fuzz_of_concurrent_clients(running: tuple[Path, ServiceLoop]) -> None:  # noqa: F811
    """600 random, mutated and truncated requests from 6 clients at once: each gets one
    JSON answer line, and the server serves on."""
    path, _ = running
    valid = [
        b'{"cmd": "status"}',
        b'{"cmd": "disable"}',
        b'{"cmd": "reset"}',
        b'{"cmd": "mode", "name": "x"}',
        b'{"cmd": "teleop", "v": [0.0, 0.0]}',
    ]
    errors: list[str] = []

    def client(seed: int) -> None:
        rng = random.Random(seed)
        for _ in range(100):
            kind = rng.randrange(4)
            base = bytearray(rng.choice(valid))
            if kind == 0:  # random bytes
                raw = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            elif kind == 1:  # flipped bytes
                for _ in range(rng.randrange(1, 4)):
                    base[rng.randrange(len(base))] = rng.randrange(256)
                raw = bytes(base)
            elif kind == 2:  # truncated
                raw = bytes(base[: rng.randrange(len(base))])
            else:  # nested
                depth = rng.randrange(1, 3000)
                raw = b"[" * depth + bytes(base) + b"]" * rng.randrange(depth + 1)
            if b"\n" not in raw:
                raw += b"\n"
            try:
                lines = _ask(path, raw)
                if len(lines) != 1 or not isinstance(json.loads(lines[0])["ok"], bool):
                    errors.append(f"{raw[:60]!r}: {lines!r}")
            except (OSError, ValueError) as exc:
                errors.append(f"{raw[:60]!r}: {exc!r}")

    threads = [threading.Thread(target=client, args=(seed,)) for seed in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["ok"]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600) | st.recursive(st.none() | st.floats() | st.text(), st.lists))
def test_parse_raises_only_its_value_error(raw: object) -> None:
    line = raw if isinstance(raw, bytes) else json.dumps(raw).encode()
    try:
        msg = ctl.parse(line)
    except ValueError:
        return
    assert msg["cmd"] in ctl.COMMANDS


def test_an_integer_past_the_float_range_is_the_teleop_error_not_a_timeout() -> None:
    """JSON integers have no size limit below Python's 4300 digits; 400 of them overflow
    a float (an OverflowError escaped parse and the client waited out its timeout)."""
    with pytest.raises(ValueError, match="teleop needs 'v'"):
        ctl.parse(b'{"cmd": "teleop", "v": [' + b"9" * 400 + b", 0]}\n")


def test_a_control_socket_over_a_file_is_refused_and_the_file_kept(tmp_path: Path) -> None:
    precious = tmp_path / "scan-notes.txt"
    precious.write_text("do not delete")
    with pytest.raises(TransportError, match="not a socket"):
        ctl.ControlServer(precious, dict)
    assert precious.read_text() == "do not delete"
    (tmp_path / "adir").mkdir()
    with pytest.raises(TransportError, match="not a socket"):
        ctl.ControlServer(tmp_path / "adir", dict)
    assert (tmp_path / "adir").is_dir()


def test_a_control_socket_in_a_missing_directory_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(TransportError, match="no such directory"):
        ctl.ControlServer(tmp_path / "nope" / "ctl.sock", dict)


def test_a_live_control_socket_of_another_service_is_not_taken_over(tmp_path: Path) -> None:
    first = ctl.ControlServer(tmp_path / "ctl.sock", dict)
    try:
        with pytest.raises(TransportError, match="in use"):
            ctl.ControlServer(tmp_path / "ctl.sock", dict)
        assert ctl.send(first.path, {"cmd": "status"}, CLIENT_TIMEOUT)["ok"]
    finally:
        first.close()
    # a stale one (its service gone) is replaced
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(tmp_path / "stale.sock"))
    stale.close()
    assert stat.S_ISSOCK((tmp_path / "stale.sock").lstat().st_mode)
    ctl.ControlServer(tmp_path / "stale.sock", dict).close()


SERVICE = """
import os, signal, sys, threading
from meshimp.bridge import ctl
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import ServiceLoop
from tests.test_service import Arm, FixedTorque
ours, theirs = InprocTransport.pair()
loop = ServiceLoop(ours, FixedTorque(), 3000.0)
server = ctl.ControlServer(sys.argv[1], loop.snapshot)
loop.requests = server.requests
loop.configure()
arm = Arm(theirs)
hook = sys.argv[2] if len(sys.argv) > 2 else ""
def stop_here():
    # a signal to this thread stops it before its next step (the rest of the process
    # soon after); os.kill's is taken by whichever thread, whenever it runs next
    signal.pthread_kill(threading.get_ident(), signal.SIGSTOP)
if hook == "before-take":
    take = ctl.Request.take
    def stopped_take(req):
        if req.message["cmd"] == "enable":
            stop_here()
        return take(req)
    ctl.Request.take = stopped_take
execute = loop.execute
def executed(msg):
    if hook == "before-execute" and msg["cmd"] == "enable":
        stop_here()
    answer = execute(msg)
    print("executed", msg["cmd"], flush=True)
    return answer
loop.execute = executed
def cycle():
    while True:
        arm.send_state()
        loop.run_cycle()
        arm.answers()
threading.Thread(target=cycle, daemon=True).start()
print("ready", flush=True)
sys.stdin.read()
server.close()
"""


def _service(path: Path, hook: str = "") -> subprocess.Popen[str]:
    """The SERVICE above in a process of its own, ready; ``hook``: where the loop thread
    stops the process itself when it has the enable ("before-take", "before-execute")."""
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVICE, str(path), hook],
        cwd=Path(__file__).resolve().parents[1],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline() == "ready\n"
    return proc


def _stopped(proc: subprocess.Popen[str]) -> None:
    """Wait until every thread of ``proc`` is stopped: kill(SIGSTOP) returns when the
    signal is queued, and the process ran on for milliseconds under load (its loop took
    an enable sent after the kill while its client still waited, and ran it)."""
    deadline = time.monotonic() + CLIENT_TIMEOUT
    while (waited := os.waitpid(proc.pid, os.WUNTRACED | os.WNOHANG))[0] == 0:
        assert time.monotonic() < deadline, "the service did not stop"
        time.sleep(0.01)
    assert os.WIFSTOPPED(waited[1]), f"the service exited instead: wait status {waited[1]}"


def _status_until(path: Path, done: Callable[[dict[str, Any]], bool], why: str) -> dict[str, Any]:
    deadline = time.monotonic() + CLIENT_TIMEOUT
    while True:
        status: dict[str, Any] = ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]
        if done(status):
            return status
        assert time.monotonic() < deadline, f"{why}: {status}"


def _stays_inactive_and_counted(path: Path) -> None:
    """The dropped enable is counted, and it never runs (not even cycles later)."""

    def counted(status: dict[str, Any]) -> bool:
        assert status["state"] == "inactive", f"the enable ran after its client gave up: {status}"
        return bool(status["abandoned"] == 1)

    later = _status_until(path, counted, "the dropped enable is not counted")["cycles"] + 300
    status = _status_until(path, lambda s: s["cycles"] >= later, "the loop does not cycle")
    assert status["state"] == "inactive" and status["abandoned"] == 1, status


def _finish(proc: subprocess.Popen[str]) -> None:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.close()
    proc.wait(timeout=CLIENT_TIMEOUT)
    executed = proc.stdout.read()
    proc.stdout.close()
    assert "executed enable" not in executed, executed


def test_a_request_whose_client_gave_up_while_the_service_was_stopped_never_runs(
    tmp_path: Path,
) -> None:
    """The red team's case: a service process stopped (SIGSTOP: its server thread and
    its loop), an enable sent with a 1 s timeout, the client's TimeoutError, SIGCONT:
    the enable is dropped (and counted), the service stays inactive."""
    path = tmp_path / "ctl.sock"
    proc = _service(path)
    try:
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            _stopped(proc)
            with pytest.raises(TimeoutError):
                ctl.send(path, {"cmd": "enable"}, 1.0)
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        _stays_inactive_and_counted(path)
    finally:
        _finish(proc)


def _enable_until_stopped(path: Path, proc: subprocess.Popen[str]) -> None:
    """An enable whose client waits until the service has stopped itself (at its hook),
    sees no answer, and gives up: it closes its connection (the caller continues it)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(str(path))
        s.sendall(b'{"cmd": "enable"}\n')
        _stopped(proc)
        s.setblocking(False)
        with pytest.raises(BlockingIOError):
            s.recv(1)  # (no answer, nor a close: the server has not finished it)


def test_a_request_queued_before_the_stop_whose_client_gave_up_meanwhile_never_runs(
    tmp_path: Path,
) -> None:
    """The server has read and queued the enable, the loop is about to take it, and the
    process stops there; its client gives up while it is stopped: the loop's check, after
    SIGCONT, finds the hang-up and drops it."""
    path = tmp_path / "ctl.sock"
    proc = _service(path, "before-take")
    try:
        try:
            _enable_until_stopped(path, proc)
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        _stays_inactive_and_counted(path)
    finally:
        _finish(proc)


def test_an_enable_the_loop_took_before_the_stop_is_undone_when_its_client_gave_up(
    tmp_path: Path,
) -> None:
    """The order the red team's case met under load: the loop took the enable while its
    client waited, and the process stopped before it ran; its client gave up meanwhile.
    The enable runs after SIGCONT, and the loop, finding the hang-up as it answers,
    drops the request it made (nothing went out yet: the command goes with the next
    state): the service stays inactive, the enable counted as abandoned (before: the arm
    was enabled, its operator's client having reported a timeout)."""
    path = tmp_path / "ctl.sock"
    proc = _service(path, "before-execute")
    assert proc.stdin is not None and proc.stdout is not None
    try:
        try:
            _enable_until_stopped(path, proc)
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        assert proc.stdout.readline() == "executed enable\n"
        _stays_inactive_and_counted(path)
        status = ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]
        assert "its client gave up" in str(status["last_fault"]), status
    finally:
        proc.stdin.close()
        proc.wait(timeout=CLIENT_TIMEOUT)
        proc.stdout.close()
