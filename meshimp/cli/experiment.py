"""``meshimp experiment``: the seed's Sec. III experiments in the emulator, beside its
numbers (meshimp/experiment.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import yaml

from meshimp.cli import args as args_
from meshimp.cli.demo import _demo_seconds
from meshimp.experiment import EXPERIMENTS, OverrideError


def overrides(texts: list[str]) -> dict[str, Any]:
    """The ``--set KEY=VALUE`` options as ``with_overrides`` takes them: VALUE as YAML
    reads it; a key given again counts where it is given last (a key in order, as the
    options set it, so that the result's record is what was applied).

    Raises:
        OverrideError: not KEY=VALUE, an empty key (or part), VALUE not YAML or not
            as a config holds it (``meshimp.schema.parse_yaml``).
    """
    from meshimp.schema import ConfigError, parse_yaml

    out: dict[str, Any] = {}
    for text in texts:
        key, eq, value = text.partition("=")
        if not eq:
            raise OverrideError(f"{text}: not KEY=VALUE")
        if "" in key.split("."):
            raise OverrideError(f"{text}: an empty key" + (" part" if key else ""))
        out.pop(key, None)
        try:
            out[key] = parse_yaml(value, "VALUE")
        except (yaml.YAMLError, RecursionError) as exc:
            raise OverrideError(
                f"{text}: VALUE is not YAML: {' '.join(str(exc).split())}"
            ) from None
        except ConfigError as exc:
            raise OverrideError(f"{text}: {exc}") from None
    return out


def command(args: argparse.Namespace) -> int:
    from meshimp import experiment
    from meshimp.schema import ConfigError

    problem = args_.unwritable(args.out, directory=True)
    if problem is not None:
        print(
            f"meshimp experiment: error: --out {args_.shown(args.out)}: {problem}", file=sys.stderr
        )
        return 2
    names = EXPERIMENTS if "all" in args.name else tuple(dict.fromkeys(args.name))
    shown = {n: -10.0 for n in names}

    def progress(name: str, done: float, wall: float) -> None:
        if wall - shown[name] >= 10.0:  # a line every 10 s, on stderr (stdout: --json)
            shown[name] = wall
            print(f"  {name}: {done:5.1f} s of arm time ({wall:.0f} s wall)", file=sys.stderr)

    try:
        sets = overrides(args.set)
        results = experiment.run(names, args.out, args.seconds, progress, args.ideal, sets)
    except OverrideError as exc:
        print(f"meshimp experiment: error: --set {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:  # (one line: experiment.check)
        print(f"meshimp experiment: error: {'--set: ' if sets else ''}{exc}", file=sys.stderr)
        return 2
    if args.json:
        print(args_.dumps(results))
    else:
        print((args.out / "table.md").read_text(), end="")
        print(
            f"wrote {args_.shown(args.out / 'table.md')} and the plots in "
            f"{args_.shown(args.out / '<experiment>')}/"
        )
    failed = [n for n, r in results.items() if "error" in r or r["faults"]]
    for name in failed:
        r = results[name]
        log = args_.shown(args.out / name / "service.log")
        why = r.get("error") or f"{r['faults']} faults (see {log})"
        print(f"meshimp experiment: {name}: {why}", file=sys.stderr)
    return 1 if failed else 0


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ex = sub.add_parser(
        "experiment",
        help="the paper's Sec. III experiments (emulator + service), beside its numbers",
    )
    ex.add_argument(
        "name", nargs="+", choices=(*EXPERIMENTS, "all"), help="which experiments (all: the four)"
    )
    ex.add_argument("--out", type=Path, default=Path("out/experiment"), help="output directory")
    ex.add_argument("--json", action="store_true", help="print one JSON object")
    ex.add_argument(
        "--ideal",
        action="store_true",
        help="the ideal emulator (the body is the mesh, perfect sensors): no emulator.realism "
        "(and no control.friction_compensation)",
    )
    ex.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set KEY, a dotted path into each experiment's YAML (mappings it lacks made), "
        "to VALUE read as YAML (null: as null in the file; [1, 2]; {}); repeatable, in order "
        "(a key given again: the last); after --ideal, so --ideal --set emulator.realism={} "
        "is the realistic emulator without the friction compensation; paths absolute; "
        "recorded as 'overrides' in result.json, --json and table.md",
    )
    ex.add_argument(
        "--seconds",
        type=_demo_seconds,
        default=None,
        help="arm seconds each (default: one period of the Lissajous, 52.4 s)",
    )
    ex.set_defaults(run=command)
