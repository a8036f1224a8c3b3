"""The service's control socket and ``meshimp ctl``: status, lifecycle, mode, teleop.

A Unix stream socket (mode 0600: only the service's user may command the arm). Each
connection carries one JSON request line and gets one JSON answer line:

    {"cmd": "status"}                      -> {"ok": true, "status": {...}}
    {"cmd": "enable" | "disable" | "reset"} -> {"ok": true, "state": "..."}
    {"cmd": "mode", "name": "teleop"}       -> {"ok": true, "state": "..."}
    {"cmd": "teleop", "v": [v1, v2]}        (m/s in s; the mode's deadman applies)

and ``{"ok": false, "error": "..."}`` for anything refused. A server thread parses and
queues requests; the loop thread executes them between cycles (``ServiceLoop.run_cycle``
hands each to ``ServiceLoop.execute``), so the loop's state is only ever touched by the
loop. A request the loop has not taken within ``ANSWER_TIMEOUT`` is withdrawn and
answered as refused: it never runs later behind the operator's back. Status is answered
from a snapshot, without waiting for the loop.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
from pathlib import Path
from typing import Any

COMMANDS = ("status", "enable", "disable", "reset", "mode", "teleop")
ANSWER_TIMEOUT = 2.0  # s the server waits for the loop to execute a request


class Request:
    def __init__(self, message: dict[str, Any]):
        self.message = message
        self.answer: dict[str, Any] | None = None
        self.done = threading.Event()
        self._lock = threading.Lock()
        self._state = "queued"  # -> "taken" by the loop, or "withdrawn" by the server

    def take(self) -> bool:
        """The loop's claim; False if the server already withdrew the request."""
        with self._lock:
            if self._state == "withdrawn":
                return False
            self._state = "taken"
            return True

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


def parse(line: bytes) -> dict[str, Any]:
    """A validated request, or ValueError naming what is wrong."""
    try:
        msg = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"not a JSON request: {exc}") from exc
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
        ):
            raise ValueError("teleop needs 'v': [v1, v2] in m/s")
    return msg


class ControlServer:
    """Serves ``path`` until ``close``; ``status`` answers status requests directly and
    ``requests`` carries the rest to the loop thread."""

    def __init__(self, path: str | Path, status: Any):
        self.path = Path(path)
        self.status = status  # () -> dict, safe from another thread
        self.requests: queue.SimpleQueue[Request] = queue.SimpleQueue()
        if self.path.exists():
            self.path.unlink()  # a stale socket of a previous run
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self._sock.bind(str(self.path))
        finally:
            os.umask(old)
        self._sock.listen(4)
        self._thread = threading.Thread(target=self._serve, name="meshimp-ctl", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return  # closed
            with conn:
                conn.settimeout(ANSWER_TIMEOUT)
                try:
                    line = conn.makefile("rb").readline(4096)
                    conn.sendall(json.dumps(self._answer(line)).encode() + b"\n")
                except OSError:
                    pass  # the client went away; nothing to tell it

    def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            msg = parse(line)
        except ValueError as exc:
            return {"ok": False, "error": str(exc)}
        if msg["cmd"] == "status":
            return {"ok": True, "status": self.status()}
        req = Request(msg)
        self.requests.put(req)
        if not req.done.wait(ANSWER_TIMEOUT) and req.withdraw():
            return {
                "ok": False,
                "error": f"the service loop did not take it in {ANSWER_TIMEOUT} s: not done",
            }
        req.done.wait()  # taken: the loop is executing it between two cycles
        assert req.answer is not None
        return req.answer

    def close(self) -> None:
        self._sock.close()
        self.path.unlink(missing_ok=True)


def send(path: str | Path, message: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
    """One request to the service at ``path``; OSError if it is not there."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(json.dumps(message).encode() + b"\n")
        answer: dict[str, Any] = json.loads(s.makefile("rb").readline())
        return answer
