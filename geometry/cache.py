"""On-disk cache of preprocessing results, keyed by content, parameters and versions.

The key hashes the input arrays, the preprocessing parameters, the versions of every
library that computes a cached quantity, and the source of the modules that compute
them, so a changed mesh, option, library or algorithm never reuses a stale entry.
Entries are written atomically; an unreadable entry is ignored and recomputed.

The key is computable by anyone, so the cache is trusted as ssh's StrictModes trusts a
key file: only a directory owned by this user (or root) and writable by no one else,
below directories no other user can change (``io.exposed``: each one up to /, and each
symlink's on the way, owned by this user or root and writable by no one else unless
sticky, with this user's or root's entry there), is read or written, and in it only
regular files owned by this user (or root) and writable by no one else, opened
without following a symlink. Anything else (``MESHIMP_CACHE_DIR=/tmp``, a directory
another user made or can write, or one they can rename away from above, that user's
entry or symlink) would let a local user plant the geometry the controller uses: the
cache is bypassed, the model computed afresh, with one warning naming the directory at
fault (a cache is an optimization, not an input). A private directory beneath /tmp is
trusted; the cache makes its directories 0755 and its entries 0644 whatever the umask.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import stat
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from meshimp.geometry.errors import shown
from meshimp.geometry.io import exposed, open_directory, replacing, untrusted

log = logging.getLogger("meshimp.geometry")

_LIBRARIES = ("libigl", "numpy", "scipy", "trimesh", "numba")


def default_dir() -> Path:
    """``$MESHIMP_CACHE_DIR``, else ``$XDG_CACHE_HOME/meshimp``, else ``~/.cache/meshimp``
    (a relative XDG_CACHE_HOME is ignored, as the XDG Base Directory spec says: the
    cache would move with the working directory)."""
    env = os.environ.get("MESHIMP_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "meshimp"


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
    # every module of the package, not a list of the ones that make an entry: a hit
    # skips reading the file too, and a list kept by hand missed io.py (its weld and
    # face limit) once; modules are what an import can load ('.#io.py', an editor's
    # lock, is a symlink to nowhere)
    for source in sorted(Path(__file__).resolve().parent.glob("*.py")):
        if not source.stem.isidentifier():
            continue
        h.update(source.name.encode())
        h.update(source.read_bytes())
    return h.hexdigest()


_warned: set[Path] = set()  # directories refused, each said once a process


def open_trusted(directory: Path, make: bool, what: str = "geometry cache") -> int | None:
    """A descriptor of ``directory`` if a cache may use it (made if missing and
    ``make``), else None: absent, or refused with its warning (once), naming ``what``
    (the compiled kernels' cache, ``kernel_cache``, is held to the same rule)."""
    try:
        why = exposed(directory)  # (before mkdir, which follows symlinks)
    except OSError as exc:  # (a relative directory below a cwd since removed)
        why = exc.strerror
    if why is None:
        try:
            if make:
                _make(directory)
            fd = open_directory(directory)  # (``exposed`` again, with what was made)
        except FileNotFoundError:
            return None  # no cache yet
        except OSError as exc:
            why = exc.strerror
        else:
            why = untrusted(os.fstat(fd))
            if why is None:
                return fd
            os.close(fd)
    if directory not in _warned:
        _warned.add(directory)
        log.warning("%s %s not used (computed afresh): %s", what, shown(directory), why)
    return None


def _make(directory: Path) -> None:
    """``directory`` and its missing parents made, each 0755 less the umask (``mkdir
    -p`` makes the parents by the umask alone: 0775 under umask 002, for the group to
    write)."""
    for level in (*reversed(directory.parents), directory):
        try:
            level.mkdir(mode=0o755)
        except FileExistsError:
            pass


def load(directory: Path, digest: str) -> dict[str, NDArray[np.generic]] | None:
    """The cached arrays for ``digest``, or None if absent, unreadable or untrusted."""
    fd = open_trusted(directory, make=False)
    if fd is None:
        return None
    path = directory / f"{digest}.npz"
    try:
        try:
            flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
            entry = os.open(path.name, flags, dir_fd=fd)
        except FileNotFoundError:
            return None
        except OSError as exc:
            why = "a symlink; not followed" if exc.errno == errno.ELOOP else exc.strerror
            log.warning("ignoring cache entry %s: %s", shown(path), why)
            return None
        with open(entry, "rb") as fh:
            st = os.fstat(fh.fileno())
            why = "not a regular file" if not stat.S_ISREG(st.st_mode) else untrusted(st)
            if why is not None:
                log.warning("ignoring cache entry %s: %s", shown(path), why)
                return None
            try:
                with np.load(fh, allow_pickle=False) as z:
                    return {k: z[k] for k in z.files}
            except (OSError, ValueError, KeyError) as exc:
                log.warning("ignoring unreadable cache entry %s: %s", shown(path), exc)
                return None
    finally:
        os.close(fd)


def store(directory: Path, digest: str, arrays: dict[str, NDArray[np.generic]]) -> None:
    """Write an entry atomically; failure to write is logged, never raised."""
    fd = open_trusted(directory, make=True)
    if fd is None:
        return
    os.close(fd)
    try:
        with replacing(directory / f"{digest}.npz", "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
    except OSError as exc:
        log.warning("cannot write geometry cache in %s: %s", shown(directory), exc)
