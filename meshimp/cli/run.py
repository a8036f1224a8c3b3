"""``meshimp run``: the service."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from meshimp.cli import args as args_


def command(args: argparse.Namespace) -> int:
    from meshimp.bridge.telemetry import TelemetryError
    from meshimp.bridge.viewer import is_live
    from meshimp.run import run_service
    from meshimp.schema import load

    for dest in args.telemetry:
        if "://" in dest and not is_live(dest):
            print(
                f"meshimp run: error: --telemetry {args_.shown(dest)}: not a Rerun viewer's "
                "address (rerun+http://HOST:PORT/proxy) nor a file",
                file=sys.stderr,
            )
            return 2
        problem = None if is_live(dest) else args_.unwritable(Path(dest))
        if problem is not None:  # checked, not opened: the writer truncates it at the start
            print(
                f"meshimp run: error: --telemetry {args_.shown(dest)}: {problem}", file=sys.stderr
            )
            return 2
    try:
        status = run_service(load(args.config), args.enable, args.duration, args.telemetry)
    except TelemetryError as exc:
        print(f"meshimp run: error: {exc}", file=sys.stderr)
        return 2
    print(args_.dumps(status))
    return 0 if status["faults"] == 0 else 1


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = sub.add_parser("run", help="the service: controller and bridge loop")
    run.add_argument("--config", type=Path, required=True, help="service YAML (config/)")
    run.add_argument(
        "--enable",
        action="store_true",
        help="enable the controller at the arm's first state, however late it comes (a unit "
        "started with the arm; `meshimp ctl enable` expires without a state within "
        "watchdog.enable_timeout)",
    )
    run.add_argument(
        "--duration", type=args_.duration, default=None, help="stop after S s of arm time"
    )
    run.add_argument(
        "--telemetry",
        action="append",
        default=[],
        metavar="DEST",
        help="F.jsonl: JSON lines; F.rrd: a Rerun recording; "
        "rerun+http://HOST:PORT/proxy: a live Rerun viewer (repeat for several)",
    )
    run.set_defaults(run=command)
