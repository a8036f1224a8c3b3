"""Reading the small CSV tables an operator writes or a spreadsheet exports (touched
points ``x,y,z``, waypoints ``s1,s2,d``): one way for all, each refusal one line naming
the file and the line.

A table is a regular file of at most a given size (a FIFO would block the read for ever,
/dev/zero never end), UTF-8 with or without the byte-order mark spreadsheets write, a
header naming each column once, in any order, spaces around the names and the values
allowed, and at most a given number of rows (read no further than that)."""

from __future__ import annotations

import csv
import io
import math
import os
import re
import stat
from collections.abc import Iterator
from pathlib import Path

from meshimp.geometry.errors import shown

# a decimal number as a CSV holds it: Python's float() also takes "1_0" (10), which no
# spreadsheet means; "nan" and "inf" pass here to be refused as not finite by name
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)", re.I)


def number(cell: str) -> float | None:
    """The number in ``cell`` (spaces around it allowed), or None if it is none."""
    text = cell.strip()
    return float(text) if _NUMBER.fullmatch(text) else None


def read_small(path: Path, max_bytes: int, why: str) -> bytes:
    """The content of the regular file ``path``, of at most ``max_bytes`` (``why``: what
    makes a larger one a mistake), opened without blocking: a FIFO would wait for a
    writer for ever, a device never end.

    Raises:
        OSError: it cannot be opened or read.
        ValueError: not a regular file, or larger (each names the file).
    """
    with open(os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC), "rb") as fh:
        info = os.fstat(fh.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise ValueError(f"{shown(path)}: not a regular file (a FIFO, socket or device)")
        if info.st_size > max_bytes:
            raise ValueError(
                f"{shown(path)}: {info.st_size} bytes, larger than {max_bytes} ({why})"
            )
        return fh.read(max_bytes + 1)


def rows(
    path: str | Path,
    columns: tuple[str, ...],
    what: str,
    max_rows: int,
    max_bytes: int,
    not_numbers: str = "not numbers",
) -> Iterator[tuple[int, list[float]]]:
    """The data rows of the table of ``what`` at ``path`` as (line number, the finite
    numbers in the order of ``columns``); blank lines are skipped. ``not_numbers``
    begins the message on a row that is not.

    Raises:
        ValueError: the file cannot be read, is not a regular file, is larger than
            ``max_bytes`` or not UTF-8; its header is not ``columns`` (a name missing,
            unknown or given twice); a row has another number of values, one that is
            not a number or not finite; more than ``max_rows`` rows. Each names the
            file (and the line).
    """
    p = Path(path)
    name = shown(p)
    try:
        data = read_small(p, max_bytes, f"at most {max_rows} {what}")
    except OSError as exc:
        raise ValueError(f"{name}: cannot read {what}: {exc.strerror}") from exc
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{name}: not UTF-8 text (byte {data[exc.start]:#04x} at offset {exc.start}); "
            "save it as CSV UTF-8"
        ) from None
    # lines end at \n, \r\n or \r only (str.splitlines also breaks at a form feed,
    # U+2028 and others, which no editor shows as a line: the line numbers would be off)
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True)
    want = ",".join(columns)
    try:
        header = next(reader, [])
        names = [h.strip().lower() for h in header]
        twice = sorted({n for n in names if names.count(n) > 1})
        missing = [c for c in columns if c not in names]
        unknown = [n for n in names if n not in columns]
        why = (
            f"{twice[0]} given twice"
            if twice
            else f"missing columns {missing}"
            if missing
            else f"unknown columns {unknown}"
            if unknown
            else None
        )
        if why is not None:
            got = ",".join(header) if header else "(empty file)"
            raise ValueError(f"{name}:1: the header must be {want}, got {got!r} ({why})")
        order = [names.index(c) for c in columns]
        count = 0
        for row in reader:
            line = reader.line_num
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(columns):
                raise ValueError(
                    f"{name}:{line}: expected {len(columns)} values {want}, got {len(row)}"
                )
            count += 1
            if count > max_rows:
                raise ValueError(f"{name}:{line}: more than {max_rows} {what}")
            values = [number(row[i]) for i in order]
            finite = [v for v in values if v is not None]
            if len(finite) < len(values):
                raise ValueError(f"{name}:{line}: {not_numbers}: {','.join(row)!r}")
            if not all(math.isfinite(v) for v in finite):
                raise ValueError(f"{name}:{line}: not finite: {','.join(row)!r}")
            yield line, finite
    except csv.Error as exc:
        raise ValueError(f"{name}:{reader.line_num}: {exc}") from None
