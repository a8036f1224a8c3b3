"""Where numba keeps the compiled kernels: one directory per version of their sources.

numba checks a cached kernel against its own file's time stamp only, so a kernel that
calls kernels of other modules (their machine code is linked into its cache entry:
``control.law.control_step`` holds the task code, the normal-field projection and the
BVH search of ``geometry``) would load stale code after a change there: seen while
developing, the step kept running a replaced projection. The directory is keyed by a
digest of every kernel source in ``geometry`` and ``control``, so a new version
compiles afresh. It lives under the preprocessing cache (``geometry.cache.default_dir``;
``/var/cache/meshimp`` for the systemd service), which also gives the deployed service a
place it may write: its install tree and its home (/opt/meshimp) are read-only to it,
and with nowhere to cache, numba refuses a ``cache=True`` kernel, so the import fails.
``bridge``'s kernels call nothing outside their module; numba's own check suffices for
them, and they are cached in the same directory.

Importing this module configures numba; every package with kernels imports it before
defining any.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from pathlib import Path

import numba

from meshimp.geometry.cache import default_dir, open_trusted
from meshimp.geometry.errors import shown

log = logging.getLogger("meshimp.geometry")

_ROOT = Path(__file__).resolve().parent.parent
_PACKAGES = ("geometry", "control")  # kernels that call kernels of other modules


def source_digest(root: Path = _ROOT) -> str:
    """Digest of the sources in ``root``'s geometry/ and control/ that define kernels."""
    h = hashlib.sha256()
    for package in _PACKAGES:
        for path in sorted((root / package).glob("*.py")):
            text = path.read_bytes()
            if b"numba.njit" in text:
                h.update(f"{package}/{path.name}\0".encode())
                h.update(text)
    return h.hexdigest()[:16]


def configure() -> Path | None:
    """Point numba's cache at this version's directory; None (numba's default places,
    with a warning) if it cannot be written or is not trusted: a kernel there is
    machine code this process runs, and numba opens its entries by path at each load,
    long after this check, so the directory is held to the geometry cache's rule
    (``geometry.cache.open_trusted``: ours or root's, writable by no one else, and no
    directory above it, up to /, one another user can change)."""
    directory = default_dir() / "numba" / source_digest()
    fd = open_trusted(directory, make=True, what="kernel cache")
    if fd is None:
        return None
    os.close(fd)
    try:
        tempfile.TemporaryFile(dir=directory).close()
    except OSError as exc:
        log.warning(
            "kernel cache %s is not writable (%s); numba's default places", shown(directory), exc
        )
        return None
    numba.config.CACHE_DIR = str(directory)  # type: ignore[attr-defined]
    return directory


CACHE_DIR = configure()
