"""``meshimp demo``: emulator + service over UDP loopback, the seed's Lissajous scan."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from meshimp.cli import args as args_


def _demo_seconds(text: str) -> float:
    from meshimp.demo import SETTLE_S

    v = args_.duration(text)
    if v <= SETTLE_S:
        raise argparse.ArgumentTypeError(
            f"{text} s: the first {SETTLE_S:g} s are the landing, which is not scored"
        )
    return v


def command(args: argparse.Namespace) -> int:
    from meshimp import demo

    problem = args_.unwritable(args.out, directory=True)
    if problem is not None:
        print(f"meshimp demo: error: --out {args_.shown(args.out)}: {problem}", file=sys.stderr)
        return 2
    print(
        f"meshimp demo: emulator + service over UDP loopback, Lissajous scan, {args.duration:g} s"
    )

    tty = sys.stdout.isatty()
    shown = -math.inf  # wall time of the last line written to a log

    def progress(done: float, wall: float) -> None:
        nonlocal shown
        if done > 0:
            what = f"scanning: {done:5.1f} / {args.duration:g} s of arm time"
        else:  # no state answered yet: the service is still warming up
            what = "starting (a first run compiles the kernels, about 45 s)"
        if tty:
            print(f"\r  {what} ({wall:4.0f} s wall)".ljust(72), end="", flush=True)
        elif wall - shown >= 10.0:  # a log: a line every 10 s, not a carriage return a second
            shown = wall
            print(f"  {what} ({wall:.0f} s wall)", flush=True)

    try:
        s = demo.run(args.out, args.duration, progress)
    except demo.DemoError as exc:
        end_line = "\n" if tty else ""  # (a progress line is open on a terminal)
        head, _, tail = str(exc).partition("\n")  # the reason, then a log's last lines
        print(f"{end_line}meshimp demo: {head}; logs in {args_.shown(args.out)}", file=sys.stderr)
        if tail:
            print(tail, file=sys.stderr)
        return 1
    if tty:
        print()
    print(f"  s tracking RMSE  {s['rmse_s1_mm']:.2f} / {s['rmse_s2_mm']:.2f} mm (s1 / s2)")
    print(f"  distance RMSE    {s['rmse_d_mm']:.2f} mm (d against d_d; d < 0 is in the tissue)")
    print(
        f"  contact force    {s['force_mean_N']:.2f} +- {s['force_std_N']:.2f} N, "
        f"{s['contact_loss_events']} contact losses"
    )
    print(f"  cycles {s['cycles']}, deadline misses {s['deadline_misses']}, faults {s['faults']}")
    print(f"  wrote {args_.shown(args.out / 'summary.json')} and {', '.join(s['plots'])}")
    print(f"  the scan in Rerun: rerun {args_.shown(args.out / 'telemetry.rrd')}")
    return 0 if s["faults"] == 0 else 1


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    dm = sub.add_parser("demo", help="emulator + service: a Lissajous scan with summary and plots")
    dm.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    dm.add_argument("--duration", type=_demo_seconds, default=25.0, help="seconds of arm time")
    dm.set_defaults(run=command)
