"""Telemetry: the shared-memory ring (bounded, ordered, wraps), its writer process and
its sinks (JSON lines, a Rerun recording, a live Rerun viewer)."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshimp.bridge.telemetry import TelemetryRing, record
from meshimp.bridge.telemetry_writer import TelemetryWriter
from meshimp.bridge.viewer import ARM_EVERY, BATCH_S, Scene
from meshimp.cli import main
from meshimp.control.task import NAMES_BASE as NAMES
from tests.recordings import columns


def _put(
    ring: TelemetryRing, i: int, n_task: int = 5, wrench: bool = True, tracking: bool = False
) -> bool:
    return ring.put(
        0.001 * i,
        i % 256,
        np.full(7, i, float),
        np.full(7, -i, float),
        np.arange(n_task) + i,
        np.arange(n_task) - i,
        np.full(6, 0.5 * i) if wrench else None,
        np.arange(6) - 0.25 * i if tracking else None,
    )


def test_ring_keeps_order_wraps_and_refuses_when_full() -> None:
    ring = TelemetryRing(4)
    try:
        assert all(_put(ring, i) for i in range(4))
        assert not _put(ring, 4)  # full: dropped, nothing overwritten
        assert [record(r)["seq"] for r in ring.take()] == [0, 1, 2, 3]
        for i in range(5, 11):  # across the end of the buffer, emptied as it goes
            assert _put(ring, i, n_task=6 if i % 2 else 5, wrench=i % 3 != 0, tracking=i > 7)
            (row,) = ring.take()
            rec = record(row)
            assert rec["seq"] == i and rec["t"] == pytest.approx(0.001 * i)
            assert rec["q"] == [float(i)] * 7 and rec["tau"] == [float(-i)] * 7
            n = 6 if i % 2 else 5
            assert rec["rho"] == list(np.arange(n) + float(i))
            assert rec["rho_d"] == list(np.arange(n) - float(i))
            assert rec["wrench"] == ([0.5 * i] * 6 if i % 3 else None)
            assert rec["tracking_wrench"] == (list(np.arange(6) - 0.25 * i) if i > 7 else None)
        assert len(ring.take()) == 0
        with pytest.raises(ValueError, match="7 task coordinates; a record holds 6"):
            _put(ring, 11, n_task=7)
        assert len(ring.take()) == 0  # nothing half-written
    finally:
        ring.close()


def test_writer_process_writes_every_record_by_close(tmp_path: Path) -> None:
    out = tmp_path / "telemetry.jsonl"
    writer = TelemetryWriter([out], capacity=64)
    cpus = os.sched_getaffinity(0)
    writer.keep_off({min(cpus)})
    if len(cpus) > 1:  # (with one CPU it stays where it is)
        assert min(cpus) not in os.sched_getaffinity(writer.pid)
    sent = 0
    for i in range(500):  # more than the ring holds: the writer empties it meanwhile
        while not _put(writer.ring, i):
            pass
        sent += 1
    writer.close()
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(recs) == sent == 500
    assert [r["seq"] for r in recs] == [i % 256 for i in range(500)]
    assert recs[-1]["wrench"] == [249.5] * 6


def test_a_ctrl_c_leaves_the_writer_to_drain_when_the_service_stops(tmp_path: Path) -> None:
    """A terminal's Ctrl-C reaches the whole process group: the writer ignores it and
    drains when the service closes it (it died with a traceback and the file lacked the
    last records)."""
    import signal

    out = tmp_path / "telemetry.jsonl"
    writer = TelemetryWriter([out], capacity=256)  # (room for all: no wait on a writer)
    assert all(_put(writer.ring, i) for i in range(50))
    os.kill(writer.pid, signal.SIGINT)
    time.sleep(0.3)
    assert all(_put(writer.ring, i) for i in range(50, 100))
    writer.close()
    assert writer._proc.exitcode == 0
    assert len(out.read_text().splitlines()) == 100


def test_writer_of_a_dead_service_finishes_and_ends(tmp_path: Path) -> None:
    """A service killed without closing (SIGKILL, os._exit): its writer still writes
    what was in the ring and ends."""
    out = tmp_path / "telemetry.jsonl"
    service = textwrap.dedent(
        f"""
        import os, numpy as np
        from pathlib import Path
        from meshimp.bridge.telemetry_writer import TelemetryWriter
        w = TelemetryWriter([Path({str(out)!r})], 16)
        for i in range(3):
            w.ring.put(i, i, np.zeros(7), np.zeros(7), np.zeros(5), np.zeros(5), None)
        print(w.pid, flush=True)
        os._exit(0)
        """
    )
    done = subprocess.run([sys.executable, "-c", service], capture_output=True, text=True)
    assert _ended(int(done.stdout), 30), "the orphaned writer did not end"
    assert [json.loads(line)["seq"] for line in out.read_text().splitlines()] == [0, 1, 2]


def _ring_mapped(pid: int) -> str | None:
    """The telemetry ring as ``pid`` maps it (its file's name in /proc's maps), or None."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:  # (gone)
        return None
    names = [
        line.split(maxsplit=5)[-1] for line in maps.splitlines() if "meshimp-telemetry" in line
    ]
    return names[0] if names else None


def _ended(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return not Path(f"/proc/{pid}").exists()


def test_a_service_killed_while_its_writer_starts_leaves_no_writer(tmp_path: Path) -> None:
    """The service is killed while it waits for its writer to start (a Rerun sink takes
    a second or two; here the writer is stopped meanwhile): the writer must still end
    once it runs. Before, its readiness (a multiprocessing Event) waited for the dead
    waiter's acknowledgement for ever: an orphan holding its memory."""
    service = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from meshimp.bridge.telemetry_writer import TelemetryWriter\n"
            f"TelemetryWriter([{str(tmp_path / 'out.jsonl')!r}], 16)\n",
        ]
    )
    writer = None
    try:
        deadline = time.monotonic() + 60
        while writer is None and time.monotonic() < deadline:
            kids = Path(f"/proc/{service.pid}/task/{service.pid}/children").read_text().split()
            writer = next((int(k) for k in kids if b"spawn_main" in _cmdline(int(k))), None)
        assert writer is not None, "no writer process within 60 s"
        os.kill(writer, signal.SIGSTOP)
        time.sleep(0.5)  # (the service waits for it)
        service.kill()
        service.wait()
        os.kill(writer, signal.SIGCONT)
        assert _ended(writer, 30), "the writer of a killed service did not end"
    finally:
        service.kill()
        if writer is not None and Path(f"/proc/{writer}").exists():
            os.kill(writer, signal.SIGKILL)


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # (gone)
        return b""


def test_a_killed_service_and_writer_leave_no_ring_behind(tmp_path: Path) -> None:
    """The whole process group killed (a terminal's kill, the OOM killer, a test's
    teardown): the ring's memory goes with its processes. As a file in /dev/shm it
    stayed, one per killed run."""
    service = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time\n"
            "from meshimp.bridge.telemetry_writer import TelemetryWriter\n"
            f"w = TelemetryWriter([{str(tmp_path / 'out.jsonl')!r}], 16)\n"
            "print(w.pid, flush=True)\n"
            "time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert service.stdout is not None
        writer = int(service.stdout.readline())
        ring = _ring_mapped(service.pid)
        assert ring is not None and _ring_mapped(writer) == ring
    finally:
        os.killpg(service.pid, signal.SIGKILL)
        service.wait()
    assert _ended(writer, 30)
    assert not Path(ring.removesuffix(" (deleted)")).exists(), f"{ring} is left"


def test_a_writer_that_fails_is_reported(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> None:
    writer = TelemetryWriter([tmp_path], capacity=4)  # a directory: the writer cannot open it
    writer.close()
    assert f"telemetry writer ended with exit code 1; incomplete: {tmp_path}" in caplog.text
    err = capfd.readouterr().err  # the writer process's own line, no traceback
    assert f"telemetry writer: cannot write to {tmp_path}: [Errno 21] Is a directory" in err
    assert "Traceback" not in err


def test_run_refuses_a_telemetry_path_it_cannot_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "missing-dir" / "t.jsonl"
    assert main(["run", "--config", "config/hands_on.yaml", "--telemetry", str(bad)]) == 2
    assert f"--telemetry {bad}: no such directory {bad.parent}" in capsys.readouterr().err


# -- Rerun: a recording file and a live viewer, read back with Rerun's own query API ---

ROBOT = Path(__file__).resolve().parent.parent / "config" / "robots" / "miro.xml"
Q0 = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 1.0, 0.0])


def _scene() -> Scene:
    from meshimp.control.robot import RobotModel

    square = np.array([[0.4, -0.1, 0.0], [0.7, -0.1, 0.0], [0.7, 0.1, 0.0], [0.4, 0.1, 0.0]])
    names = RobotModel(ROBOT).joint_names
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return Scene(str(ROBOT), "tool_tip", square, up, faces, NAMES, names)


def _put_moving(ring: TelemetryRing, i: int) -> bool:
    """Record i: q moves, so that each record has its own tool pose."""
    return ring.put(
        i / 3000,
        i % 256,
        Q0 + 0.002 * i,
        np.full(7, float(i)),
        np.arange(5) + i,
        np.arange(5) - i,
        np.full(6, 0.5 * i) if i % 2 else None,
        np.full(6, -0.25 * i) if i % 3 == 0 else None,
    )


def _check_recording(rrd: Path, n: int) -> None:
    import mujoco

    t = [i / 3000 for i in range(n)]
    d = columns(rrd, "/task/d")  # d is coordinate 2: rho = i + 2, rho_d = 2 - i
    assert [x.total_seconds() for x in d["time"]] == pytest.approx(t, abs=1e-6)
    assert [v for v in d["scalars"]] == [[i + 2.0, 2.0 - i] for i in range(n)]
    tau = columns(rrd, "/joints/tau")["scalars"]
    assert tau == [[float(i)] * 7 for i in range(n)]
    force = columns(rrd, "/wrench/force")  # only where the arm reported a valid reading
    assert [round(x.total_seconds() * 3000) for x in force["time"]] == list(range(1, n, 2))
    assert force["scalars"] == [[0.5 * i] * 3 for i in range(1, n, 2)]
    pull = columns(rrd, "/tracking/torque")  # only for records of a law with the feed-forward
    assert [round(x.total_seconds() * 3000) for x in pull["time"]] == list(range(0, n, 3))
    assert pull["scalars"] == [[-0.25 * i] * 3 for i in range(0, n, 3)]
    # the probe's pose against MuJoCo's kinematics of the same MJCF (independent of
    # pinocchio); Rerun keeps poses in float32 and its 3x3 matrices column-major
    probe = columns(rrd, "/world/probe")
    model = mujoco.MjModel.from_xml_path(str(ROBOT))
    data = mujoco.MjData(model)
    site = model.site("tool_tip").id
    for i in range(0, n, 37):
        data.qpos[:7] = Q0 + 0.002 * i
        mujoco.mj_kinematics(model, data)
        (p,), (R,) = probe["translation"][i], probe["mat3x3"][i]
        assert p == pytest.approx(data.site_xpos[site], abs=1e-6)
        R_probe = np.array(R).reshape(3, 3, order="F")
        assert R_probe == pytest.approx(data.site_xmat[site].reshape(3, 3), abs=1e-6)
    tip = columns(rrd, "/world/tip")["positions"]
    assert len(tip) == n and tip[5] == probe["translation"][5]
    # the arm, posed by each joint's transform from its parent body's frame to its own
    # body's (every ARM_EVERY-th record): against MuJoCo's body poses at the same q
    for name in ("joint1", "joint4", "joint7"):
        joint = columns(rrd, f"/world/arm/joints/{name}")
        drawn = [round(x.total_seconds() * 3000) for x in joint["time"]]
        assert len(drawn) >= n // ARM_EVERY and set(drawn) <= set(range(n))
        for k in range(0, len(drawn), 7):
            data.qpos[:7] = Q0 + 0.002 * drawn[k]
            mujoco.mj_kinematics(model, data)
            (parent,), (child,) = joint["parent_frame"][k], joint["child_frame"][k]
            a, b = model.body(parent).id, model.body(child).id
            R_a = data.xmat[a].reshape(3, 3)
            R_ab = R_a.T @ data.xmat[b].reshape(3, 3)
            (t_ab,), (quat,) = joint["translation"][k], joint["quaternion"][k]
            assert t_ab == pytest.approx(R_a.T @ (data.xpos[b] - data.xpos[a]), abs=1e-6)
            assert Rotation.from_quat(quat).as_matrix() == pytest.approx(R_ab, abs=1e-6)


def test_rerun_recording_holds_every_record(tmp_path: Path) -> None:
    """One writer, two sinks (a recording and JSON lines): each gets every record."""
    out, lines = tmp_path / "telemetry.rrd", tmp_path / "telemetry.jsonl"
    writer = TelemetryWriter([out, lines], capacity=64, scene=_scene())
    for i in range(400):  # more than the ring holds, and several of the sink's batches
        while not _put_moving(writer.ring, i):
            pass
    writer.close()
    _check_recording(out, 400)
    assert [json.loads(r)["seq"] for r in lines.read_text().splitlines()] == [
        i % 256 for i in range(400)
    ]


def _free_tcp_port() -> int:
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        return int(free.getsockname()[1])


def _default_ctrl_c() -> None:  # pragma: no cover - runs in the child before exec
    """Ctrl-C as a shell gives it, whatever the test process's disposition (an ignored
    or blocked SIGINT is inherited across exec; in the full suite the server then never
    finished its file)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _rerun_server(port: int, saved: Path) -> subprocess.Popen[bytes]:
    """A Rerun gRPC server (what a viewer listens with) saving what it receives, once it
    listens."""
    cli = Path(sys.executable).parent / "rerun"
    server = subprocess.Popen(
        [str(cli), "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        preexec_fn=_default_ctrl_c,
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return server
        time.sleep(0.1)
    server.kill()
    raise AssertionError(f"rerun --port {port} did not listen within 30 s")


def _stop(server: subprocess.Popen[bytes]) -> None:
    server.send_signal(signal.SIGINT)  # (it finishes the file on Ctrl-C)
    server.wait(timeout=30)


def test_rerun_live_viewer_receives_every_record(tmp_path: Path) -> None:
    port, saved = _free_tcp_port(), tmp_path / "received.rrd"
    server = _rerun_server(port, saved)
    try:
        writer = TelemetryWriter([f"rerun+http://127.0.0.1:{port}/proxy"], 64, _scene())
        for i in range(200):
            while not _put_moving(writer.ring, i):
                pass
        writer.close()
    finally:
        _stop(server)
    _check_recording(saved, 200)


def test_a_viewer_that_is_away_is_not_sent_to_and_gets_the_records_once_back(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Nothing listens at first: the sink stops sending (Rerun would buffer without
    bound), counts what it drops, asks again every RETRY_S and resumes once a viewer
    answers. Every record is either received or counted."""
    from meshimp.bridge import telemetry as T
    from meshimp.bridge.viewer import RETRY_S, RerunSink

    port, saved = _free_tcp_port(), tmp_path / "received.rrd"
    sink = RerunSink(f"rerun+http://127.0.0.1:{port}/proxy", _scene())
    batch, sent = round(BATCH_S * 3000) + 1, 0  # (a batch spans BATCH_S: 301 at 3 kHz)

    def write() -> None:
        nonlocal sent
        rows = np.zeros((batch, T.WIDTH))
        rows[:, 0] = (sent + np.arange(batch)) / 3000
        rows[:, T.Q] = Q0
        sink.write(rows)
        sent += batch

    write()  # sent, not delivered: the viewer is away from now
    assert "does not answer; records are dropped (and counted)" in caplog.text
    for _ in range(3):
        write()
    assert sink.dropped == 3 * batch
    server = _rerun_server(port, saved)
    try:
        time.sleep(RETRY_S)
        deadline = time.monotonic() + 30
        while "answers again" not in caplog.text:
            assert time.monotonic() < deadline, "the sink did not resume"
            write()
            time.sleep(0.2)
        for _ in range(3):
            write()
        sink.close()
    finally:
        _stop(server)
    received = columns(saved, "/joints/q")["time"]
    assert len(received) + sink.dropped == sent
    assert len(received) >= 4 * batch  # the first batch and the three after resuming


def test_a_rerun_recording_needs_the_scene(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> None:
    writer = TelemetryWriter([tmp_path / "t.rrd"], capacity=4)
    writer.close()
    assert "telemetry writer ended with exit code 1" in caplog.text
    err = capfd.readouterr().err
    assert "a Rerun recording needs the scene to draw" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "dest, message",
    [
        ("http://127.0.0.1:9876", "not a Rerun viewer's address (rerun+http://HOST:PORT/proxy)"),
        ("rerun+http://127.0.0.1:9876", "not a Rerun viewer's address"),
        ("rerun+http://:9876/proxy", "not a Rerun viewer's address"),
        ("{tmp}/missing-dir/t.rrd", "no such directory {tmp}/missing-dir"),
    ],
)
def test_run_refuses_a_telemetry_destination_it_cannot_use(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], dest: str, message: str
) -> None:
    dest, message = dest.format(tmp=tmp_path), message.format(tmp=tmp_path)
    assert main(["run", "--config", "config/hands_on.yaml", "--telemetry", dest]) == 2
    assert f"--telemetry {dest}: {message}" in capsys.readouterr().err


# -- the writer's start and end, against faults (red team helper-84) --------------------


def _big_scene() -> str:
    """Python for a scene whose pickle is far over a pipe's 64 KiB (a patient's mesh)."""
    return textwrap.dedent(
        f"""
        import numpy as np
        from meshimp.bridge.viewer import Scene
        from meshimp.control.robot import RobotModel
        V = np.random.default_rng(0).random((30000, 3))
        F = np.arange(30000).reshape(-1, 3)
        names = RobotModel({str(ROBOT)!r}).joint_names
        scene = Scene({str(ROBOT)!r}, "tool_tip", V, V, F, {NAMES!r}, names)
        """
    )


def test_a_writer_killed_as_it_starts_does_not_hold_its_service(tmp_path: Path) -> None:
    """The writer killed before it read its arguments (a crash at its start, the OOM
    killer): its service goes on. Before, ``Process.start()`` wrote the pickled scene
    (1.27 MB) into the spawn pipe as fast as the child read it, and a child killed
    meanwhile left the service blocked in that write for ever (CPython keeps the
    child's end open during it, gh-118981)."""
    service = subprocess.Popen(
        [
            sys.executable,
            "-c",
            _big_scene() + "from meshimp.bridge.telemetry_writer import TelemetryWriter\n"
            f"w = TelemetryWriter([{str(tmp_path / 'out.rrd')!r}], 16, scene)\n"
            "print('started', flush=True)\n"
            "w.close()\n",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline, writer = time.monotonic() + 60, None
        while writer is None and time.monotonic() < deadline:
            kids = Path(f"/proc/{service.pid}/task/{service.pid}/children").read_text().split()
            writer = next((int(k) for k in kids if b"spawn_main" in _cmdline(int(k))), None)
        assert writer is not None, "no writer process within 60 s"
        os.kill(writer, signal.SIGKILL)
        out, err = service.communicate(timeout=90)
    finally:
        service.kill()
    assert out.strip() == "started", err
    assert "telemetry writer ended with exit code -9" in err, err


class _Blackhole:
    """A "viewer" that accepts connections and never answers (a hung Rerun viewer)."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.held: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):
            while True:
                self.held.append(self.server.accept()[0])

    def close(self) -> None:
        self.server.close()
        for c in self.held:
            c.close()


def test_a_writer_whose_viewer_never_answers_ends_after_its_service(tmp_path: Path) -> None:
    """A live viewer that accepts and never answers, the service then killed: the
    writer drains and ends within CLOSE_S. Before, Rerun's disconnect waited for the
    viewer for ever: an orphan writer (9 min and on)."""
    from meshimp.bridge.telemetry_writer import CLOSE_S

    viewer = _Blackhole()
    try:
        service = subprocess.run(
            [
                sys.executable,
                "-c",
                _big_scene() + "import os\n"
                "from meshimp.bridge.telemetry_writer import TelemetryWriter\n"
                f"w = TelemetryWriter(['rerun+http://127.0.0.1:{viewer.port}/proxy'], 16, scene)\n"
                "print(w.pid, flush=True)\n"
                "os._exit(0)\n",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert _ended(int(service.stdout), CLOSE_S + 10), "the orphaned writer did not end"
    finally:
        viewer.close()


def test_closing_a_writer_whose_viewer_never_answers_ends_and_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The same with the service alive: close() returns within the unit's stop time
    (TimeoutStopSec 5 s; before, 10 s, then a kill), naming why."""
    from meshimp.bridge.telemetry_writer import CLOSE_S

    viewer = _Blackhole()
    try:
        writer = TelemetryWriter([f"rerun+http://127.0.0.1:{viewer.port}/proxy"], 16, _scene())
        began = time.monotonic()
        writer.close()
        took = time.monotonic() - began
    finally:
        viewer.close()
    assert took < CLOSE_S + 1.5, took
    assert f"did not finish within {CLOSE_S:g} s" in caplog.text, caplog.text


def test_a_writer_not_ready_in_time_is_said(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from meshimp.bridge import telemetry_writer

    monkeypatch.setattr(telemetry_writer, "START_TIMEOUT_S", 0.01)  # (a spawn takes longer)
    writer = TelemetryWriter([tmp_path / "out.jsonl"], 16)
    writer.close()
    assert "telemetry writer not ready after 0.01 s" in caplog.text, caplog.text


@pytest.mark.parametrize("name", ["out.jsonl", "out.rrd"])
def test_a_sink_that_cannot_be_written_is_one_line_and_counted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str], name: str
) -> None:
    """The file cannot grow (here: the writer's file-size limit; a full disk alike): one
    line naming the file and the error, the writer's exit code reported, no traceback
    (Rerun's file writer failed with a RuntimeError's: red team helper-87)."""
    out = tmp_path / name
    writer = TelemetryWriter([out], 256, _scene())
    resource.prlimit(writer.pid, resource.RLIMIT_FSIZE, (10_000, 10_000))
    deadline = time.monotonic() + 30  # (a hang guard: a writer that died empties nothing)
    for i in range(500):
        while not _put(writer.ring, i) and time.monotonic() < deadline:
            pass
    writer.close()
    err = capfd.readouterr().err
    assert f"telemetry writer: cannot write to {out}: " in err or (
        f"telemetry writer: cannot finish {out}: " in err
    ), err
    assert "Traceback" not in err, err
    assert "telemetry writer ended with exit code 1" in caplog.text


def test_the_ring_s_memory_cannot_be_shrunk_or_its_counters_forged_into_a_crash() -> None:
    """Through /proc/<pid>/fd (the service's own user): a shrink would SIGBUS the loop
    at its next record (sealed: refused); a forged head made the writer's take ask for
    8 TiB (a MemoryError traceback): at most the ring is taken."""
    ring = TelemetryRing(16)
    try:
        fd = os.open(f"/proc/self/fd/{ring._fd}", os.O_RDWR)
        try:
            with pytest.raises(PermissionError):
                os.ftruncate(fd, 0)
        finally:
            os.close(fd)
        assert _put(ring, 0)
        ring._counters[0] = 1 << 40
        assert len(ring.take()) == 16
        ring._counters[1] = 1 << 41  # (and a tail past the head)
        assert len(ring.take()) == 0
    finally:
        ring.close()
    ring.close()  # (twice: nothing more)
