"""``meshimp soak``: a long lockstep HIL run with low-rate faults (meshimp/soak.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from meshimp.cli import args as args_


def command(args: argparse.Namespace) -> int:
    from meshimp import soak

    problem = None if args.out is None else args_.unwritable(args.out, directory=True)
    if problem is not None:
        print(f"meshimp soak: error: --out {args_.shown(args.out)}: {problem}", file=sys.stderr)
        return 2
    result = soak.run(args.cycles, out=args.out)
    if args.json:
        print(args_.dumps({"ok": result.ok, "problems": result.problems, **result.summary}))
    else:
        s = result.summary
        if s:
            print(
                f"{s['cycles']} cycles at {s['rate_hz']:g} Hz lockstep in {s['wall_s']:.0f} s: "
                f"injected {s['injected']}; service {s['service']}; arm {s['arm']}; "
                f"telemetry {s['telemetry']['records']} records; RSS growth after warm-up "
                f"(kB) {s['rss_growth_kb']}"
            )
        print("OK" if result.ok else "\n".join(f"FAILED: {p}" for p in result.problems))
    return 0 if result.ok else 1


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    soak = sub.add_parser(
        "soak", help="lockstep HIL soak (emulator + service, low-rate faults), accounted"
    )
    soak.add_argument(
        "--cycles",
        # (1e30 was taken: a service --duration of 3e26 s, a soak until killed)
        type=args_.at_most(args_.positive_int, 10**12, "over ten years at its 3 kHz"),
        default=1_000_000,
        help="service cycles to run",
    )
    soak.add_argument(
        "--out", type=Path, default=None, help="keep the config, logs and telemetry here"
    )
    soak.add_argument("--json", action="store_true", help="print one JSON object")
    soak.set_defaults(run=command)
