"""How a user's values appear in error messages: cut short, so that a message stays one
line whatever was given (a 100 kB frame name, a YAML alias bomb). The lowest layer that
quotes a user's value is this one (``control.robot``); the bridge and the service
config use the same (``bridge.transport``, ``meshimp.schema``)."""

from __future__ import annotations

import reprlib

_repr = reprlib.Repr()
_repr.maxlist = _repr.maxtuple = 8  # a joint vector whole
_repr.maxstring = _repr.maxother = 60
_repr.maxlevel = 2  # nested lists (YAML aliases can nest deeply) as [...]


def show(value: object) -> str:
    """A config's value as the file has it, cut short if long (a message stays one line,
    an alias bomb a few bytes)."""
    return _repr.repr(value)
