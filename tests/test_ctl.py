"""The control socket against a running service loop (in-process arm, real Unix socket)."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from meshimp.bridge import ctl
from meshimp.bridge import protocol as P
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import Lifecycle, ServiceLoop, WatchdogLimits
from tests.test_service import Arm, FixedTorque

# s a test client waits for an answer: this process, stopped 2 s in every 2.3, timed out
# at 5 s (ctl.send's default) waiting for its own server thread
CLIENT_TIMEOUT = 60.0


@pytest.fixture()
def running(tmp_path: Path) -> Iterator[tuple[Path, ServiceLoop]]:
    """A service loop cycling in a thread against an arm streaming states. Its state
    watchdog's windows as long as they go (100 misses of 3.3 s, an update's budget 1 s):
    the arm is a call in the loop's thread, so a gap in the states is this process not
    run, which FAULTed the loop (as it should) and the lifecycle under test with it."""
    ours, theirs = InprocTransport.pair()
    patient = WatchdogLimits(missed_cycles=100, wait_factor=10_000.0, overrun_budget=1.0)
    loop = ServiceLoop(ours, FixedTorque(), 3000.0, patient)
    server = ctl.ControlServer(tmp_path / "ctl.sock", loop.snapshot)
    loop.requests = server.requests
    loop.configure()
    arm, stop = Arm(theirs), threading.Event()

    def cycle() -> None:
        while not stop.is_set():
            arm.send_state()
            loop.run_cycle()
            arm.answers()

    thread = threading.Thread(target=cycle)
    thread.start()
    yield server.path, loop
    stop.set()
    thread.join()
    server.close()


def test_status_and_lifecycle_commands_while_running(running: tuple[Path, ServiceLoop]) -> None:
    path, loop = running
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # only the service's user commands
    status = ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)
    assert status["ok"] and status["status"]["state"] == "inactive"
    assert (status["status"]["mode"], status["status"]["mode_pending"]) == (None, None)
    assert ctl.send(path, {"cmd": "enable"}, CLIENT_TIMEOUT) == {"ok": True, "state": "inactive"}
    # ACTIVE at the next state that reports the drives enabled (the loop's thread, which
    # a loaded machine may not run for a while: a deadline, not a count of status polls)
    deadline = time.monotonic() + 60.0
    while ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]["state"] != "active":
        assert time.monotonic() < deadline, "not active in 60 s"
    assert loop.state is Lifecycle.ACTIVE
    later = ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]
    assert later["cycles"] > status["status"]["cycles"] and later["counters"]["sent"] > 0
    assert ctl.send(path, {"cmd": "reset"}, CLIENT_TIMEOUT) == {
        "ok": False,
        "error": "service is active, needs fault",
    }
    assert ctl.send(path, {"cmd": "disable"}, CLIENT_TIMEOUT) == {"ok": True, "state": "inactive"}


@pytest.mark.parametrize(
    ("request_line", "error"),
    [
        (b"enable\n", "not a JSON request"),
        (b'{"cmd": "fly"}\n', "request needs 'cmd', one of"),
        (b'{"cmd": "mode"}\n', "mode needs 'name'"),
        (b'{"cmd": "teleop", "v": [1, "x"]}\n', "teleop needs 'v': [v1, v2]"),
        (b'{"cmd": "mode", "name": "teleop"}\n', "this controller has no modes"),
    ],
)
def test_bad_requests_are_refused_with_the_reason(
    running: tuple[Path, ServiceLoop], request_line: bytes, error: str
) -> None:
    path, loop = running
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(str(path))
        s.sendall(request_line)
        answer = s.makefile("rb").readline()
    assert b'"ok": false' in answer and error.encode() in answer
    assert loop.state is Lifecycle.INACTIVE  # nothing happened


def test_a_missing_service_is_an_oserror(tmp_path: Path) -> None:
    with pytest.raises(OSError):
        ctl.send(tmp_path / "nobody.sock", {"cmd": "status"})


@pytest.mark.parametrize(
    ("args", "error"),
    [
        (["teleop", "1", "x"], "teleop needs two velocities"),
        (["mode"], "mode needs one name"),
        (["status", "extra"], "status takes no arguments"),
    ],
)
def test_meshimp_ctl_usage_errors_exit_2_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], error: str
) -> None:
    from meshimp.cli import main

    assert main(["ctl", "--socket", str(tmp_path / "x.sock"), *args]) == 2
    assert error in capsys.readouterr().err


def test_a_request_the_loop_did_not_take_in_time_is_refused_and_never_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ctl, "ANSWER_TIMEOUT", 0.2)
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), 3000.0)
    server = ctl.ControlServer(tmp_path / "ctl.sock", loop.snapshot)
    loop.requests = server.requests
    loop.configure()
    try:  # the loop is not cycling (stalled, say): the enable is withdrawn
        answer = ctl.send(server.path, {"cmd": "enable"}, CLIENT_TIMEOUT)
        assert answer["ok"] is False and "not done" in answer["error"]
        arm = Arm(theirs)
        arm.status = P.STATUS_BRAKED  # (an enable that ran would be sent to this arm)
        arm.send_state()
        loop.run_cycle()  # the loop comes back and finds the withdrawn request
        sent = [fid for fid, _ in arm.answers()]
        assert P.LIFECYCLE_ID not in sent  # no enable went to the arm
        arm.status = P.STATUS_ENABLED
        arm.send_state()
        loop.run_cycle()
        assert loop.state is Lifecycle.INACTIVE
    finally:
        server.close()


def test_a_request_whose_client_hung_up_before_the_loop_took_it_never_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The loop stalls (not cycling) for longer than its client waits, not for longer
    than ``ANSWER_TIMEOUT``: the client gives up and closes; the loop, back, drops the
    request instead of enabling behind the operator's back. A client that closed only
    its sending half still waits, and its request runs."""
    # the server's wait far beyond the client's: this process stopped for longer than
    # the default (2 s) once the request was queued, the server's wait ran out first on
    # resuming and it answered 'not done' before the client gave up
    monkeypatch.setattr(ctl, "ANSWER_TIMEOUT", 3600.0)
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), 3000.0)
    server = ctl.ControlServer(tmp_path / "ctl.sock", loop.snapshot)
    loop.requests = server.requests
    loop.configure()
    arm = Arm(theirs)
    try:
        with pytest.raises(TimeoutError):
            ctl.send(server.path, {"cmd": "enable"}, 0.3)
        # the server thread has queued it (a stalled process's client may time out
        # before that thread ran, and a loop that comes back first finds nothing)
        deadline = time.monotonic() + CLIENT_TIMEOUT
        while server.requests.empty():
            assert time.monotonic() < deadline, "the server never queued the enable"
            threading.Event().wait(0.01)
        arm.send_state()
        loop.run_cycle()  # the loop comes back and finds the request of a client gone
        arm.send_state()  # (the drives report enabled: an enable would make it ACTIVE)
        loop.run_cycle()
        assert loop.state is Lifecycle.INACTIVE
        for _ in range(1000):  # (the server thread counts it once the loop said so)
            if (
                ctl.send(server.path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"].get("abandoned")
                == 1
            ):
                break
        assert ctl.send(server.path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]["abandoned"] == 1
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(10.0)
            s.connect(str(server.path))
            s.sendall(b'{"cmd": "enable"}\n')
            s.shutdown(socket.SHUT_WR)
            for _ in range(1000):  # until the server has queued it
                if not server.requests.empty():
                    break
                threading.Event().wait(0.01)
            arm.send_state()
            loop.run_cycle()
            assert json.loads(s.makefile("rb").readline()) == {"ok": True, "state": "inactive"}
        arm.send_state()
        loop.run_cycle()
        assert loop.state is Lifecycle.ACTIVE
    finally:
        server.close()


def test_a_service_config_with_the_inproc_transport_is_refused(tmp_path: Path) -> None:
    from meshimp.bridge.transport import BusConfig, TransportError, open_link

    with pytest.raises(TransportError, match="'inproc' joins two ends inside one process"):
        open_link(BusConfig(transport="inproc"), "controller")


# -- meshimp ctl touch: the tip position for meshimp register (issue 17 section 3) -----


class StatesSeen(InprocTransport):
    """The service's end, keeping the last state frame it read (the reported q)."""

    last_state: bytes = b""

    def _recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        frame = super()._recv_raw(timeout)
        if frame is not None and frame[0] == P.STATE_ID:
            self.last_state = frame[1]
        return frame


class Touching:
    """The real hands-on controller in a service loop, the MuJoCo emulator at the other
    end of an in-process link (INACTIVE, brakes on: the arm placed where a test puts
    it), the real control socket; the test drives the cycles."""

    def __init__(self, tmp: Path) -> None:
        import yaml

        from meshimp.build import build_controller
        from meshimp.hw_sim.emulator import Emulator
        from meshimp.loopback import hands_on_config
        from meshimp.schema import load
        from meshimp.sim import emulator_config

        (tmp / "svc.yaml").write_text(yaml.safe_dump(hands_on_config(tmp, 1000.0)))
        cfg = load(tmp / "svc.yaml")
        a, b = InprocTransport.pair()
        self.seen = StatesSeen(a._inbox, a._outbox)
        self.controller = build_controller(cfg)
        self.loop = ServiceLoop(self.seen, self.controller, cfg.control.rate_hz)
        # no wait for an answer: the test runs both ends in turn, in one thread
        self.emu = Emulator(emulator_config(cfg).model_copy(update={"wait_s": 0.0}), b)
        self.server = ctl.ControlServer(tmp / "ctl.sock", self.loop.snapshot)
        self.loop.requests = self.server.requests
        self.loop.configure()

    def place(self, dq: list[float], cycles: int = 3) -> NDArray[np.float64]:
        """Put the arm at q_start + dq and run ``cycles``; the q of the last state sent."""
        q = np.array(self.emu.cfg.q_start) + dq
        self.emu.d.qpos[:], self.emu.d.qvel[:] = q, 0.0
        self.emu.m.eq_data[:, 0] = q - self.emu.m.qpos0  # the holding brakes hold it there
        for _ in range(cycles):
            q = self.emu.d.qpos.copy()  # what the next state carries (before quantizing)
            self.emu.step()
            self.loop.run_cycle()
        return q

    def truth_tip(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """MuJoCo's tool_tip site at q: the emulator's ground truth."""
        import mujoco

        d = mujoco.MjData(self.emu.m)
        d.qpos[:] = q
        mujoco.mj_kinematics(self.emu.m, d)
        return np.array(d.site(self.emu.m.site("tool_tip").id).xpos)

    def close(self) -> None:
        self.server.close()


@pytest.fixture()
def touching(tmp_path: Path) -> Iterator[Touching]:
    t = Touching(tmp_path)
    yield t
    t.close()


def _touch(t: Touching, out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from meshimp.cli import main

    code = main(["ctl", "--socket", str(t.server.path), "touch", "--out", str(out)])
    cap = capsys.readouterr()
    return code, cap.out + cap.err


def test_status_names_the_controllers_mode(touching: Touching) -> None:
    """The real controller's mode, by name, and none waiting; a switch asked for (to the
    mode that runs) is pending until the next cycle takes it."""
    path = touching.server.path
    touching.place([0.0] * 7)
    got = ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]
    assert (got["mode"], got["mode_pending"]) == ("hands_on", None)
    touching.controller.switch("hands_on")
    assert ctl.send(path, {"cmd": "status"}, CLIENT_TIMEOUT)["status"]["mode_pending"] == "hands_on"


POSTURES = [
    [0.0] * 7,
    [0.3, -0.2, 0.1, 0.2, -0.3, 0.1, 0.5],
    [-0.4, 0.1, 0.3, -0.3, 0.2, -0.2, -0.5],
    [0.6, 0.3, -0.2, 0.1, 0.4, 0.3, 0.0],
    [-0.2, -0.3, -0.4, 0.3, -0.1, 0.2, 1.0],
    [0.1, 0.2, 0.5, -0.2, 0.3, -0.3, -1.0],
]


def test_touch_appends_the_tip_of_the_current_state_in_the_base_frame(
    touching: Touching, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two touches at two postures: the CSV gets the header once and a row each, the
    model's FK of the q the service read (to the CSV's 1e-9 m) and the emulator's own
    tip within what the 24-bit q of the state frame allows."""
    out = tmp_path / "touches.csv"
    expected = []
    for dq in POSTURES[:2]:
        q = touching.place(dq)
        code, said = _touch(touching, out, capsys)
        assert code == 0, said
        reported = P.decode_state(touching.seen.last_state).q
        fk, _ = touching.controller.law.robot.tool_pose(reported)
        J = touching.controller.law.robot.dynamics(reported, np.zeros(7)).J[:3]
        # |q - reported| <= half a step of 2^-21 rad on each joint
        bound = float(np.linalg.norm(J, axis=0).sum()) * 2.0**-22 + 1e-9
        expected.append((fk, touching.truth_tip(q), bound))
    lines = out.read_text().splitlines()
    assert lines[0] == "x,y,z" and len(lines) == 3
    rows = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    for row, (fk, truth, bound) in zip(rows, expected, strict=True):
        assert np.abs(row - fk).max() <= 1e-9
        assert np.linalg.norm(row - truth) <= bound, (row - truth, bound)
    assert np.linalg.norm(rows[0] - rows[1]) > 0.05  # (the postures differ)


# (x, y) on the phantom, m: on the flanks of its three features and across its front, so
# that the touches pin every direction of the pose down
ON_PHANTOM = [
    (0.075, 0.04),
    (0.06, 0.025),
    (-0.075, 0.04),
    (-0.06, 0.055),
    (0.0, -0.05),
    (0.01, -0.06),
    (0.0, 0.0),
    (0.1, -0.05),
    (-0.1, -0.05),
    (-0.03, 0.08),
]


def _posture_touching(t: Touching, target: NDArray[np.float64]) -> NDArray[np.float64]:
    """dq from q_start that puts the model's tool tip at ``target`` (base frame):
    damped least squares on the position."""
    robot = t.controller.law.robot
    q0 = np.array(t.emu.cfg.q_start)
    q = q0.copy()
    for _ in range(200):
        e = target - robot.tool_pose(q)[0]
        if np.linalg.norm(e) < 1e-7:
            return q - q0
        J = robot.dynamics(q, np.zeros(7)).J[:3]
        q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(3), e)
    raise AssertionError(f"no posture puts the tip at {target}")


def test_touches_feed_meshimp_register(
    touching: Touching, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """What ``ctl touch`` appends is what ``register`` reads: the tip placed on the
    emulator's phantom at ten points gives the phantom's pose (the config's
    surface.position, level) from a guess 10 mm and 3 degrees off; the tips of
    arbitrary postures, in the air or through the body, are refused in one line."""
    from meshimp.cli import main

    body = touching.emu.body  # where the emulator's phantom is (the mesh's own surface)
    xy = np.array(ON_PHANTOM)
    u = np.column_stack([xy, body.height(xy[:, 0], xy[:, 1])])
    on = tmp_path / "on.csv"
    for p in u @ body.R.T + body.origin + body.offset:
        touching.place(list(_posture_touching(touching, p)))
        assert _touch(touching, on, capsys)[0] == 0
    init = ["--init", "0.56", "0.005", "-0.005", "1", "-2", "2"]
    code = main(["register", "--points", str(on), *init, "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0 and len(result["residuals_mm"]) == len(ON_PHANTOM), result
    assert result["unconstrained"] == [] and result["rms_mm"] < 1.0, result
    T = np.array(result["T_base_surface"])
    assert np.linalg.norm(T[:3, 3] - body.origin) < 2e-3, T
    assert np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))) < 0.5, T

    air = tmp_path / "air.csv"
    for dq in POSTURES:
        touching.place(dq)
        assert _touch(touching, air, capsys)[0] == 0
    code = main(["register", "--points", str(air), *init])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "RMS residual" in err, err


def test_touch_is_refused_before_the_first_valid_state(
    touching: Touching, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "touches.csv"
    code, said = _touch(touching, out, capsys)
    assert code == 1 and not out.exists()
    assert said.strip() == (
        "meshimp ctl: error: touch: no tip position: the service is not reading states "
        "(state inactive, 0 valid states, 0 missed)"
    )


@pytest.mark.parametrize(
    ("where", "error"),
    [
        ("dir", "a directory, not a file"),
        ("missing/t.csv", "no such directory"),
        ("other.csv", "its first line is not the header x,y,z"),
        ("blank_first.csv", "its first line is not the header x,y,z"),  # (register's rule)
        ("link.csv", "a symlink"),
        ("dangling.csv", "a symlink"),  # (following it would create what it names)
        ("fifo", "not a regular file"),  # (opening it would block)
    ],
)
def test_touch_refuses_a_path_it_cannot_append_to_in_one_line(
    touching: Touching, tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str, error: str
) -> None:
    (tmp_path / "dir").mkdir()
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    (tmp_path / "blank_first.csv").write_text("\n1,2,3\n")
    (tmp_path / "link.csv").symlink_to(tmp_path / "other.csv")
    (tmp_path / "dangling.csv").symlink_to(tmp_path / "created_by_the_link.csv")
    os.mkfifo(tmp_path / "fifo")
    touching.place(POSTURES[0])
    code, said = _touch(touching, tmp_path / where, capsys)
    assert code == 2 and len(said.strip().splitlines()) == 1 and error in said, said
    assert (tmp_path / "other.csv").read_text() == "a,b\n1,2\n"  # untouched
    assert not (tmp_path / "created_by_the_link.csv").exists()


@pytest.mark.parametrize(
    ("answer", "error"),
    [
        (b"", "no valid answer"),  # (a service closing down drops its clients)
        (b"[1, 2]\n", "the answer is not an object"),
        (b'{"ok": true}\n', "no tip position"),
        (b'{"ok": true, "status": {"tip": [NaN, 1e308, 0]}}\n', "not 3 finite numbers"),
        (b'{"ok": true, "status": {"tip": [1.0]}}\n', "not 3 finite numbers"),
    ],
)
def test_touch_with_a_foreign_or_broken_answer_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], answer: bytes, error: str
) -> None:
    from meshimp.cli import main

    path = tmp_path / "ctl.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def answer_once() -> None:
        conn, _ = server.accept()
        with conn:
            conn.makefile("rb").readline()
            conn.sendall(answer)

    thread = threading.Thread(target=answer_once)
    thread.start()
    out = tmp_path / "t.csv"
    code = main(["ctl", "--socket", str(path), "touch", "--out", str(out)])
    thread.join(5)
    server.close()
    said = capsys.readouterr().err
    assert code == 1 and len(said.strip().splitlines()) == 1 and error in said, said
    assert not out.exists()


def test_touch_is_refused_once_the_states_stop(
    touching: Touching, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The tip of a state missed_cycles old is no current position: refused, not the
    last one repeated."""
    out = tmp_path / "touches.csv"
    touching.place(POSTURES[0])
    assert _touch(touching, out, capsys)[0] == 0
    for _ in range(3):  # the arm is silent: each wait a missed cycle
        touching.loop.run_cycle()
    code, said = _touch(touching, out, capsys)
    assert code == 1 and "not reading states" in said and "3 missed" in said, said
    assert len(out.read_text().splitlines()) == 2


def test_touch_appends_after_a_last_line_without_its_newline(
    touching: Touching, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "touches.csv"
    out.write_text("x,y,z\n0.5,0,0.1")  # edited by hand
    touching.place(POSTURES[0])
    assert _touch(touching, out, capsys)[0] == 0
    lines = out.read_text().splitlines()
    assert lines[:2] == ["x,y,z", "0.5,0,0.1"] and len(lines) == 3
