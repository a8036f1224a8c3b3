"""The service's control socket and ``meshimp ctl``: status, lifecycle, mode, teleop.

A Unix stream socket (mode 0600: only the service's user may command the arm). Each
connection carries one JSON request line and gets one JSON answer line:

    {"cmd": "status"}                      -> {"ok": true, "status": {...}}
    {"cmd": "enable" | "disable" | "reset"} -> {"ok": true, "state": "..."}
    {"cmd": "mode", "name": "teleop"}       -> {"ok": true, "state": "..."}
    {"cmd": "teleop", "v": [v1, v2]}        (m/s in s; the mode's deadman applies)

and ``{"ok": false, "error": "..."}`` for anything refused. The status carries the
counters, the lifecycle state and ``tip``: the tool tip position of the newest valid
state (m, robot base frame; ``ServiceLoop.snapshot``), null while there is none;
``meshimp ctl touch`` appends it to a CSV for ``meshimp register``. A server thread parses and
queues requests; the loop thread executes them between cycles (``ServiceLoop.run_cycle``
hands each to ``ServiceLoop.execute``), so the loop's state is only ever touched by the
loop. A request runs only while its client still waits for the answer, so that it never
runs later behind the operator's back: one the loop has not taken within
``ANSWER_TIMEOUT`` is withdrawn and answered as refused, and one whose client has hung up
(closed its connection: ``send`` does at its timeout) is dropped by the loop as it takes
it, counted in the status as ``abandoned``. A process stopped and continued (SIGSTOP,
SIGCONT) or a loop stalled past its clients' timeouts therefore runs none of the requests
given up before the loop took them. The loop checks the connection as it takes the
request, just before executing: a client that closed only its sending half still waits,
and its request runs. A request taken runs to its end: stopped or stalled between the
take and the answer while its client gives up, it runs after all and its answer is
lost, except an enable, which the loop checks again as it answers and drops if its
client has gone (nothing went out yet: the command goes with the next state), counted
as ``abandoned``. So a client's timeout means its enable did not happen (but for a stall
in the microseconds between that check and the answer); the status says what the other
requests did. ``kill(SIGSTOP)`` returns before the process has stopped: a request sent
just after it may be taken, and run, by a loop not yet stopped. Status is answered from a
snapshot, without waiting for the loop.
"""

from __future__ import annotations

import json
import math
import os
import queue
import select
import selectors
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any

from meshimp.bridge.transport import TransportError
from meshimp.geometry.errors import shown

COMMANDS = ("status", "enable", "disable", "reset", "mode", "teleop")
ANSWER_TIMEOUT = 2.0  # s the server waits for the loop to execute a request
REQUEST_TIMEOUT = 1.0  # s a client has to send its whole request line
MAX_REQUEST = 4096  # bytes of a request line, its newline included
MAX_CLIENTS = 32  # connections kept at once; a newer one closes the oldest still idle


class Request:
    def __init__(self, message: dict[str, Any], conn: socket.socket):
        self.message = message
        self.answer: dict[str, Any] | None = None
        self.done = threading.Event()
        self._conn = conn  # its client's
        self._lock = threading.Lock()
        # -> "taken" by the loop, "abandoned" by it (the client gone), or "withdrawn" by
        # the server
        self._state = "queued"
        self.on_done: Any = None  # () -> None, called in the loop thread after the answer

    def take(self) -> bool:
        """The loop's claim; False if the server already withdrew the request or its
        client has hung up (then ``abandoned``, and the server is told)."""
        with self._lock:
            if self._state == "queued" and _hung_up(self._conn):
                self._state = "abandoned"
            elif self._state == "queued":
                self._state = "taken"
                return True
            abandoned = self._state == "abandoned"
        if abandoned and self.on_done is not None:
            self.on_done()
        return False

    def given_up(self) -> bool:
        """After the take: whether its client has hung up since (a loop that stalled
        between the take and the answer); then ``abandoned``, as one given up before."""
        with self._lock:
            if _hung_up(self._conn):
                self._state = "abandoned"
                return True
        return False

    @property
    def abandoned(self) -> bool:
        return self._state == "abandoned"

    def withdraw(self) -> bool:
        """The server's give-up; False if the loop has it already (wait for its answer)."""
        with self._lock:
            if self._state == "taken":
                return False
            self._state = "withdrawn"
            return True

    def reply(self, answer: dict[str, Any]) -> None:
        self.answer = answer
        self.done.set()
        if self.on_done is not None:
            self.on_done()


def _hung_up(conn: socket.socket) -> bool:
    """Whether the peer closed its connection, not only its sending half (POLLHUP, where
    a half close is POLLRDHUP alone); a socket the server closed counts as hung up."""
    if conn.fileno() < 0:
        return True
    poller = select.poll()
    poller.register(conn, select.POLLIN)
    return any(events & (select.POLLHUP | select.POLLERR) for _, events in poller.poll(0))


def parse(line: bytes) -> dict[str, Any]:
    """A validated request, or ValueError naming what is wrong."""
    if len(line) > MAX_REQUEST:
        raise ValueError(f"request longer than {MAX_REQUEST} bytes")
    try:
        msg = json.loads(line, parse_constant=_no_constant)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"not a JSON request: {exc}") from exc
    except RecursionError:
        raise ValueError("not a JSON request: nested too deeply") from None
    except ValueError as exc:  # NaN, Infinity; an integer of too many digits
        raise ValueError(f"not a JSON request: {exc}") from None
    if not isinstance(msg, dict) or msg.get("cmd") not in COMMANDS:
        raise ValueError(f"request needs 'cmd', one of {list(COMMANDS)}")
    if msg["cmd"] == "mode" and not isinstance(msg.get("name"), str):
        raise ValueError("mode needs 'name' (a configured mode)")
    if msg["cmd"] == "teleop":
        v = msg.get("v")
        if not (
            isinstance(v, list)
            and len(v) == 2
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            and all(math.isfinite(x) for x in v if isinstance(x, float))
            and all(abs(x) < 2**53 for x in v if isinstance(x, int))  # (a float's range)
        ):
            raise ValueError("teleop needs 'v': [v1, v2] in m/s, finite numbers")
    return msg


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number a request may carry")


class ControlSocketError(TransportError):
    """The control socket cannot be opened (a path that is not a socket, in use, no
    such directory); the service does not start."""


def not_a_socket(path: Path, st: os.stat_result) -> str:
    """Why ``path`` (``st``: its lstat) cannot be the control socket, what is there named
    (a symlink is never followed: not to a socket, not to be removed)."""
    if stat.S_ISLNK(st.st_mode):
        try:
            kind = f"a symbolic link to {shown(os.readlink(path))}"
        except OSError:  # (removed or replaced since the lstat: its owner's to do)
            kind = "a symbolic link"
    else:
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "a file")
    return f"{kind} is there, not a socket; left as it is (name another path)"


_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
)


def _claim(path: Path) -> None:
    """Make ``path`` free for our socket: remove a stale socket of a previous run, and
    refuse anything else (a file, a directory, a live service's socket).

    Raises:
        ControlSocketError: naming the path and what is there.
    """
    name = shown(path)
    if not path.parent.is_dir():
        raise ControlSocketError(f"control_socket {name}: no such directory {shown(path.parent)}")
    try:
        st = path.lstat()
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ControlSocketError(f"control_socket {name}: {not_a_socket(path, st)}")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        try:
            probe.connect(str(path))
        except ConnectionRefusedError:
            path.unlink()  # nobody listens: a stale socket of a previous run
            return
        except OSError as exc:
            raise ControlSocketError(f"control_socket {name}: {exc.strerror}") from exc
    raise ControlSocketError(f"control_socket {name}: in use by a running service")


class _Client:
    """One connection: its request line as it comes, then its request to the loop."""

    def __init__(self, conn: socket.socket, now: float):
        self.conn = conn
        self.buf = b""
        self.deadline = now + REQUEST_TIMEOUT  # for the whole line
        self.request: Request | None = None  # with the loop
        self.answered = False  # then what it still sends is read and discarded


class ControlServer:
    """Serves ``path`` until ``close``; ``status`` answers status requests directly and
    ``requests`` carries the rest to the loop thread.

    One thread multiplexes every connection (``selectors``), so no client can hold up
    another: a slow or idle one is dropped after ``REQUEST_TIMEOUT`` (or sooner, when
    ``MAX_CLIENTS`` others wait and a new one comes), a request longer than
    ``MAX_REQUEST`` is refused as soon as it is, and while a command waits for the loop
    the others are read and answered. Whatever a client sends is one answer line at
    most, and nothing it sends ends the thread."""

    def __init__(self, path: str | Path, status: Any):
        self.path = Path(path)
        self.status = status  # () -> dict, safe from another thread
        self.requests: queue.SimpleQueue[Request] = queue.SimpleQueue()
        _claim(self.path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self._sock.bind(str(self.path))
        except OSError as exc:
            self._sock.close()
            raise ControlSocketError(f"control_socket {shown(self.path)}: {exc.strerror}") from exc
        finally:
            os.umask(old)
        self._sock.listen(64)
        self._sock.setblocking(False)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._closing = False
        self._clients: dict[socket.socket, _Client] = {}
        self.abandoned = 0  # requests the loop dropped, their clients gone (the status's)
        self._thread = threading.Thread(target=self._serve, name="meshimp-ctl", daemon=True)
        self._thread.start()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass  # a wake-up is pending already (full) or we are closing

    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ)
        sel.register(self._wake_r, selectors.EVENT_READ)
        try:
            while not self._closing:
                try:
                    self._turn(sel)
                except Exception:  # noqa: BLE001 - the operator's disable must keep working
                    continue
        finally:
            for client in list(self._clients.values()):
                self._drop(sel, client)
            sel.close()

    def _turn(self, sel: selectors.BaseSelector) -> None:
        now = time.monotonic()
        waits = [c.deadline for c in self._clients.values()]
        timeout = max(min(waits) - now, 0.0) if waits else None
        for key, _ in sel.select(timeout):
            if key.fileobj is self._wake_r:
                while True:
                    try:
                        if not self._wake_r.recv(4096):
                            break
                    except BlockingIOError:
                        break
            elif key.fileobj is self._sock:
                self._accept(sel)
            else:
                client = key.data
                if isinstance(client, _Client):
                    self._read(sel, client)
        now = time.monotonic()
        for client in list(self._clients.values()):
            req = client.request
            if client.answered:
                if now >= client.deadline:
                    self._drop(sel, client)
            elif req is not None and req.abandoned:
                self.abandoned += 1
                self._drop(sel, client)
            elif req is not None and req.done.is_set():
                assert req.answer is not None
                self._finish(sel, client, req.answer)
            elif now >= client.deadline:
                if req is None:
                    self._finish(
                        sel,
                        client,
                        _error(f"no complete request line within {REQUEST_TIMEOUT:g} s"),
                    )
                elif req.withdraw():
                    self._finish(
                        sel,
                        client,
                        _error(
                            f"the service loop did not take it in {ANSWER_TIMEOUT:g} s: not done"
                        ),
                    )
                else:  # taken: the loop is executing it between two cycles
                    client.deadline = now + ANSWER_TIMEOUT

    def _accept(self, sel: selectors.BaseSelector) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            conn.setblocking(False)
            for done in [c for c in self._clients.values() if c.answered]:
                if len(self._clients) < MAX_CLIENTS:
                    break
                self._drop(sel, done)
            idle = [c for c in self._clients.values() if c.request is None]
            if len(self._clients) >= MAX_CLIENTS and idle:
                oldest = min(idle, key=lambda c: c.deadline)
                self._finish(sel, oldest, _error("too many clients"))
                self._drop(sel, oldest)
            if len(self._clients) >= MAX_CLIENTS:  # all of them wait for the loop
                self._reply(conn, _error("too many clients"))
                conn.close()
                continue
            client = _Client(conn, time.monotonic())
            self._clients[conn] = client
            sel.register(conn, selectors.EVENT_READ, client)

    def _read(self, sel: selectors.BaseSelector, client: _Client) -> None:
        try:
            chunk = client.conn.recv(MAX_REQUEST + 1)
        except BlockingIOError:
            return
        except OSError:
            self._drop(sel, client)
            return
        if client.answered:
            if not chunk:
                self._drop(sel, client)
            return
        if client.request is not None:  # one request a connection: the rest is ignored
            if not chunk:
                sel.unregister(client.conn)  # its half closed: wait for the loop silently
            return
        client.buf += chunk
        end = client.buf.find(b"\n")
        if end < 0 and len(client.buf) < MAX_REQUEST and chunk:
            return  # more to come
        line = client.buf if end < 0 else client.buf[:end]
        if end < 0 and len(client.buf) >= MAX_REQUEST:
            self._finish(sel, client, _error(f"request longer than {MAX_REQUEST} bytes"))
            return
        self._answer(sel, client, line)

    def _answer(self, sel: selectors.BaseSelector, client: _Client, line: bytes) -> None:
        try:
            msg = parse(line)
        except ValueError as exc:
            self._finish(sel, client, _error(str(exc)))
            return
        if msg["cmd"] == "status":
            status = {**self.status(), "abandoned": self.abandoned}
            self._finish(sel, client, {"ok": True, "status": status})
            return
        req = Request(msg, client.conn)
        req.on_done = self._wake
        client.request = req
        client.deadline = time.monotonic() + ANSWER_TIMEOUT
        self.requests.put(req)

    def _reply(self, conn: socket.socket, answer: dict[str, Any]) -> None:
        try:
            conn.settimeout(0.1)  # an answer fits the socket's buffer; a client not
            conn.sendall(json.dumps(answer).encode() + b"\n")  # reading loses it
        except (OSError, TypeError, ValueError):
            pass  # the client went away; nothing to tell it

    def _finish(self, sel: selectors.BaseSelector, client: _Client, answer: dict[str, Any]) -> None:
        """Answer, then read and discard until the client closes (or REQUEST_TIMEOUT):
        closed with its bytes unread, the socket would reset and the client could lose
        the answer."""
        self._reply(client.conn, answer)
        try:
            client.conn.shutdown(socket.SHUT_WR)
            client.conn.setblocking(False)
        except OSError:
            self._drop(sel, client)
            return
        client.answered = True
        client.deadline = time.monotonic() + REQUEST_TIMEOUT
        try:
            sel.get_key(client.conn)
        except KeyError:  # its half closed while it waited for the loop: done
            self._drop(sel, client)

    def _drop(self, sel: selectors.BaseSelector, client: _Client) -> None:
        self._clients.pop(client.conn, None)
        try:
            sel.unregister(client.conn)
        except (KeyError, ValueError):
            pass  # unregistered already (its half closed)
        client.conn.close()

    def close(self) -> None:
        self._closing = True
        self._wake()
        self._thread.join(timeout=5.0)
        self._sock.close()
        self._wake_r.close()
        self._wake_w.close()
        self.path.unlink(missing_ok=True)


def _error(message: str) -> dict[str, Any]:
    return {"ok": False, "error": message}


def send(path: str | Path, message: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    """One request to the service at ``path``; OSError if it is not there."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(json.dumps(message).encode() + b"\n")
        answer: dict[str, Any] = json.loads(s.makefile("rb").readline())
        return answer
