"""Argument types of the command line (each refuses a bad value with a message naming
it), the one way to declare a command, and the one way to print JSON."""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from meshimp.geometry.errors import shown as shown  # (re-exported: the commands call args_.shown)


def dumps(obj: Any) -> str:
    """``obj`` as JSON (RFC 8259): a non-finite float is ``null`` (Python's ``Infinity``
    and ``NaN`` are refused by strict parsers: jq, JavaScript, serde_json), e.g. r_min of
    a flat mesh."""

    def finite(x: Any) -> Any:
        if isinstance(x, float):
            return x if math.isfinite(x) else None
        if isinstance(x, dict):
            return {k: finite(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [finite(v) for v in x]
        return x

    return json.dumps(finite(obj), allow_nan=False)


def command(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    help: str,
    run: Callable[[argparse.Namespace], int],
    json_help: str = "print one JSON object",
) -> argparse.ArgumentParser:
    """The parser of command ``name``, which ``run`` carries out; every command prints
    text for a reader or, with ``--json``, the same result for a program."""
    parser = sub.add_parser(name, help=help)
    parser.add_argument("--json", action="store_true", help=json_help)
    parser.set_defaults(run=run)
    return parser


def unwritable(path: Path, directory: bool = False) -> str | None:
    """Why a command could not write its output ``path``, or None; checked before
    anything starts. A file: an existing one is kept as it is until the command writes
    it (a refused config must not cost yesterday's record). With ``directory``: the
    directory the command writes its files into, made if missing. Its writers open
    files with ``meshimp.geometry.io.create``, which follows no symlink at the name and
    writes in no directory another user can change (``io.exposed``): an output file
    that is a symlink, or in such a directory, is refused here, not at the end of a
    run."""
    from meshimp.geometry.io import exposed, foreign_symlink, strangers
    from meshimp.schema import kernel_tree

    link = foreign_symlink(path)
    if link is not None:  # (before mkdir, which would follow it)
        return link
    tree = kernel_tree(path)
    if tree is not None:  # (as root os.access passes there, and writes fail later)
        kind = "directory" if directory else "file"
        return f"under {shown(tree)}, the kernel's; name a {kind} of your own"
    unsafe = ": another user could change what is written; name a directory of yours"
    why = exposed(path)  # (before mkdir too: nothing is made there)
    if why is not None:
        return why + unsafe
    if directory:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            return "a file is there, not a directory"
        except OSError as exc:
            return f"cannot be made: {exc.strerror}"
        why = exposed(path)  # (a umask that lets others write what mkdir made)
        if why is not None:
            return why + unsafe
        return None if os.access(path, os.W_OK | os.X_OK) else "not writable"
    try:
        if path.is_symlink():  # (a dangling one too: it would create what it names)
            return "a symlink (an output file is not written through one); name its target"
        st = path.stat()
        mode = st.st_mode
    except (FileNotFoundError, NotADirectoryError):
        mode = None
    except OSError as exc:  # (a name too long, a symlink loop)
        return exc.strerror or str(exc)
    if mode is not None and stat.S_ISDIR(mode):
        return "a directory, not a file"
    if mode is not None and not stat.S_ISREG(mode):  # (a FIFO blocks its open for ever)
        return "not a regular file (a FIFO, socket or device); name a file"
    if mode is not None and (theirs := strangers(st, os.stat(path.parent), path.parent)):
        return f"{theirs}: not written"
    if mode is not None:
        return None if os.access(path, os.W_OK) else "not writable"
    parent = path.parent
    if not parent.is_dir():
        return f"no such directory {shown(parent)}"
    return (
        None if os.access(parent, os.W_OK | os.X_OK) else f"directory {shown(parent)} not writable"
    )


def fraction(text: str) -> float:
    return _zero_to_one(text, "")


def positive_int(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not > 0")
    return v


def positive_float(text: str) -> float:
    v = float(text)
    if not 0.0 < v < math.inf:  # NaN too; inf: a run that never ends is no duration
        raise argparse.ArgumentTypeError(f"{text} is not a finite number > 0")
    return v


_Number = TypeVar("_Number", int, float)


def at_most(
    parse: Callable[[str], _Number], high: float, why: str, low: float | None = None
) -> Callable[[str], _Number]:
    """``parse``, then refuse a value above ``high`` (or below ``low``) saying ``why``: a
    count or a time the command holds in memory or loops over refused by its flag, not
    a MemoryError, an overflow or a run that never ends."""

    def limited(text: str) -> _Number:
        v = parse(text)
        if v > high or (low is not None and v < low):
            bounds = f"at most {high:g}" if low is None else f"{low:g} to {high:g}"
            raise argparse.ArgumentTypeError(f"{text}: {bounds} ({why})")
        return v

    limited.__name__ = parse.__name__  # (argparse's "invalid <name> value" for a non-number)
    return limited


# no arm runs for this long (32 years); a longer value is a typo, and 1e308 times a rate
# overflowed to infinity in the step count
MAX_DURATION_S = 1e9
# seconds a run lasts: finite, > 0, at most MAX_DURATION_S
duration = at_most(positive_float, MAX_DURATION_S, "s: more than any run")


def count(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text} is negative")
    return v


def seconds(text: str) -> float:
    """A delay of at most a second."""
    return _zero_to_one(text, " s")


def _zero_to_one(text: str, unit: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:  # NaN too
        raise argparse.ArgumentTypeError(f"{text}{unit} is not in [0, 1]")
    return v
