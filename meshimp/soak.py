"""``meshimp soak``: a long lockstep HIL run with low-rate faults, and its bookkeeping.

The emulator and the service run as two processes over UDP loopback (as in
``tests/test_hil.py``), the service with JSON-lines telemetry. The fault injector is on
only while the drives are enabled (so each fault lands while the service is running and
can be held against its counters). Afterwards every state frame is accounted for, the
processes' resident memory sampled during the run is checked for growth, and the
telemetry file holds one record for every cycle answered with controller torque.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from meshimp.geometry.io import create
from meshimp.hw_sim.faults import Injection
from meshimp.loopback import hands_on_config

# low rates: over a million cycles about a hundred of each, and never more than
# missed_cycles - 1 in a row (the gap), so the service rides through every one
LOW_RATES = Injection(
    drop_rate=1e-4,
    corrupt_rate=1e-4,
    duplicate_rate=1e-4,
    delay_rate=1e-4,
    delay_s=0.0005,
    gap_every=100_000,
    gap_cycles=2,
    seed=15,
)
RSS_EVERY_S = 1.0
# growth allowed from the first sample after warm-up to the end (the allocator's arenas
# and numpy's caches settle within the first seconds; a leak of one small object a
# cycle is 30-100 MB over a million cycles)
RSS_GROWTH_MAX_KB = 4096


@dataclass(frozen=True)
class Result:
    ok: bool
    problems: list[str]
    summary: dict[str, Any]


def _config(tmp: Path, rate_hz: float, faults: Injection) -> Path:
    cfg = hands_on_config(tmp, rate_hz)
    cfg |= {
        # lockstep on a shared machine, where a process may wait most of a second for a
        # core (docs/benchmarks-log.md: three 300 ms waits in a row while the arm was not
        # scheduled FAULTed a run): the arm waits 0.5 s for each answer, the service the
        # longest wait the schema allows (1 s) for each state before a miss; the 3-cycle
        # limit as deployed
        "watchdog": {"missed_cycles": 3, "wait_factor": 1.0 * rate_hz, "overrun_budget": 0.01},
        "emulator": {
            "timing": "lockstep",
            "wait_s": 0.5,  # (each corrupted state costs the run this long; a dropped one not)
            "t_wd": 0.003,
            "k_object": 3000,
            "faults": faults.model_dump(),
        },
    }
    p = tmp / "soak.yaml"
    with create(p) as fh:
        yaml.safe_dump(cfg, fh)
    return p


def _rss_kb(pid: int) -> int | None:
    try:
        for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1])
    except OSError:
        pass
    return None


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _telemetry(path: Path, period: float) -> dict[str, Any]:
    """Records, and whether arm time and seq advance together from one to the next."""
    records = broken = 0
    prev: tuple[float, int] | None = None
    with path.open() as fh:
        for line in fh:
            rec = json.loads(line)
            t, seq = float(rec["t"]), int(rec["seq"])
            if prev is not None:
                steps = round((t - prev[0]) / period)
                if steps < 1 or (prev[1] + steps) % 256 != seq:
                    broken += 1
            prev = (t, seq)
            records += 1
    return {"records": records, "discontinuities": broken}


def _settled(samples: list[int], active_at: int, every: float) -> int:
    """The sample from which RSS should stay flat: 2 s after the service went ACTIVE (the
    allocator's arenas and the caches of numpy and numba settle by then)."""
    return min(active_at + max(round(2.0 / every), 1), max(len(samples) - 3, 0))


def _growth_kb(samples: list[int], settled: int) -> int:
    """The end's RSS less the settled one."""
    return max(samples[-3:]) - samples[settled] if len(samples) >= 3 else 0


def _accounting(
    svc: dict[str, Any], emu: dict[str, Any], tel: dict[str, int], cycles: int
) -> list[str]:
    """What the service's status, the arm's summary and the telemetry file do not agree
    on: every state frame answered in time, answered late, or lost for a reason."""
    problems: list[str] = []
    inj = emu["injected_while_answered"]
    lost = inj["dropped"] + inj["corrupted"]

    def check(ok: bool, what: str) -> None:
        if not ok:
            problems.append(what)

    check(svc["faults"] == 0, f"service faulted: {svc['last_fault']}")
    check(not emu["watchdog"], "the drive watchdog tripped")
    # the service's duration is arm time, in which a missed cycle counts
    ran = svc["cycles"] + svc["missed"]
    check(ran >= cycles - 1, f"{ran} cycles run or missed of {cycles}")
    # every state frame: answered in time, answered late, or lost for a reason injected
    check(
        emu["answered"] + emu["late"] == svc["cycles"],
        f"arm saw {emu['answered']} answers in time and {emu['late']} late, the service "
        f"ran {svc['cycles']} cycles",
    )
    # a state found queued behind a newer one is stale to the service (the newer is
    # answered, the older counted missed) and unanswered to the arm, with no late answer
    stale = svc["stale"]
    check(
        emu["missed"] == lost + emu["late"] + emu["enable_edge"] + emu["unexplained"]
        and emu["unexplained"] == stale,
        f"arm: {emu['missed']} unanswered states: {lost} dropped or corrupted, "
        f"{emu['late']} answered late, {emu['enable_edge']} sent before the drives enabled, "
        f"{emu['unexplained']} unexplained by these (the service found {stale} stale)",
    )
    # the service's misses besides: waits that ran out before a state that then came
    # (the arm stalled; it took the answer in time), and the state in flight at the
    # enable edge (unless it was sent before the service's first read)
    late = svc["late"]
    check(
        lost + stale + late <= svc["missed"] <= lost + stale + late + emu["enable_edge"],
        f"service: {svc['missed']} missed, {lost} dropped or corrupted, {stale} stale, "
        f"{late} waits that ran out before the state came and {emu['enable_edge']} at the "
        "enable edge",
    )
    check(
        svc["bad_frames"] == inj["corrupted"],
        f"service: {svc['bad_frames']} bad frames, {inj['corrupted']} corrupted",
    )
    check(
        svc["duplicates"] == inj["duplicated"],
        f"service: {svc['duplicates']} duplicates, {inj['duplicated']} duplicated",
    )
    # telemetry: one record for each cycle answered with controller torque, in time or late
    check(
        tel["records"] == emu["torque_answers"] and svc["telemetry_drops"] == 0,
        f"telemetry: {tel['records']} records, {emu['torque_answers']} torque answers, "
        f"{svc['telemetry_drops']} dropped",
    )
    check(tel["discontinuities"] == 0, f"telemetry: {tel['discontinuities']} records out of step")
    return problems


def run(
    cycles: int,
    rate_hz: float = 3000.0,
    faults: Injection = LOW_RATES,
    out: Path | None = None,
    rss_every_s: float = RSS_EVERY_S,
) -> Result:
    """Soak ``cycles`` service cycles; the files go to ``out`` (default: a temporary
    directory, removed)."""
    with tempfile.TemporaryDirectory(prefix="meshimp-soak-") as scratch:
        tmp = Path(scratch) if out is None else out
        tmp.mkdir(parents=True, exist_ok=True)
        return _run(cycles, rate_hz, faults, tmp, rss_every_s)


def _run(cycles: int, rate_hz: float, faults: Injection, tmp: Path, every: float) -> Result:
    config = _config(tmp, rate_hz, faults)
    arm_out, telemetry = tmp / "arm.json", tmp / "telemetry.jsonl"
    logs = {name: create(tmp / f"{name}.log") for name in ("arm", "service")}
    py = [sys.executable]
    arm = subprocess.Popen(
        [*py, "-m", "meshimp.soak", str(config), str(arm_out)],
        stdout=logs["arm"],
        stderr=subprocess.STDOUT,
    )
    service_out = tmp / "service.json"
    duration = cycles / rate_hz
    started = time.monotonic()
    with create(service_out) as so:
        service = subprocess.Popen(
            [*py, "-m", "meshimp", "run", "--config", str(config), "--enable"]
            + ["--duration", repr(duration), "--telemetry", str(telemetry)],
            stdout=so,
            stderr=logs["service"],
        )
        rss: dict[str, list[int]] = {"service": [], "writer": [], "arm": []}
        stop = threading.Event()

        active_at: list[int] = []  # the sample when the first record was written

        def sample() -> None:
            while not stop.wait(every):
                if not active_at and telemetry.exists() and telemetry.stat().st_size:
                    active_at.append(len(rss["service"]))
                writer = _children(service.pid)
                for name, pid in (("service", service.pid), ("arm", arm.pid)):
                    kb = _rss_kb(pid)
                    if kb is not None:
                        rss[name].append(kb)
                if writer and (kb := _rss_kb(writer[0])) is not None:
                    rss["writer"].append(kb)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            while service.poll() is None:
                if arm.poll() is not None:
                    service.send_signal(signal.SIGTERM)
                    service.wait(30)
                    break
                time.sleep(0.2)
        finally:
            stop.set()
            sampler.join()
            if arm.poll() is None:
                arm.send_signal(signal.SIGTERM)
            arm.wait(60)
            if service.poll() is None:
                service.kill()
                service.wait()
    wall = time.monotonic() - started
    for fh in logs.values():
        fh.close()
    try:
        svc = json.loads(service_out.read_text())
    except (OSError, ValueError):
        tail = (tmp / "service.log").read_text()[-1500:]
        return Result(False, [f"the service ended without its status: {tail}"], {})
    try:
        emu = json.loads(arm_out.read_text())
    except (OSError, ValueError):
        tail = (tmp / "arm.log").read_text()[-1500:]
        return Result(False, [f"the emulator ended without its summary: {tail}"], {})
    tel = _telemetry(telemetry, 1.0 / rate_hz)
    inj = emu["injected_while_answered"]
    problems = _accounting(svc, emu, tel, cycles)
    start = _settled(rss["service"], active_at[0] if active_at else 0, every)
    with create(tmp / "rss.json") as fh:
        json.dump({"every_s": every, "settled": start, **rss}, fh)
    growth = {name: _growth_kb(s, min(start, max(len(s) - 3, 0))) for name, s in rss.items()}
    for name, kb in growth.items():
        if kb > RSS_GROWTH_MAX_KB:
            problems.append(f"{name}: RSS grew {kb} kB (limit {RSS_GROWTH_MAX_KB})")
    summary = {
        "cycles": svc["cycles"],
        "wall_s": round(wall, 1),
        "rate_hz": rate_hz,
        "service": {
            k: svc[k]
            for k in (
                "missed",
                "timeouts",
                "late",
                "bad_frames",
                "duplicates",
                "stale",
                "out_of_order",
                "overruns",
                "faults",
                "telemetry_drops",
            )
        },
        "arm": {
            k: emu[k]
            for k in ("answered", "late", "missed", "enable_edge", "unexplained", "torque_answers")
        },
        "injected": inj,
        "telemetry": tel,
        "rss_kb": {
            name: {"settled": s[min(start, len(s) - 1)], "last": s[-1], "samples": len(s)}
            for name, s in rss.items()
            if s
        },
        "rss_growth_kb": growth,
    }
    return Result(not problems, problems, summary)


def _arm(config: Path, out: Path) -> None:
    """The emulator side: ``meshimp sim`` without its ground-truth record (which grows a
    few objects a cycle), counting answers and faults while the service answers."""
    import gc

    from meshimp.bridge import protocol as P
    from meshimp.bridge.transport import open_link
    from meshimp.hw_sim.emulator import Emulator
    from meshimp.hw_sim.faults import Injector
    from meshimp.schema import load
    from meshimp.sim import emulator_config

    cfg = load(config)

    class SoakArm(Emulator):
        """Each state it sent while the drives were enabled and got no answer in time
        is explained: the injector removed it, its answer came late (in the next
        cycle's wait), or it was in flight when the drives enabled (sent before)."""

        def __init__(self, *args: Any) -> None:
            super().__init__(*args)
            self._faulty, self._clean = self.injector, Injector(Injection())
            self.answered = self.torque_answers = self.late = 0
            self.unexplained = self.enable_edge = 0
            self.lost_at_answer = dict(vars(self._faulty.counts))
            self._lost_now = self._sent_enabled = False
            self._pending: int | None = None  # seq of a miss not yet explained

        def _lost(self) -> int:
            return self._faulty.counts.dropped + self._faulty.counts.corrupted

        def _send_state(self) -> None:
            # faults only while the drives are enabled: the service is then running
            self.injector = self._faulty if self.enabled else self._clean
            before = self._lost()
            super()._send_state()
            self._lost_now, self._sent_enabled = self._lost() > before, self.enabled

        def _handle(self, fid: int, data: bytes) -> bool:
            answer = super()._handle(fid, data)
            if answer:
                self.answered += 1
                self.torque_answers += bool(data[1] & P.FLAG_ENABLE)
                # what was injected up to the state just answered (a state sent after
                # the service's last answer is nobody's to count)
                self.lost_at_answer = dict(vars(self._faulty.counts))
            elif fid == P.TORQUE_ID and self._pending is not None:
                try:
                    late = P.decode(fid, data).seq == self._pending  # type: ignore[union-attr]
                except P.ProtocolError:
                    late = False
                if late:
                    self.late += 1
                    self.torque_answers += bool(data[1] & P.FLAG_ENABLE)  # (recorded too)
                    self._pending = None
            return answer

        def step(self) -> None:
            missed, pending = self.missed, self._pending
            super().step()
            if pending is not None and self._pending == pending:
                self.unexplained += 1  # no late answer in this cycle's wait either
            self._pending = None
            if self.missed > missed and not self._lost_now:
                if self._sent_enabled:
                    self._pending = (self.seq - 1) % 256
                else:
                    self.enable_edge += 1

        def _record(self) -> None:
            pass

    link = open_link(cfg.bus, "arm")
    emu = SoakArm(emulator_config(cfg), link)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    gc.collect()
    gc.freeze()
    gc.disable()
    while not stop.is_set():
        emu.step()
    link.close()
    summary = emu.summary()
    summary.update(
        answered=emu.answered,
        torque_answers=emu.torque_answers,
        late=emu.late,
        unexplained=emu.unexplained,
        enable_edge=emu.enable_edge,
        injected_while_answered=emu.lost_at_answer,
    )
    with create(out) as fh:
        json.dump(summary, fh)


if __name__ == "__main__":
    _arm(Path(sys.argv[1]), Path(sys.argv[2]))
    os._exit(0)
