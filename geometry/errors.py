"""Errors raised for surfaces that cannot be used. Each message names the defect and where."""

from __future__ import annotations

from collections.abc import Iterable
from os import PathLike
from typing import SupportsInt


class MeshError(Exception):
    """Root of every geometry error: the surface refused to load or preprocess."""


class MeshFileError(MeshError):
    """The file is missing, unreadable, or of a format we do not read."""


class EmptyMeshError(MeshError):
    """No vertices or no faces."""


class NonFiniteVertexError(MeshError):
    """Vertex coordinates contain NaN or Inf."""


class FaceIndexError(MeshError):
    """Faces are not (M, 3) integer ids into the vertex array."""


class DegenerateFaceError(MeshError):
    """Faces with a repeated vertex or (near) zero area."""


class NonManifoldError(MeshError):
    """Edges shared by more than two faces, or vertices whose faces form several fans."""


class WindingError(MeshError):
    """Faces are not consistently oriented and repair was not allowed."""


class ComponentError(MeshError):
    """The mesh has several connected components."""


class TopologyError(MeshError):
    """The parametrization needs a disk (one boundary loop, no handles)."""


class UnitsError(MeshError):
    """The extent does not look like the declared units."""


def shown(path: str | PathLike[str]) -> str:
    """``path`` as a message prints it: as it is, or its repr if it holds a newline or
    another character not printable, so that a hostile file name can neither split nor
    forge a line of an error or of the service's log, nor send a control sequence to a
    terminal. A repr is printable: what was shown once is shown as it is again."""
    text = str(path)
    return text if text.isprintable() else repr(text)


def preview(ids: Iterable[SupportsInt], limit: int = 8) -> str:
    """Render the first ``limit`` ids and the total count, e.g. ``[3, 17] (2 in all)``."""
    seq = [int(i) for i in ids]
    head = ", ".join(str(i) for i in seq[:limit])
    more = ", ..." if len(seq) > limit else ""
    return f"[{head}{more}] ({len(seq)} in all)"
