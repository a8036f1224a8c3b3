"""Reading surfaces from files (STL, OBJ, PLY via trimesh) and unit conversion; and
``create``, the one way every output file is opened (this room is the one every other
imports)."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import IO, Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from meshimp.geometry.errors import MeshFileError, NonFiniteVertexError, UnitsError, preview, shown

FORMATS = (".stl", ".obj", ".ply")
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}

# A patient surface spans centimetres to about a metre; anything outside this band is
# almost surely a units mistake (a torso in mm read as m spans hundreds of "metres").
EXTENT_RANGE_M = (5e-3, 5.0)


MAX_SYMLINKS = 40  # the kernel's limit on a path's symlinks (ELOOP past it)


def foreign_symlink(path: Path) -> str | None:
    """Why following ``path`` is refused, or None: the kernel's protected_symlinks rule
    (fs.protected_symlinks = 1; not every machine sets it), checked at each component
    and each link's target in turn as the kernel walks them. A symlink in a sticky
    world-writable directory (/tmp) owned by neither the caller nor that directory's
    owner is another user's: root writing through it writes where that user chose.
    Checked by a command before it starts (meshimp.cli.args) and by ``create`` at each
    open."""
    here = Path("/") if path.is_absolute() else Path.cwd()
    todo = list(reversed(path.parts[1:] if path.is_absolute() else path.parts))
    links = 0
    while todo and links <= MAX_SYMLINKS:
        name = todo.pop()
        if name == "..":
            here = here.parent
            continue
        try:
            st = os.lstat(here / name)
        except OSError:  # missing (made later) or no directory: nothing is followed
            return None
        if not stat.S_ISLNK(st.st_mode):
            here /= name
            continue
        theirs = strangers(st, os.stat(here), here)  # (``here`` has no symlink left)
        if theirs is not None:
            return f"follows the symlink {shown(here / name)}, {theirs}: not followed"
        links += 1
        target = Path(os.readlink(here / name))
        if target.is_absolute():
            here = Path("/")
        todo.extend(reversed(target.parts[1:] if target.is_absolute() else target.parts))
    return None


def strangers(entry: os.stat_result, directory: os.stat_result, where: Path) -> str | None:
    """Why ``entry``, in ``directory`` (named ``where``), is another user's, or None: in
    a sticky world-writable directory (/tmp), owned by neither the caller nor that
    directory's owner. The kernel's protected_symlinks rule does not follow such a
    symlink, its protected_regular rule does not open such a file to write (its owner
    would read and alter root's output; a hard link there is to a file of theirs)."""
    both = stat.S_ISVTX | stat.S_IWOTH
    if directory.st_mode & both != both or entry.st_uid in (os.geteuid(), directory.st_uid):
        return None
    return (
        f"owned by uid {entry.st_uid}, in the sticky world-writable {shown(where)} (another user's)"
    )


# the flags of each writing mode of open(), "+" adds reading; "w" truncates once the
# file opened was checked
_MODES = {"w": 0, "x": os.O_EXCL, "a": os.O_APPEND}


def create(path: str | Path, mode: str = "w", perm: int = 0o666) -> IO[Any]:
    """``path`` opened for writing as ``open(path, mode)`` would ("w", "x" or "a", with
    "b" and "+"), made if missing, but never through a symlink at its name, never a
    FIFO or device, nor another user's file in a sticky directory (``strangers``), and
    in a directory the protected_symlinks rule lets it reach (``open_directory``). The
    command checked the path before it started (meshimp.cli.args), yet a local user can
    plant a symlink (in /tmp, to /etc/...) between that check and this open: it fails
    here, nothing written. ``perm``: a new file's mode bits (less the umask).

    Raises:
        OSError: the open failed; a symlink, a file not regular or another user's
            there says so.
    """
    flags = os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | _MODES[mode.strip("bt+")]
    flags |= os.O_RDWR if "+" in mode else os.O_WRONLY
    name = Path(path).name
    where = open_directory(Path(path).parent)
    try:
        try:  # (non-blocking: a FIFO without a reader would hold the open for ever)
            fd = os.open(name, flags | os.O_NONBLOCK, perm, dir_fd=where)
        except OSError:  # (a symlink: ELOOP, EEXIST or EACCES by the kernel; FIFO: ENXIO)
            try:
                there = os.lstat(name, dir_fd=where)
            except OSError:
                there = None
            if there is not None:
                _refuse(path, there, os.fstat(where))
            raise
        try:
            _refuse(path, os.fstat(fd), os.fstat(where))
            if mode.startswith("w"):
                os.ftruncate(fd, 0)
            os.set_blocking(fd, True)
            return open(fd, mode)
        except BaseException:
            os.close(fd)
            raise
    finally:
        os.close(where)


def open_directory(path: Path) -> int:
    """A descriptor of directory ``path``, checked after it was opened: the
    protected_symlinks rule (``foreign_symlink``) holds for its path, which then led to
    the directory opened (a directory of the path swapped for another user's symlink
    before or after the open is refused, not written into).

    Raises:
        OSError: it cannot be opened, or the rule refuses it.
    """
    fd = os.open(path, os.O_PATH | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        why = foreign_symlink(path)
        if why is None and not os.path.samestat(os.fstat(fd), os.stat(path)):
            why = "changed while it was opened"
        if why is not None:
            raise OSError(errno.EACCES, why, str(path))
    except BaseException:
        os.close(fd)
        raise
    return fd


def _refuse(path: str | Path, entry: os.stat_result, directory: os.stat_result) -> None:
    """What ``create`` never writes to, as an error."""
    if stat.S_ISLNK(entry.st_mode):
        raise OSError(errno.ELOOP, "a symlink; not written through", str(path))
    if not (stat.S_ISREG(entry.st_mode) or stat.S_ISDIR(entry.st_mode)):  # (EISDIR says so)
        raise OSError(errno.EINVAL, "not a regular file (a FIFO, socket or device)", str(path))
    theirs = strangers(entry, directory, Path(path).parent)
    if theirs is not None:
        raise OSError(errno.EACCES, f"{theirs}: not written", str(path))


def checked_path(path: str | Path) -> Path:
    """The path, if it names an existing file of a supported format.

    Raises:
        MeshFileError: unsupported suffix, or no such file.
    """
    p = Path(path)
    if p.suffix.lower() not in FORMATS:
        raise MeshFileError(
            f"{shown(p)}: unsupported mesh format {p.suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(FORMATS)}"
        )
    if not p.is_file():
        raise MeshFileError(f"{shown(p)}: mesh file not found")
    return p


def read_bytes(path: Path) -> bytes:
    """File content, for cache keys.

    Raises:
        MeshFileError: the file cannot be read.
    """
    try:
        return path.read_bytes()
    except OSError as exc:
        raise MeshFileError(f"{shown(path)}: cannot read: {exc.strerror}") from exc


def read_mesh(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Read vertices and faces, merging the per-face vertices of STL files.

    Args:
        path: an .stl, .obj or .ply file.

    Returns:
        V (N, 3) float64 in the file's units and F (M, 3) int64.

    Raises:
        MeshFileError: missing, unreadable, unsupported, or not a triangle mesh.
        NonFiniteVertexError: NaN/Inf coordinates.
    """
    p = checked_path(path)
    name = shown(p)
    try:
        mesh = trimesh.load(p, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise MeshFileError(f"{name}: cannot read as {p.suffix[1:].upper()}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshFileError(f"{name}: holds no triangle mesh (got {type(mesh).__name__})")
    if mesh.faces.size and mesh.faces.shape[1] != 3:
        raise MeshFileError(f"{name}: faces have {mesh.faces.shape[1]} corners, need triangles")
    bad = np.flatnonzero(~np.isfinite(mesh.vertices).all(axis=1))
    if bad.size:
        raise NonFiniteVertexError(f"{name}: vertices with NaN/Inf coordinates: {preview(bad)}")
    if p.suffix.lower() == ".stl":
        # STL stores each triangle's corners separately: weld them (normals are per face)
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    return V, F


def to_metres(V: NDArray[np.float64], units: str, where: str) -> NDArray[np.float64]:
    """Scale V from ``units`` to metres and check the extent is plausible; ``where``
    names the mesh in messages (a path as ``errors.shown`` prints it).

    Raises:
        UnitsError: unknown units, or an extent outside ``EXTENT_RANGE_M``.
    """
    if units not in UNITS:
        raise UnitsError(f"{where}: unknown units {units!r}; allowed: {', '.join(UNITS)}")
    Vm = V * UNITS[units]
    extent = float(np.max(np.ptp(Vm, axis=0))) if len(Vm) else 0.0
    lo, hi = EXTENT_RANGE_M
    if extent > hi:
        raise UnitsError(
            f"{where}: extent {extent:.4g} m with units {units!r} is larger than {hi} m; "
            f"the mesh is probably in millimetres: declare units: mm"
        )
    if 0.0 < extent < lo:
        raise UnitsError(
            f"{where}: extent {extent:.4g} m with units {units!r} is smaller than {lo} m; "
            f"the mesh is probably in metres: declare units: m"
        )
    return Vm
