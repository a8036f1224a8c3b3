"""The state watchdog's rates (bridge/service.py; docs/protocol.md, "State watchdog
and heartbeat"). The loss budget: a link that loses most states but never
``missed_cycles`` in a row, an arm that sends at a fraction of ``rate_hz``, a drive that
mixes lost and refused states. Before, only runs of misses counted: a seq gap of 3 on
every state (two lost of every three) was controlled for ever at a third of the rate,
the drive holding each answer for three periods. The rate check: an arm faster than
``rate_hz`` (every state answered, the controller's time running fast). In-process
loop with a scripted arm, as tests/test_redteam_s17_state.py."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml

from meshimp.bridge import protocol as P
from meshimp.bridge import service as svc
from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import RATE_WINDOW_S, Lifecycle, ServiceLoop, WatchdogLimits
from meshimp.bridge.transport import open_link
from meshimp.bridge.udp import write_key
from meshimp.schema import load
from tests.services import hil_config, meshimp
from tests.test_redteam_s17_state import LIMITS, Q0, SLOW, Arm, _active, _step, _with
from tests.test_service import FixedTorque

ROOT = Path(__file__).resolve().parents[1]
BOUND_CYCLES = 400  # more than any budget here needs to run out (LOSS_BUDGET 100)


def _corrupt(arm: Arm) -> None:
    """One state frame of the arm's next seq, its payload flipped (the CRC fails)."""
    zero = np.zeros(7)
    good = P.encode_state(P.ArmState(arm.seq % 256, P.STATUS_ENABLED, Q0, zero, zero, zero[:6]))
    arm.end.send(P.STATE_ID, good[:5] + bytes([good[5] ^ 0xFF]) + good[6:])
    arm.seq += 1


def _run_until_fault(loop: ServiceLoop, each: Callable[[], None]) -> int:
    """``each()`` until the loop FAULTs (or BOUND_CYCLES rounds); the rounds run."""
    for n in range(1, BOUND_CYCLES + 1):
        each()
        if loop.state is Lifecycle.FAULT:
            return n
    return 0


def test_two_states_lost_of_every_three_fault() -> None:
    """Seq gap 3 on every state: two misses, then a valid state resets the run; never
    three in a row. FAULT, saying states were missing and the rate at which."""
    loop, arm, _ = _active(wait_factor=SLOW)

    def each() -> None:
        arm.seq += 2  # (two lost on the way)
        _step(loop, arm)

    assert _run_until_fault(loop, each), loop.status
    reason = str(loop.status.last_fault)
    assert "state frames missing" in reason and "one cycle in three" in reason, reason


def test_undecodable_frames_two_of_three_fault() -> None:
    """Two corrupt state frames (CRC fails) before each good one: the same rate of
    cycles without a valid state, through the link's noise. FAULT."""
    loop, arm, _ = _active(wait_factor=SLOW)

    def each() -> None:
        for _ in range(2):
            _corrupt(arm)
            loop.run_cycle()
        _step(loop, arm)

    assert _run_until_fault(loop, each), loop.status
    assert "one cycle in three" in str(loop.status.last_fault), loop.status


def test_an_arm_at_a_third_of_the_rate_faults() -> None:
    """States every third period (an arm configured at 1 kHz, the service at 3 kHz):
    two waits run out between states, each a (late) miss, never three in a row."""
    loop, arm, _ = _active()

    def each() -> None:
        _step(loop, arm)
        loop.run_cycle()
        loop.run_cycle()

    assert _run_until_fault(loop, each), loop.status
    assert loop.status.late > 0, loop.status
    assert "one cycle in three" in str(loop.status.last_fault), loop.status


def test_lost_and_refused_states_count_together() -> None:
    """One state lost and one refused (a glitch) of every four: neither alone outnumbers
    one in three, together they are half the cycles. FAULT."""
    loop, arm, _ = _active(wait_factor=SLOW)
    glitch = _with(Q0, 4, 0.7)

    def each() -> None:
        _step(loop, arm)
        arm.seq += 1  # (one lost)
        _step(loop, arm)
        _step(loop, arm, glitch)

    assert _run_until_fault(loop, each), loop.status


@pytest.mark.parametrize("kind", ["lost", "undecodable"])
def test_one_cycle_in_three_without_a_state_rides_through(kind: str) -> None:
    """The counterpart: one state in three lost on the way (or corrupt) is within the
    budget; control goes on, every valid state answered."""
    loop, arm, _ = _active(wait_factor=SLOW)
    for _ in range(60):
        assert _step(loop, arm) and _step(loop, arm), loop.status
        if kind == "lost":
            arm.seq += 1
        else:
            _corrupt(arm)
            loop.run_cycle()
    assert loop.state is Lifecycle.ACTIVE, loop.status
    assert loop.status.missed >= 59, loop.status


def test_random_loss_of_one_state_in_twenty_rides_through() -> None:
    """A 5% link (seeded: 21 runs of two among 6000 states, none of three, the run
    limit's) at the default limits: within the budget; every valid state answered.
    (With a cap of 2 x missed_cycles alone, two close losses FAULTed it.)"""
    loop, arm, _ = _active(wait_factor=SLOW)
    lost = np.random.default_rng(12).random(6000) < 0.05
    pairs = np.flatnonzero(lost[:-1] & lost[1:])
    assert len(pairs) == 21 and not (lost[:-2] & lost[1:-1] & lost[2:]).any()
    for drop in lost:
        if drop:
            arm.seq += 1
        elif not _step(loop, arm):
            break
    assert loop.state is Lifecycle.ACTIVE, loop.status
    assert loop.status.missed == lost.sum() > 250, loop.status


def test_the_budget_fills_but_does_not_fault_outside_active_and_a_reset_clears_it() -> None:
    """INACTIVE (after a disable) a lossy link is counted, not FAULTed; enabled on it,
    the loop FAULTs within a few states; after a reset the budget starts afresh (two
    states lost in one gap, after the three of the handshake, are within it)."""
    loop, arm, _ = _active(wait_factor=SLOW)
    loop.disable()

    def lossy() -> None:
        arm.seq += 2
        _step(loop, arm)

    for _ in range(BOUND_CYCLES):
        lossy()
    assert loop.state is Lifecycle.INACTIVE and loop.status.faults == 0, loop.status
    loop.enable()
    assert _run_until_fault(loop, lossy) <= 3, loop.status
    loop.reset()
    loop.enable()
    for _ in range(3):
        _step(loop, arm)
    assert loop.state is Lifecycle.ACTIVE, loop.status
    arm.seq += 2
    assert _step(loop, arm) and loop.state is Lifecycle.ACTIVE, loop.status


# -- an arm faster than rate_hz (ServiceLoop check_rate, meshimp run's for every arm but
# the lockstep emulator) ------------------------------------------------------------------

SLOW_RATE = 200.0  # Hz: a rate this process can pace by sleeping


def _paced(check_rate: bool, enable: bool = True, **watchdog: float) -> tuple[ServiceLoop, Arm]:
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(
        ours,
        FixedTorque(),  # type: ignore[arg-type]
        SLOW_RATE,
        # (windows of 15 ms, a silence of 50 ms: rate windows of RATE_WINDOW_S)
        WatchdogLimits(**{"overrun_budget": 1.0, "wait_factor": 3, **watchdog}),  # type: ignore[arg-type]
        state_limits=LIMITS,
        check_rate=check_rate,
    )
    loop.configure()
    if enable:
        loop.enable()
    return loop, Arm(theirs)


def _stream(
    loop: ServiceLoop, arm: Arm, hz: float, seconds: float, every: float = math.inf, jump: int = 0
) -> list[tuple[int, object]]:
    """States on an absolute schedule at ``hz`` for ``seconds`` (or until a FAULT), the
    loop taking each; every ``every`` s the seq jumps by ``jump`` (states lost). The
    frames the loop sent, decoded."""
    start, nxt, sent = time.monotonic(), every, []
    for n in range(int(hz * seconds)):
        if (left := start + n / hz - time.monotonic()) > 0:
            time.sleep(left)
        if n / hz >= nxt:
            arm.seq += jump
            nxt += every
        arm.send()
        loop.run_cycle()
        sent += arm.answers()
        if loop.state is Lifecycle.FAULT:
            break
    return sent


def test_an_arm_three_times_faster_than_rate_hz_faults() -> None:
    """An arm at 600 Hz, the service configured at 200 Hz: every state answered, no
    miss, and the controller's time (the scan's trajectory, the torque-rate limit a
    cycle) ran three times faster than the arm's. FAULT within two windows, naming the
    measured rate."""
    loop, arm = _paced(check_rate=True)
    _stream(loop, arm, 3 * SLOW_RATE, 4 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.FAULT, loop.status
    reason = str(loop.status.last_fault)
    assert "faster than rate_hz" in reason and "200 Hz" in reason, reason


def test_an_arm_at_rate_hz_is_controlled() -> None:
    """The counterpart: at 200 Hz for three windows, ACTIVE throughout."""
    loop, arm = _paced(check_rate=True)
    _stream(loop, arm, SLOW_RATE, 3 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_without_the_rate_check_a_fast_arm_is_the_lockstep_emulator() -> None:
    """check_rate False (the lockstep emulator, at the controller's pace): as fast as
    it goes, no FAULT."""
    loop, arm = _paced(check_rate=False)
    _stream(loop, arm, 3 * SLOW_RATE, 3 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_a_fast_arm_seen_before_enable_faults_at_the_first_active_state() -> None:
    """Measured while INACTIVE (no FAULT: nothing is sent from those states), enabled
    then: FAULT before a window more of control."""
    loop, arm = _paced(check_rate=True, enable=False)
    _stream(loop, arm, 3 * SLOW_RATE, 2.5 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.INACTIVE and loop.status.faults == 0, loop.status
    loop.enable()
    for _ in range(5):
        arm.send()
        loop.run_cycle()
    assert loop.state is Lifecycle.FAULT and "faster than rate_hz" in str(loop.status.last_fault), (
        loop.status
    )


def test_a_state_read_late_does_not_begin_a_window() -> None:
    """The service stalled 0.3 s (under SEQ_AMBIGUOUS periods at 200 Hz: no clock
    misses), its receive buffer full, so the state it reads then is one that waited
    there, and the next one, right after, is 60 periods on (the buffer dropped those
    between). Both intervals are left out (the stall's is longer than the watchdog's
    silence; the catch-up follows it); a window is 10 x that silence, so a late state
    it took in would move its reading by a tenth at most. At rate after, through a
    verdict, ACTIVE."""
    ours, theirs = InprocTransport.pair()
    loop = ServiceLoop(
        ours,
        FixedTorque(),  # type: ignore[arg-type]
        SLOW_RATE,
        WatchdogLimits(overrun_budget=1.0, missed_cycles=100),
        state_limits=LIMITS,
        check_rate=True,
    )
    loop.configure()
    loop.enable()
    arm = Arm(theirs)
    _stream(loop, arm, SLOW_RATE, 1.1 * loop.rate_window)  # (the enable waits for a window)
    assert loop.state is Lifecycle.ACTIVE, loop.status
    arm.send()
    time.sleep(0.3)
    loop.run_cycle()
    arm.seq += 59
    _stream(loop, arm, SLOW_RATE, 1.2 * loop.rate_window)
    assert loop.state is Lifecycle.ACTIVE, loop.status


# -- meshimp run decides by its config ------------------------------------------------


@pytest.mark.parametrize("lockstep", [False, True], ids=["real-arm", "lockstep-emulator"])
def test_meshimp_run_checks_the_rate_of_every_arm_but_the_lockstep_emulator(
    tmp_path: Path, lockstep: bool
) -> None:
    """``meshimp run`` at 200 Hz, this process the arm over the service's UDP link at
    twice that: a state every 2.5 ms, each answered before the next goes (so no state
    is stale in the service's queue, whatever the load: its loss budget is not what is
    tested). A config without an emulator section (a real arm): a rate FAULT, "faster";
    on a machine too loaded for the round trip the arm's rate is what it achieves, and
    the verdict follows it ("slower" below 0.8 x; within 0.7 to 1.4 x either). The
    lockstep emulator's config (its pace is the controller's): no check, the run ends
    on its duration of arm time."""
    cfg = yaml.safe_load(hil_config(tmp_path).read_text())
    cfg["control"]["rate_hz"] = SLOW_RATE
    # (the real arm: 20 windows of 5 ms, a silence of 105 ms, rate windows of 1.05 s;
    # the lockstep emulator's, no silence rule: 3 windows of a second)
    wd = {"missed_cycles": 3, "wait_factor": 200} if lockstep else {"missed_cycles": 20}
    cfg["watchdog"] = {**wd, "overrun_budget": 0.1}
    if not lockstep:
        del cfg["emulator"]
    path = tmp_path / "service.yaml"
    path.write_text(yaml.safe_dump(cfg))
    run = meshimp("-v", "run", "--config", str(path), "--enable", "--duration", "8")
    link = open_link(load(path).bus, "arm")
    try:
        assert link.connect(120.0), "no UDP session with the service"  # type: ignore[attr-defined]
        zero, seq, start = np.zeros(7), 0, time.monotonic()
        status = P.STATUS_ENABLED | P.STATUS_FT_VALID
        while run.poll() is None and seq < 2 * SLOW_RATE * 8:
            if (left := start + seq / (2 * SLOW_RATE) - time.monotonic()) > 0:
                time.sleep(left)
            st = P.ArmState(seq % 256, status, Q0, zero, zero, np.zeros(6))
            link.send(P.STATE_ID, P.encode_state(st))
            end = time.monotonic() + 1.0
            while (f := link.recv(max(end - time.monotonic(), 0.0))) is not None:
                if f[0] == P.TORQUE_ID and P.decode_torque(f[1]).seq == seq % 256:
                    break
            seq += 1
        achieved = seq / (time.monotonic() - start) / SLOW_RATE
        out, err = run.communicate(timeout=60)
    finally:
        link.close()
        if run.poll() is None:
            run.kill()
        run.wait(30)
    faults = [ln for ln in err.splitlines() if "FAULT:" in ln]
    if lockstep:
        assert run.returncode == 0 and not faults, err[-3000:]
        assert "no rate check" in err, err[-3000:]
    elif faults or not 0.7 <= achieved <= 1.4:
        assert run.returncode == 1, (achieved, err[-3000:])
        how = "faster" if achieved > 1.0 else "slower"
        assert len(faults) == 1 and f"{how} than rate_hz 200 Hz" in faults[0], (achieved, faults)


# -- red team helper-75: an arm that escaped the rate check ---------------------------


def test_an_arm_at_six_tenths_of_rate_hz_faults() -> None:
    """States every 1.67 periods, each within its window (wait_factor 1): no miss at all,
    so the loss budget never saw it, and the controller's time ran at 0.6 of the arm's.
    FAULT, naming the rate."""
    loop, arm = _paced(check_rate=True, wait_factor=1)
    _stream(loop, arm, 0.6 * SLOW_RATE, 4 * RATE_WINDOW_S)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert "slower than rate_hz 200 Hz" in str(loop.status.last_fault), loop.status


def test_a_fast_arm_losing_states_now_and_then_still_faults() -> None:
    """3 x rate_hz, and every 0.45 s a run of lost states just short of missed_cycles
    (a seq jump of 11: 55 ms of arm time, more than a tenth of a window): each jump
    began the window again, which never ended. The jump is left out, the rest
    measured: FAULT."""
    loop, arm = _paced(check_rate=True, wait_factor=1, missed_cycles=11)
    _stream(loop, arm, 3 * SLOW_RATE, 4 * RATE_WINDOW_S, 0.45, 10)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert "faster than rate_hz" in str(loop.status.last_fault), loop.status


def test_a_fast_arm_seen_before_enable_gets_no_controlled_cycle() -> None:
    """The verdict stands through the enable handshake: FAULT before the state that
    would enter ACTIVE is controlled (no enabled torque frame at all)."""
    loop, arm = _paced(check_rate=True, enable=False)
    _stream(loop, arm, 3 * SLOW_RATE, 2.5 * RATE_WINDOW_S)
    loop.enable()
    enabled = []
    for _ in range(5):
        arm.send()
        loop.run_cycle()
        enabled += [a for fid, a in arm.answers() if fid == P.TORQUE_ID and a.flags & P.FLAG_ENABLE]  # type: ignore[attr-defined]
    assert loop.state is Lifecycle.FAULT and enabled == [], (loop.status, enabled)


def test_refused_states_between_accepted_ones_do_not_shorten_their_interval() -> None:
    """At rate, one state in three a glitch (refused; within the loss budget): the
    accepted state after it is two periods on, and the wall-clock since the last
    *accepted* state is two periods too (not one, since the refused frame). ACTIVE."""
    loop, arm = _paced(check_rate=True)
    glitch = _with(Q0, 4, 0.7)
    start = time.monotonic()
    for n in range(int(3 * RATE_WINDOW_S * SLOW_RATE)):
        if (left := start + n / SLOW_RATE - time.monotonic()) > 0:
            time.sleep(left)
        arm.send(glitch if n % 3 == 2 else Q0)
        loop.run_cycle()
        arm.answers()
    assert loop.state is Lifecycle.ACTIVE and loop.status.implausible >= 100, loop.status


def test_an_emulator_section_without_lockstep_timing_written_is_no_lockstep_emulator(
    tmp_path: Path,
) -> None:
    """A real arm's config on a loopback bus (config/hands_on.yaml) with an emulator
    section for its start pose only: timing defaults to lockstep, which turned the rate
    check (and the seq window's bound) off for that arm. Only timing: lockstep written
    in the file makes the lockstep emulator."""
    cfg = yaml.safe_load((ROOT / "config/hands_on.yaml").read_text())
    cfg["emulator"] = {"q_start": [0.0, 0.5, 0.0, 1.7, 0.0, 0.9, 0.0]}
    for section, key in (("robot", "model"), ("surface", "mesh")):  # (relative to config/)
        cfg[section][key] = str(ROOT / "config" / cfg[section][key])
    cfg["bus"]["key_file"] = str(tmp_path / "udp.key")
    write_key(tmp_path / "udp.key")
    path = tmp_path / "real.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert not load(path).lockstep_emulator
    cfg["emulator"]["timing"] = "lockstep"
    path.write_text(yaml.safe_dump(cfg))
    assert load(path).lockstep_emulator


# -- red team helper-76 ---------------------------------------------------------------


def test_a_slow_arm_within_wide_windows_faults() -> None:
    """wait_factor 20 at 200 Hz (a silence of 61 periods, 305 ms, before the FAULT): an
    arm sending every 60 ms (a twelfth of rate_hz) has no miss, and each interval was
    longer than a tenth of a 0.5 s window, so all were left out and no window ever
    closed. Intervals up to the watchdog's silence count now (the window is 10 x it)."""
    loop, arm = _paced(check_rate=True, wait_factor=20)
    _stream(loop, arm, SLOW_RATE / 12, 4.0)
    assert loop.state is Lifecycle.FAULT, loop.status
    assert "slower than rate_hz" in str(loop.status.last_fault), loop.status


def test_a_verdict_does_not_outlive_a_silence_of_the_arm() -> None:
    """A 0.6 x arm measured INACTIVE (verdict: slower), then silent for longer than a
    window, then at rate: enabling it is no FAULT (what is at the other end now is
    measured afresh)."""
    loop, arm = _paced(check_rate=True, enable=False)
    # (a window left 0.8 full: its part of the old arm's must go with the verdict)
    _stream(loop, arm, 0.6 * SLOW_RATE, 2.8 * RATE_WINDOW_S)
    time.sleep(1.5 * RATE_WINDOW_S)
    _stream(loop, arm, SLOW_RATE, 0.05)
    loop.enable()
    _stream(loop, arm, SLOW_RATE, 1.3 * RATE_WINDOW_S)  # (held until a window closes)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_the_loop_s_own_pauses_read_no_slower_arm(monkeypatch: pytest.MonkeyPatch) -> None:
    """enable()'s collection pauses the loop while a streaming arm goes on: after it the
    seq gap is not trusted (one period, for the pause's 30 ms, under the watchdog's
    silence). Counted, eight pauses in a window read the arm slower and the next enable
    FAULTed; left out, it is ACTIVE."""
    loop, arm = _paced(check_rate=True, enable=False)

    def collect() -> None:  # (the arm streams through the pause: 6 states queued)
        time.sleep(0.03)
        for _ in range(6):
            arm.send()

    monkeypatch.setattr(svc.gc, "collect", collect)
    for _ in range(8):
        _stream(loop, arm, SLOW_RATE, 0.1)
        loop.enable()
        loop.disable()
    loop.enable()
    _stream(loop, arm, SLOW_RATE, 0.2)
    assert loop.state is Lifecycle.ACTIVE, loop.status


def test_a_drive_glitching_every_third_state_logs_once_a_second(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Within the loss budget, a glitch every third state was one warning each: at 3 kHz
    a thousand lines a second in the journal. The first, then at most one a second; the
    status counts them all."""
    loop, arm, _ = _active(wait_factor=SLOW)
    glitch = _with(Q0, 4, 0.7)
    with caplog.at_level("WARNING", logger="meshimp.bridge"):
        for _ in range(40):
            _step(loop, arm)
            _step(loop, arm)
            _step(loop, arm, glitch)
    refused = [r for r in caplog.records if "refused state" in r.getMessage()]
    assert loop.status.implausible == 40 and 1 <= len(refused) <= 2, len(refused)


def test_one_long_silence_before_enable_does_not_fill_the_budget(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The test process descheduled 0.5 s while INACTIVE (1500 periods counted by the
    clock) filled the budget to its cap, so after enabling, the next two lost states
    FAULTed by the budget (a full run's test failed so, under load): a run is the run
    limit's, and counts in the budget up to missed_cycles only."""
    loop, arm, _ = _active()
    loop.disable()
    real, stall = svc._now, 0.5
    monkeypatch.setattr(svc, "_now", lambda: real() + stall)
    _step(loop, arm)
    assert loop.status.missed >= svc.SEQ_AMBIGUOUS, loop.status
    loop.enable()
    for _ in range(4):
        _step(loop, arm)
    assert loop.state is Lifecycle.ACTIVE, loop.status
    for _ in range(2):  # (two lost, one good: twice)
        arm.seq += 2
        assert _step(loop, arm) and loop.state is Lifecycle.ACTIVE, loop.status
