"""``meshimp sim``: the MuJoCo arm emulator on the protocol, with fault injection."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from meshimp.cli import args as args_

_FAULT_FLAGS = (
    "drop_rate",
    "gap_every",
    "gap_cycles",
    "delay_rate",
    "delay_s",
    "duplicate_rate",
    "corrupt_rate",
    "seed",
)


def _joint(text: str) -> int:
    v = int(text)
    if not 1 <= v <= 7:
        raise argparse.ArgumentTypeError(f"{text} is not a joint (1-7)")
    return v


def command(args: argparse.Namespace) -> int:
    from meshimp.schema import load
    from meshimp.sim import run_emulator

    problem = None if args.truth is None else args_.unwritable(args.truth)
    if problem is not None:  # (written at the end of the run)
        print(f"meshimp sim: error: --truth {args_.shown(args.truth)}: {problem}", file=sys.stderr)
        return 2
    given = {k: getattr(args, k) for k in _FAULT_FLAGS if getattr(args, k) is not None}
    # the command line over the config's emulator.faults and .events, validated with it
    emulator: dict[str, object] = {"faults": given} if given else {}
    events: list[dict[str, object]] = []
    if args.estop_at is not None:
        events.append({"kind": "estop", "at": args.estop_at})
    if args.drive_fault_at is not None:
        fault: dict[str, object] = {"kind": "drive_fault", "at": args.drive_fault_at}
        if args.drive_fault_joint is not None:
            fault["joint"] = args.drive_fault_joint
        events.append(fault)
    if events:
        emulator["events"] = events
    cfg = load(args.config, overrides={"emulator": emulator} if emulator else None)
    print(args_.dumps(run_emulator(cfg, args.duration, args.truth)))
    return 0


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = sub.add_parser("sim", help="the MuJoCo arm emulator on the same protocol")
    sim.add_argument("--config", type=Path, required=True, help="service YAML (config/)")
    sim.add_argument(
        "--duration", type=args_.duration, default=None, help="stop after S s of sim time"
    )
    sim.add_argument("--truth", type=Path, default=None, help="write ground truth JSON here")
    inj = sim.add_argument_group("fault injection on the state frames (overrides emulator.faults)")
    inj.add_argument("--drop-rate", type=args_.fraction, help="fraction not sent")
    inj.add_argument("--gap-every", type=args_.count, help="every N cycles a burst gap...")
    inj.add_argument("--gap-cycles", type=args_.count, help="...of this many cycles")
    inj.add_argument("--delay-rate", type=args_.fraction, help="fraction sent late...")
    inj.add_argument("--delay-s", type=args_.seconds, help="...by this many seconds")
    inj.add_argument("--duplicate-rate", type=args_.fraction, help="fraction sent twice")
    inj.add_argument("--corrupt-rate", type=args_.fraction, help="fraction with one bit flipped")
    inj.add_argument("--seed", type=args_.count, help="random seed of the injection")
    ev = sim.add_argument_group("the arm's own stops (override emulator.events)")
    ev.add_argument(
        "--estop-at", type=args_.positive_float, help="press the e-stop at S s of sim time"
    )
    ev.add_argument("--drive-fault-at", type=args_.positive_float, help="a drive faults at S s...")
    ev.add_argument("--drive-fault-joint", type=_joint, help="...that of joint J (1-7, default 1)")
    sim.set_defaults(run=command)
