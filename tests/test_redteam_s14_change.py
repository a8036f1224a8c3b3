"""Red team on session 14's change (helper-43): the mode switch's uncommitted old mode,
the tracking wrench in the telemetry, the config's YAML number checks, the bounded CSV
reader at its edges. Each test is a hostile case; those that found a defect failed
before its fix."""

from __future__ import annotations

import errno
import os
import re
import stat
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import SEQ_AMBIGUOUS, Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.bridge.telemetry import TelemetryRing, record
from meshimp.bridge.udp import write_key
from meshimp.control import modes
from meshimp.control.controller import Gains, JointState, MeshImpedanceLaw, TorqueCommand
from meshimp.control.scene import Scene, default_scene
from meshimp.control.trajectory import Lissajous, waypoints_csv
from meshimp.experiment import tracking_peaks
from meshimp.geometry import cache, io, table
from meshimp.schema import ConfigError, load
from tests.test_service import Arm, FixedTorque, _cycles, _enabled

CONFIG = Path(__file__).resolve().parent.parent / "config"
DT = 1.0 / 3000.0
K = np.array([2500.0, 2500.0, 1000.0, 50.0, 50.0])
SEED_ABC = (3.0, 4.0, 4.0)


# --- configs: YAML 1.1 numbers and merges ------------------------------------------


@pytest.fixture()
def config_text(tmp_path: Path) -> str:
    key = tmp_path / "udp.key"
    write_key(key)
    text = (CONFIG / "autonomous.yaml").read_text()
    text = text.replace("robots/miro.xml", str(CONFIG / "robots" / "miro.xml"))
    text = text.replace("phantoms/torso.obj", str(CONFIG / "phantoms" / "torso.obj"))
    return text.replace("~/.config/meshimp/udp.key", str(key))


def _load(tmp_path: Path, text: str) -> float:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return float(load(p).control.rate_hz)


def test_the_config_fixture_loads_as_written(tmp_path: Path, config_text: str) -> None:
    assert "  rate_hz: 3000\n" in config_text
    assert _load(tmp_path, config_text) == 3000.0


@pytest.mark.parametrize("written", ["03000", "+03000", "0_3000"])
def test_a_leading_zero_integer_is_refused_not_read_as_octal(
    tmp_path: Path, config_text: str, written: str
) -> None:
    """YAML 1.1 reads 03000 as octal: 1536 Hz, in range, loaded without a word (a
    YAML 1.2 reader, or a person, reads 3000)."""
    text = config_text.replace("rate_hz: 3000", f"rate_hz: {written}")
    with pytest.raises(ConfigError, match=rf"c\.yaml:\d+: {re.escape(written)} .*octal"):
        _load(tmp_path, text)


@pytest.mark.parametrize("written", ["3_000", "0", "3000", "0xBB8"])
def test_numbers_that_read_as_written_still_load(
    tmp_path: Path, config_text: str, written: str
) -> None:
    text = config_text.replace("rate_hz: 3000", f"rate_hz: {written}")
    if written == "0":
        with pytest.raises(ConfigError, match="rate_hz: 0 must be >= 100"):
            _load(tmp_path, text)
    else:
        assert _load(tmp_path, text) == 3000.0


@pytest.mark.parametrize(
    ("merge", "rate"),
    [
        ("  <<: {rate_hz: 1000}\n  rate_hz: 3000", 3000.0),  # the key written wins
        ("  <<: [{rate_hz: 1000}, {rate_hz: 3000}]", 1000.0),  # the first merged one wins
    ],
)
def test_a_merge_key_has_the_meaning_yaml_gives_it(
    tmp_path: Path, config_text: str, merge: str, rate: float
) -> None:
    """A key given again through a YAML merge (<<) is not a key written twice: since
    session 15 merges are read as yaml.org/type/merge.html means them (refused flat
    before, when this red team found one value kept silently)."""
    assert _load(tmp_path, config_text.replace("  rate_hz: 3000", merge, 1)) == rate


# --- CSV tables at their edges -------------------------------------------------------


def _rows(tmp_path: Path, data: bytes, max_rows: int = 3, max_bytes: int = 1000) -> list:
    p = tmp_path / "t.csv"
    p.write_bytes(data)
    return list(table.rows(p, ("x", "y", "z"), "points", max_rows, max_bytes))


def test_csv_limits_hold_at_their_edges(tmp_path: Path) -> None:
    data = b"x,y,z\n1,2,3\n4,5,6\n7,8,9\n"
    assert len(_rows(tmp_path, data, max_rows=3, max_bytes=len(data))) == 3
    with pytest.raises(ValueError, match=r"t\.csv:4: more than 2 points"):
        _rows(tmp_path, data, max_rows=2)
    with pytest.raises(ValueError, match=rf"{len(data)} bytes, larger than {len(data) - 1}"):
        _rows(tmp_path, data, max_bytes=len(data) - 1)


@pytest.mark.parametrize("eol", [b"\r\n", b"\r"])
def test_csv_line_ends_of_other_systems_give_the_same_rows_and_lines(
    tmp_path: Path, eol: bytes
) -> None:
    data = eol.join([b'"x", "y" ,"z"', b"1,2,3", b"", b"4,5,6", b"x,1,2"]) + eol
    with pytest.raises(ValueError, match=r"t\.csv:5: not numbers: 'x,1,2'"):
        _rows(tmp_path, data)
    got = _rows(tmp_path, data.rsplit(b"x,1,2", 1)[0])
    assert got == [(2, [1.0, 2.0, 3.0]), (4, [4.0, 5.0, 6.0])]


@pytest.mark.parametrize(
    ("cell", "value"), [("-0", -0.0), (".5", 0.5), ("5.", 5.0), ("1E+2", 100.0)]
)
def test_csv_number_spellings(tmp_path: Path, cell: str, value: float) -> None:
    assert _rows(tmp_path, f"x,y,z\n{cell},0,0\n".encode())[0][1][0] == value


@pytest.mark.parametrize("cell", ["1_0", "0x10", "1e400", "--1", "1,5"])
def test_csv_numbers_that_are_not_refused_by_line(tmp_path: Path, cell: str) -> None:
    with pytest.raises(ValueError, match=r"t\.csv:2: "):
        _rows(tmp_path, f'x,y,z\n"{cell}",0,0\n'.encode())


# --- the mode switch's uncommitted old mode ------------------------------------------


@pytest.fixture(scope="module")
def scene() -> Scene:
    return default_scene(height=0.016, tilt_rad=0.1)


def _modes(law: MeshImpedanceLaw, scene: Scene) -> dict[str, modes.Mode]:
    rho0 = scene.task.evaluate(*scene.robot.dynamics(scene.q_start, np.zeros(7))[:2]).rho
    off = Lissajous(0.01, 0.5, SEED_ABC, (rho0[0] + 0.02, rho0[1]), 0.002, 0.0)
    return {
        "hands_on": modes.HandsOn(law, np.array([0.0, 0.0, 1000.0, 50.0, 50.0]), d=0.005),
        "autonomous": modes.Autonomous(law, K, off, approach=0.05),
        "mesh_ff": modes.MeshFeedForward(law, K, off, 2.0),
        "cartesian_ff": modes.CartesianFeedForward(
            law, np.array([2500, 2500, 0, 50, 50, 50.0]), off, 1.0
        ),
    }


def _setup(
    scene: Scene, tracking: bool = True, rate: float = 1e9
) -> tuple[MeshImpedanceLaw, modes.Controller]:
    gains = Gains(
        K,
        q_null=scene.q_start,
        tracking_window=1e-3 if tracking else 0.0,
        tracking_force_max=5.0,
        tracking_torque_max=0.5,
        tau_rate_max=np.full(7, rate),  # (1e9: no rate limit, the blend itself is seen)
    )
    law = MeshImpedanceLaw(scene.robot, scene.task, gains, DT)
    return law, modes.Controller(law, _modes(law, scene), "autonomous", ramp_time=0.02)


def _state(scene: Scene, i: int) -> JointState:
    u = np.random.default_rng(1).normal(size=7)
    u *= 0.02 / np.linalg.norm(u)
    w = 2 * np.pi * 3.0
    t = i * DT
    return JointState(scene.q_start + np.sin(w * t) * u, w * np.cos(w * t) * u, np.zeros(7))


class _Boom(Exception):
    pass


def test_an_exception_in_the_old_mode_leaves_the_law_state_as_it_was(scene: Scene) -> None:
    law, ctl = _setup(scene)
    for i in range(20):
        assert ctl.update(_state(scene, i), i * DT).fault is None
    law.fade_state[:2] = (0.3, 0.0)  # a dry tank: a step would refill it
    before = (law._hint, law.fade_state[:2].copy())
    old = ctl.mode
    ctl.switch("hands_on")

    def boom(t: float, state: JointState) -> None:
        law.torque(state, old.setpoint(t))  # type: ignore[attr-defined]
        raise _Boom

    old.command = boom  # type: ignore[method-assign]
    with pytest.raises(_Boom):
        ctl.update(_state(scene, 20), 20 * DT)
    assert law._hint == before[0]
    np.testing.assert_array_equal(law.fade_state[:2], before[1])


def test_a_faulting_old_mode_leaves_the_new_modes_command_and_law_state(scene: Scene) -> None:
    """The old mode faults (a non-finite set-point) mid-ramp: the command is the new
    mode's, not a fault, not NaN; the law's state is what the new mode stepped."""
    law, ctl = _setup(scene)
    for i in range(20):
        assert ctl.update(_state(scene, i), i * DT).fault is None
    old = ctl.mode
    ctl.switch("hands_on")
    assert ctl.update(_state(scene, 20), 20 * DT).fault is None
    old.traj = Lissajous(float("nan"), 0.5, SEED_ABC, (0.0, 0.0), 0.0, 0.0)  # type: ignore[attr-defined]
    for i in range(21, 30):
        cmd = ctl.update(_state(scene, i), i * DT)
        assert cmd.fault is None and np.all(np.isfinite(cmd.tau)), i
    assert np.all(np.isfinite(law.fade_state[:2]))


def _switch_run(  # type: ignore[no-untyped-def]
    scene: Scene, plan: dict[int, str], n: int, tracking: bool = True, rate: float = 1e9
):
    law, ctl = _setup(scene, tracking, rate)
    taus, wrenches = [], []
    for i in range(n):
        if i in plan:
            ctl.switch(plan[i])
        cmd = ctl.update(_state(scene, i), i * DT)
        assert cmd.fault is None, i
        taus.append(cmd.tau.copy())
        wrenches.append(law.rates.wrench.copy())
    return law, np.array(taus), np.array(wrenches)


def test_a_switch_storm_keeps_the_law_finite_and_the_tank_bounded(scene: Scene) -> None:
    """A switch every cycle among four modes (mesh and Cartesian): every command is
    finite, the fade's alpha in [0, 1], its tank in [0, tank_max]."""
    names = ["hands_on", "mesh_ff", "cartesian_ff", "autonomous"]
    plan = {i: names[i % 4] for i in range(10, 200)}
    law, taus, _ = _switch_run(scene, plan, 220)
    assert np.all(np.isfinite(taus))
    alpha, tank = law.fade_state[:2]
    assert 0.0 <= alpha <= 1.0 and 0.0 <= tank <= law.params.tank_max


@pytest.mark.parametrize(
    "plan",
    [{30: "hands_on", 40: "autonomous"}, {30: "mesh_ff", 31: "cartesian_ff", 32: "autonomous"}],
    ids=["back-mid-ramp", "on-and-on"],
)
def test_a_switch_during_a_ramp_moves_the_torque_no_faster_than_its_rate_limit(
    scene: Scene, plan: dict[int, str]
) -> None:
    """Switches asked for during a ramp (back to the old mode, or one after another):
    the command sent never moves more than tau_rate_max dt a cycle (the limit applied
    after the blend; before session 15 the second switch cut the ramp short, a 13.6 Nm
    step before the limits back to autonomous here; now it waits for the ramp's end)."""
    rate = 2000.0
    _, taus, _ = _switch_run(scene, plan, 80, rate=rate)
    assert np.abs(np.diff(taus, axis=0)).max() <= rate * DT * (1 + 1e-9)


def test_the_tracking_wrench_is_zero_in_cartesian_ff_and_across_a_switch_to_it(
    scene: Scene,
) -> None:
    """Eq. (24) has no tracking feed-forward: once cartesian_ff is the new mode the
    law's tracking wrench (what telemetry reports) is zero from the first ramp cycle,
    though the old mesh mode's evaluation wrote one."""
    _, _, wrenches = _switch_run(scene, {30: "cartesian_ff"}, 60)
    assert np.any(wrenches[:30] != 0.0)  # the mesh mode tracks: the test can fail
    np.testing.assert_array_equal(wrenches[30:], 0.0)


def test_the_tracking_wrench_is_zero_with_tracking_off(scene: Scene) -> None:
    _, _, wrenches = _switch_run(scene, {30: "mesh_ff"}, 60, tracking=False)
    np.testing.assert_array_equal(wrenches, 0.0)


# --- telemetry and the experiment's peaks --------------------------------------------


def _put(ring: TelemetryRing, i: int, tracking: np.ndarray | None) -> None:
    z = np.zeros(5)
    assert ring.put(0.001 * i, i, np.zeros(7), np.zeros(7), z, z, None, tracking)


def test_a_ring_slot_reused_without_tracking_does_not_keep_the_old_wrench() -> None:
    """A ring's slot written with a tracking wrench, then (wrapped) without: the second
    record's tracking_wrench is None, not the stale one."""
    ring = TelemetryRing(2)
    try:
        _put(ring, 0, np.arange(6.0) + 1)
        _put(ring, 1, None)
        got = [record(r) for r in ring.take()]
        _put(ring, 2, None)
        _put(ring, 3, np.full(6, 2.0))
        got += [record(r) for r in ring.take()]
    finally:
        ring.close()
    assert [r["tracking_wrench"] for r in got] == [
        [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        None,
        None,
        [2.0] * 6,
    ]


def test_the_peaks_of_a_run_without_tracking_and_with_mixed_records() -> None:
    rec = [{"tracking_wrench": None}] * 3
    assert tracking_peaks(rec) == {"tracking_force_peak_N": None, "tracking_torque_peak_Nm": None}
    rec = [
        {"tracking_wrench": None},
        {"tracking_wrench": [3.0, 4.0, 0.0, 0.0, 0.0, -2.0]},
        {"tracking_wrench": [0.0, 0.0, -1.0, 1.0, 1.0, 1.0]},
    ]
    got = tracking_peaks(rec)
    assert got["tracking_force_peak_N"] == 5.0
    assert got["tracking_torque_peak_Nm"] == pytest.approx(2.0)


# --- files: the caches and io.replacing ----------------------------------------------


def test_a_relative_cache_dir_below_a_removed_cwd_is_skipped_not_a_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """MESHIMP_CACHE_DIR=cache from a shell whose directory another one removed: the
    kernel cache is configured at import, so an exception there broke every command."""
    gone = tmp_path / "gone"
    gone.mkdir()
    monkeypatch.chdir(gone)
    gone.rmdir()
    assert cache.open_trusted(Path("cache"), make=True) is None
    assert "geometry cache cache not used" in caplog.text


def test_a_full_disk_leaves_the_old_config_whole_and_no_temporary(tmp_path: Path) -> None:
    """The config's replacement cannot be written (a file size limit, as a full disk):
    the old config is there, unchanged with its mode, and no temporary is left."""
    d = tmp_path / "etc"
    d.mkdir(mode=0o755)
    cfg = d / "c.yaml"
    cfg.write_text("old: 1\n")
    cfg.chmod(0o640)
    script = (
        "import resource, signal, sys\n"
        "from pathlib import Path\n"
        "from meshimp.geometry import io\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.RLIM_INFINITY))\n"
        "try:\n"
        "    with io.replacing(Path(sys.argv[1]), keep=True) as fh:\n"
        "        fh.write('x' * 100000)\n"
        "except OSError as exc:\n"
        "    print('refused', exc.errno)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script, str(cfg)], capture_output=True, text=True, timeout=60
    )
    assert out.stdout.strip() == f"refused {errno.EFBIG}", out.stderr
    assert sorted(os.listdir(d)) == ["c.yaml"]
    assert cfg.read_text() == "old: 1\n" and stat.S_IMODE(cfg.stat().st_mode) == 0o640


# --- the state watchdog at SEQ_AMBIGUOUS, on a substituted clock ---------------------

HZ = 100.0  # a period of 10 ms: a margin of 2 periods around the threshold is 20 ms


class _JumpInUpdate(FixedTorque):
    """FixedTorque whose update number ``at`` jumps the loop's clock ``seconds`` (the
    loop stopped inside the update, as CLOCK_BOOTTIME sees it)."""

    def __init__(self, at: int, jump: Callable[[], None]) -> None:
        super().__init__()
        self.at, self.jump = at, jump

    def update(self, state: JointState, t: float) -> TorqueCommand:
        if self.calls + 1 == self.at:
            self.jump()
        return super().update(state, t)


@pytest.mark.parametrize("where", ["between-cycles", "in-the-update"])
@pytest.mark.parametrize(
    ("periods", "faults"), [(SEQ_AMBIGUOUS - 2, False), (SEQ_AMBIGUOUS + 2, True)]
)
def test_a_stall_just_under_and_over_seq_ambiguous_with_a_tight_window(
    where: str, periods: int, faults: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A FAULT window of 4 periods (wait_factor 1, 3 misses), far below SEQ_AMBIGUOUS;
    the loop stalls (its clock jumps) for SEQ_AMBIGUOUS -+ 2 periods, between two cycles
    with a lockstep arm's state waiting or inside the update of one. Just under, the
    documented rule (the seq tells such a stall) answers with controller torque; just
    over, the clock counts: FAULT and no enabled torque for that state."""
    real = time.clock_gettime
    jump = [0.0]
    monkeypatch.setattr(
        time,
        "clock_gettime",
        lambda c: real(c) + (jump[0] if c == time.CLOCK_BOOTTIME else 0.0),
    )

    def stall() -> None:
        jump[0] += periods / HZ

    ctl = _JumpInUpdate(4, stall) if where == "in-the-update" else FixedTorque()
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, ctl, HZ, WatchdogLimits(wait_factor=1.0, missed_cycles=3))  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE
    arm.answers()
    arm.send_state()
    if where == "between-cycles":
        stall()
    loop.run_cycle()  # state 3
    enabled = [a.seq for a in _enabled(arm.answers())]
    if faults:
        assert loop.state is Lifecycle.FAULT and enabled == [], loop.status
        reason = str(loop.status.last_fault)
        assert reason.endswith("consecutive cycles without a valid state (limit 3)"), reason
    else:
        assert loop.state is Lifecycle.ACTIVE and enabled == [3], loop.status


def test_a_burst_of_duplicates_queued_during_a_hiccup_is_one_cycle_s_not_a_fault() -> None:
    """A hiccup of 10 periods (below SEQ_AMBIGUOUS) while the link delivered state 3 forty
    times (a retransmitting path): the loop answers state 3 once with controller torque,
    counts 39 duplicates, and runs on; the drained duplicates are not 39 consecutive
    duplicate cycles (limit 3)."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(ours, FixedTorque(), HZ)  # type: ignore[arg-type]
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    _cycles(loop, arm, 3)
    arm.answers()
    for _ in range(40):
        arm.send_state(seq=3)
    arm.seq = 4
    time.sleep(10 / HZ)
    loop.run_cycle()
    _cycles(loop, arm, 3)
    assert loop.state is Lifecycle.ACTIVE, loop.status.last_fault
    assert [a.seq for a in _enabled(arm.answers())] == [3, 4, 5, 6]
    assert loop.status.duplicates == 39, loop.status


@pytest.mark.parametrize(
    ("d", "ok"), [("-3", False), ("0.6", False), ("-0.05", True), ("0.5", True)]
)
def test_a_waypoint_distance_out_of_the_configs_range_is_refused_by_line(
    tmp_path: Path, d: str, ok: bool
) -> None:
    """d in mm for m (-3: 3 m into the tissue) passed, and the law clamped it to its
    deepest set-point for the whole scan; a config's d0 of -3 is refused (Distance)."""
    p = tmp_path / "w.csv"
    p.write_text(f"s1,s2,d\n0,0,-0.003\n0.01,0,{d}\n")
    if ok:
        assert waypoints_csv(p, 0.01).W[1, 2] == float(d)
    else:
        with pytest.raises(ValueError, match=rf"w\.csv:3: d {re.escape(d)} m is beyond"):
            waypoints_csv(p, 0.01)


def test_exposed_resolves_dot_dot_after_a_symlink_as_the_kernel_does(tmp_path: Path) -> None:
    """``link/../cache`` with link -> a stranger's directory's child: the kernel opens
    the stranger's directory's cache (.. of the target), not ``link``'s sibling; a
    lexical .. would check the harmless sibling and pass the stranger's."""
    if os.geteuid() != 0:
        pytest.skip("needs root to give a directory to another uid (chown)")
    base = tmp_path / "base"
    base.mkdir(mode=0o755)
    stranger = base / "stranger"
    (stranger / "sub").mkdir(parents=True)
    (stranger / "cache").mkdir()
    for p in (stranger, stranger / "sub", stranger / "cache"):
        p.chmod(0o755)
    os.chown(stranger, 12345, 12345)
    (base / "cache").mkdir(mode=0o755)  # the lexical reading's harmless target
    (base / "link").symlink_to(stranger / "sub")
    why = io.exposed(base / "link" / ".." / "cache")
    assert why is not None and "uid 12345" in why and str(stranger) in why, why


def test_a_relative_xdg_cache_home_is_ignored_as_the_spec_says(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """XDG Base Directory: a relative path in XDG_CACHE_HOME is invalid and ignored.
    Taken, the caches (the compiled kernels, machine code this process runs) moved with
    the working directory, into whatever directory a command ran from."""
    monkeypatch.delenv("MESHIMP_CACHE_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")
    assert cache.default_dir() == tmp_path / ".cache" / "meshimp"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.default_dir() == tmp_path / "xdg" / "meshimp"


@pytest.mark.parametrize("sep", ["\x0c", "\x0b", "\x1c", "\u2028", "\x85"])
def test_csv_lines_are_the_editors_lines_whatever_other_breaks_a_row_holds(
    tmp_path: Path, sep: str
) -> None:
    """str.splitlines also breaks at a form feed, a vertical tab, U+2028 and others, which
    no editor shows as a new line: a row was split in two and every later line number
    was off by one."""
    data = f"x,y,z\n1,2,3{sep}\n4,5,oops\n".encode()
    with pytest.raises(ValueError, match=r"t\.csv:3: not numbers"):
        _rows(tmp_path, data)


@pytest.mark.parametrize(
    ("given", "said"),
    [
        ({"edge_length": -2e-3}, "--edge -2 mm"),
        ({"tolerance": 0.0}, "--tolerance 0 mm"),
        ({"max_hole": -30e-3}, "--max-hole -30 mm"),
        ({"roi_center": (0.0, 0.0, 0.0), "roi_radius": -0.05}, "--roi-radius -0.05 m"),
    ],
)
def test_mesh_prepare_names_a_bad_length_as_its_flag_takes_it(
    given: dict[str, object], said: str
) -> None:
    """--edge, --tolerance and --max-hole take mm (meshimp mesh prepare): the refusal of
    --edge -2 said "--edge -0.002 m", a value and a unit the operator never gave."""
    from meshimp.geometry.prepare import Options, PrepareError, prepare

    V = np.eye(3)
    F = np.array([[0, 1, 2]])
    with pytest.raises(PrepareError, match=rf"m\.obj: {re.escape(said)} is not a finite"):
        prepare(V, F, "m.obj", Options(**given))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("old", "new", "word"),
    [
        ("initial_mode: autonomous", "initial_mode: no", "no"),  # was "False is not a string"
        ("    hands_on: {d: -0.003}", "    on: {d: -0.003}", "on"),  # was "unknown mode True"
        ("    hands_on: {d: -0.003}", "    hands_on: {d: -0.003, x: Off}", "Off"),
    ],
)
def test_a_yaml_1_1_boolean_word_is_named_as_written(
    tmp_path: Path, config_text: str, old: str, new: str, word: str
) -> None:
    """YAML 1.1 reads yes/no/on/off as booleans (YAML 1.2 and people read words): the
    refusal named False or True, which the operator never wrote."""
    with pytest.raises(ConfigError, match=rf"c\.yaml:\d+: {word} reads as a boolean"):
        _load(tmp_path, config_text.replace(old, new, 1))


def test_true_and_false_are_booleans_still(tmp_path: Path, config_text: str) -> None:
    text = config_text.replace("initial_mode: autonomous", "initial_mode: false", 1)
    with pytest.raises(ConfigError, match="initial_mode: False is not a string"):
        _load(tmp_path, text)


@pytest.mark.parametrize("text", ["control.rate_hz=03000", "control.initial_mode=no"])
def test_a_set_value_is_held_to_the_configs_yaml_rules(text: str) -> None:
    from meshimp.cli.experiment import overrides
    from meshimp.experiment import OverrideError

    with pytest.raises(OverrideError, match="YAML 1.1"):
        overrides([text])
