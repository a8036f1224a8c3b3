"""``meshimp ctl``: talk to a running service through its control socket."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

from meshimp.cli import args as args_
from meshimp.geometry.io import create

HEADER = "x,y,z"  # what ``meshimp register --points`` reads (geometry.register.read_points)


def command(args: argparse.Namespace) -> int:
    from meshimp.bridge import ctl

    msg: dict[str, Any] = {"cmd": "status" if args.cmd == "touch" else args.cmd}
    out = args.out or Path("touches.csv")
    usage = None
    if args.out is not None and args.cmd != "touch":
        usage = f"--out is for touch, not {args.cmd}"
    elif args.cmd == "mode":
        if len(args.args) != 1:
            usage = "mode needs one name"
        else:
            msg["name"] = args.args[0]
    elif args.cmd == "teleop":
        try:
            msg["v"] = [float(x) for x in args.args]
        except ValueError:
            msg["v"] = []
        if len(msg["v"]) != 2:
            usage = "teleop needs two velocities (m/s in s1, s2)"
    elif args.args:
        usage = f"{args.cmd} takes no arguments"
    elif args.cmd == "touch":
        usage = _touch_file_refusal(out)
    if usage is not None:
        print(f"meshimp ctl: error: {usage}", file=sys.stderr)
        return 2
    try:
        answer = ctl.send(args.socket, msg)
    except OSError as exc:
        print(
            f"meshimp ctl: error: no service at {args_.shown(args.socket)}: {exc}", file=sys.stderr
        )
        return 2
    except (ValueError, RecursionError) as exc:  # (closed without an answer, not JSON)
        print(
            f"meshimp ctl: error: no valid answer from {args_.shown(args.socket)}: {exc}",
            file=sys.stderr,
        )
        return 1
    if not isinstance(answer, dict):
        print(f"meshimp ctl: error: the answer is not an object: {answer!r}"[:300], file=sys.stderr)
        return 1
    if args.cmd == "touch" and answer.get("ok"):
        return _touch(answer.get("status"), out)
    print(args_.dumps(answer))
    return 0 if answer.get("ok") else 1


def _touch_file_refusal(out: Path) -> str | None:
    """Why ``out`` cannot take a touch (checked before asking the service), or None: a
    file a command can write (``args.unwritable``), empty or a touch CSV."""
    problem = args_.unwritable(out)
    if problem is not None:
        return f"--out {args_.shown(out)}: {problem}"
    if not out.exists():  # a new file
        return None
    with out.open("rb") as f:
        head = f.read(len(HEADER) + 64)  # (the header line, not the whole file)
    first = head.split(b"\n", 1)[0].strip()
    if head and first.decode(errors="replace").replace(" ", "").lower() != HEADER:
        return (
            f"--out {args_.shown(out)}: its first line is not the header {HEADER}: not a touch CSV"
        )
    return None


def _touch(status: object, out: Path) -> int:
    """Append the service's current tip position to ``out`` (with the header if new)."""
    tip = status.get("tip") if isinstance(status, dict) else None
    if tip is None:
        why = "this service does not report one"
        if isinstance(status, dict) and "tip" in status:
            why = (
                f"the service is not reading states (state {status.get('state')}, "
                f"{status.get('cycles')} valid states, {status.get('missed')} missed)"
            )
        print(f"meshimp ctl: error: touch: no tip position: {why}", file=sys.stderr)
        return 1
    if not (
        isinstance(tip, list)
        and len(tip) == 3
        and all(isinstance(x, (int, float)) and math.isfinite(x) for x in tip)
    ):
        print(
            f"meshimp ctl: error: touch: the service's tip is not 3 finite numbers: {tip!r}"[:300],
            file=sys.stderr,
        )
        return 1
    row = ",".join(f"{x:.9f}" for x in tip) + "\n"  # (nm: the CSV loses nothing real)
    try:  # (the file may have been replaced since the refusal check: create checks it)
        with create(out, "a+b") as f:
            size = f.seek(0, os.SEEK_END)
            if size == 0:
                row = HEADER + "\n" + row
            else:
                f.seek(size - 1)
                if f.read(1) != b"\n":  # a last line without its newline (edited by hand)
                    row = "\n" + row
            f.write(row.encode())
    except OSError as exc:
        print(f"meshimp ctl: error: --out {args_.shown(out)}: {exc.strerror}", file=sys.stderr)
        return 2
    print(args_.dumps({"ok": True, "tip": tip, "out": str(out)}))
    return 0


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ctl = sub.add_parser("ctl", help="talk to a running service (its control_socket)")
    ctl.add_argument("--socket", type=Path, required=True, help="the service's control_socket")
    ctl.add_argument(
        "cmd", choices=("status", "enable", "disable", "reset", "mode", "teleop", "touch")
    )
    ctl.add_argument("args", nargs="*", help="mode: NAME; teleop: V1 V2 (m/s in s)")
    ctl.add_argument(
        "--out",
        type=Path,
        help="touch: the CSV the tip position (m, base frame) is appended to "
        "(default touches.csv; header x,y,z if new), for meshimp register --points",
    )
    ctl.set_defaults(run=command)
