"""The ``meshimp`` command line, one module a command. User mistakes end in one clear
line, never a traceback."""

from __future__ import annotations

import argparse
import faulthandler
import logging
import sys

from meshimp.bridge.transport import TransportError
from meshimp.cli import (
    bench,
    busload,
    config,
    ctl,
    demo,
    experiment,
    mesh,
    register,
    run,
    sim,
    soak,
)
from meshimp.geometry import MeshError
from meshimp.schema import ConfigError

COMMANDS = (mesh, register, run, ctl, sim, demo, experiment, busload, config, bench, soak)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshimp", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    # a crash in a compiled extension (numba, pinocchio, MuJoCo) leaves the Python stack
    # of every thread on stderr (the journal, under systemd), not just a signal number;
    # on the process's own stderr (a caller's sys.stderr may have no descriptor), unless
    # already on (python -X faulthandler, pytest), or none (started with fd 2 closed:
    # ``2>&-``, where enable raised and the command failed with nothing said)
    if not faulthandler.is_enabled() and sys.__stderr__ is not None:
        faulthandler.enable(sys.__stderr__)
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.run(args))
    except (MeshError, ConfigError, TransportError) as exc:
        print(f"meshimp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
