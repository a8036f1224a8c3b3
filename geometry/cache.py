"""On-disk cache of preprocessing results, keyed by content, parameters and versions.

The key hashes the input arrays, the preprocessing parameters, the versions of every
library that computes a cached quantity, and the source of the modules that compute
them, so a changed mesh, option, library or algorithm never reuses a stale entry.
Entries are written atomically; an unreadable entry is ignored and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from meshimp.geometry.io import create

log = logging.getLogger("meshimp.geometry")

_LIBRARIES = ("libigl", "numpy", "scipy", "trimesh", "numba")
_SOURCES = ("bvh.py", "differential.py", "parametrize.py", "validate.py", "cache.py", "surface.py")


def default_dir() -> Path:
    """``$MESHIMP_CACHE_DIR``, else ``$XDG_CACHE_HOME/meshimp``, else ``~/.cache/meshimp``."""
    env = os.environ.get("MESHIMP_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "meshimp"


def key(content: Sequence[bytes], params: dict[str, object]) -> str:
    """Hex digest identifying one preprocessing result.

    Args:
        content: the input, as file bytes or array bytes with their shapes.
        params: every option that changes the result.
    """
    h = hashlib.sha256()
    for chunk in content:
        h.update(len(chunk).to_bytes(8, "little"))
        h.update(chunk)
    h.update(json.dumps(params, sort_keys=True).encode())
    for lib in _LIBRARIES:
        h.update(f"{lib}={metadata.version(lib)};".encode())
    here = Path(__file__).resolve().parent
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    return h.hexdigest()


def load(directory: Path, digest: str) -> dict[str, NDArray[np.generic]] | None:
    """The cached arrays for ``digest``, or None if absent or unreadable."""
    path = directory / f"{digest}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError) as exc:
        log.warning("ignoring unreadable cache entry %s: %s", path, exc)
        return None


def store(directory: Path, digest: str, arrays: dict[str, NDArray[np.generic]]) -> None:
    """Write an entry atomically; failure to write is logged, never raised."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tmp = directory / f".{digest}.{os.getpid()}.tmp.npz"
        with create(tmp, "wb") as fh:  # (a shared cache directory: no planted symlink)
            np.savez(fh, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, directory / f"{digest}.npz")
    except OSError as exc:
        log.warning("cannot write geometry cache in %s: %s", directory, exc)
