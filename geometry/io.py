"""Reading surfaces from files (STL, OBJ, PLY via trimesh) and unit conversion; and
``create``, the one way every output file is opened, ``replacing``, the one way a file
is replaced whole, and ``exposed``, the rule both and the caches hold a path to (this
room is the one every other imports)."""

from __future__ import annotations

import codecs
import errno
import grp
import os
import pwd
import re
import secrets
import stat
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from io import BytesIO
from pathlib import Path
from typing import IO, Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from meshimp.geometry.errors import MeshFileError, NonFiniteVertexError, UnitsError, preview, shown
from meshimp.geometry.validate import as_arrays

FORMATS = (".stl", ".obj", ".ply")
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}

# the most faces of a surface the controller reads (SurfaceModel.from_file), and of
# what ``mesh prepare`` makes (an edge of a micrometre would ask it for 10^10): the
# query is timed up to a million (meshimp bench geometry; its generated meshes, 1,001,591
# faces the largest, are given as arrays, which are not limited), and a few million
# take minutes and gigabytes to preprocess
MAX_FACES = 1_000_000
# the most bytes a face takes in a mesh file: an ASCII STL's facet with its normal and
# coordinates at 17 digits is about 310 with CRLF (trimesh's 304; binary STL 50, OBJ and
# PLY under 120); the read of a mesh of at most n faces stops at n times this (a sparse
# file of 20 GB, made at once, was read whole into memory before any check)
MAX_BYTES_PER_FACE = 512
# the most faces of a raw scan that ``mesh prepare`` and ``register`` read (one rule, so
# a pose registered on the raw scan holds for the prepared one): more than the
# controller's MAX_FACES, which prepare makes of it; a torso's 0.3 m^2 scanned at 0.3 mm
# edges is 7.7 million faces. Its file is refused unread above MAX_BYTES_PER_FACE times
# this (5.12 GB), a parse of 10^7 faces takes some 10 GB already
MAX_SCAN_FACES = 10_000_000

# A patient surface spans centimetres to about a metre; anything outside this band is
# almost surely a units mistake (a torso in mm read as m spans hundreds of "metres").
EXTENT_RANGE_M = (5e-3, 5.0)


MAX_SYMLINKS = 40  # the kernel's limit on a path's symlinks (ELOOP past it)


def _lookups(path: Path) -> Iterator[tuple[Path, os.stat_result, str, os.stat_result | None]]:
    """Each name the kernel looks up as it resolves ``path``, in turn: the directory
    (its path holds no symlink), its stat, the name and the name's lstat (None: missing,
    the last one then); a symlink's target is walked in its place."""
    here = Path("/")
    todo = list(reversed((Path.cwd() / path).parts[1:]))
    links = 0
    while todo and links <= MAX_SYMLINKS:
        name = todo.pop()
        if name == "..":
            here = here.parent
            continue
        try:
            directory = os.stat(here)
        except OSError:  # (no directory: nothing below is looked up)
            return
        try:
            entry: os.stat_result | None = os.lstat(here / name)
        except OSError:
            entry = None
        yield here, directory, name, entry
        if entry is None:
            return
        if not stat.S_ISLNK(entry.st_mode):
            here /= name
            continue
        links += 1
        try:
            target = Path(os.readlink(here / name))
        except OSError:  # (replaced since the lstat: its name was checked)
            return
        if target.is_absolute():
            here = Path("/")
        todo.extend(reversed(target.parts[1:] if target.is_absolute() else target.parts))


def foreign_symlink(path: Path) -> str | None:
    """Why following ``path`` is refused, or None: the kernel's protected_symlinks rule
    (fs.protected_symlinks = 1; not every machine sets it), checked at each component
    and each link's target in turn as the kernel walks them. A symlink in a sticky
    world-writable directory (/tmp) owned by neither the caller nor that directory's
    owner is another user's: root writing through it writes where that user chose.
    Checked by a command before it starts (meshimp.cli.args); ``exposed``, which
    ``create`` checks at each open, refuses such a symlink too."""
    for here, directory, name, entry in _lookups(path):
        if entry is not None and stat.S_ISLNK(entry.st_mode):
            theirs = strangers(entry, directory, here)
            if theirs is not None:
                return f"follows the symlink {shown(here / name)}, {theirs}: not followed"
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


def exposed(path: Path) -> str | None:
    """Why a user other than this one and root could change what ``path`` leads to, or
    None: ssh's StrictModes (``untrusted``) at every directory the kernel looks a name
    up in as it resolves ``path`` (a symlink's target too, from /), and at ``path``
    itself if a directory. Another user who owns or can write one of them can rename
    its entry away and put theirs (or their symlink) in its place between a check and
    the use, which the kernel protects nowhere: a cache root swapped for theirs, a
    hard link to root's file planted at an output's name. In a sticky one (/tmp) only
    an entry's owner (or the directory's, this user or root) renames the entry, so
    others may write it, but the entry the path takes there must be this user's or
    root's (``planted``)."""
    for here, directory, name, entry in _lookups(path):
        why = untrusted(directory, sticky=True)
        if why is not None:
            return f"{shown(here)} is {why}"
        theirs = None if entry is None else planted(entry, directory, here / name)
        if entry is not None and theirs is not None:
            kind = "the symlink" if stat.S_ISLNK(entry.st_mode) else "the entry"
            return f"{kind} {shown(here / name)} is {theirs}"
    try:
        st = os.stat(path)
    except OSError:
        return None
    why = untrusted(st, sticky=True) if stat.S_ISDIR(st.st_mode) else None
    return None if why is None else f"{shown(path)} is {why}"


def untrusted(st: os.stat_result, sticky: bool = False) -> str | None:
    """Why a file or directory is not safe from other users (ssh's StrictModes), or
    None: owned by neither this user nor root, or writable by others (``writers``).
    With ``sticky``, a sticky directory others may write passes (what is in it is
    checked entry by entry: ``planted``)."""
    if st.st_uid not in (os.geteuid(), 0):
        return f"owned by uid {st.st_uid}, not by this user (uid {os.geteuid()}) or root"
    who = writers(st)
    if who is None or (sticky and st.st_mode & stat.S_ISVTX):
        return None
    bits = stat.S_IMODE(st.st_mode)
    return f"writable by others than its owner: {who} (mode {bits:04o}{', not sticky' * sticky})"


def planted(entry: os.stat_result, directory: os.stat_result, where: Path) -> str | None:
    """Why ``entry`` (named ``where``) in a directory others can write is theirs, or
    None: owned by neither this user nor root (a sticky directory: ``untrusted``)."""
    who = writers(directory)
    if who is None or entry.st_uid in (os.geteuid(), 0):
        return None
    return f"owned by uid {entry.st_uid}, in {shown(where.parent)}, which {who} can write"


def writers(st: os.stat_result) -> str | None:
    """Who besides its owner (and root) can write ``st``'s file or directory, or None:
    every user, or a group with a member other than this user and root. A user private
    group (this user its only member) is no one else, as Debian's ssh accepts
    (user-group-modes); a group without members is not (setgid programs hold such
    groups)."""
    if st.st_mode & stat.S_IWOTH:
        return "every user"
    if st.st_mode & stat.S_IWGRP and not _private_group(st.st_gid):
        return f"group {st.st_gid}'s members"
    return None


def _private_group(gid: int) -> bool:
    """Whether group ``gid`` has members (listed in /etc/group, or whose primary group it
    is), and none but this user and root."""
    try:
        names = grp.getgrgid(gid).gr_mem
        members = {pwd.getpwnam(name).pw_uid for name in names}
    except KeyError:  # (an unknown group or member: anyone may be given it)
        return False
    members |= {p.pw_uid for p in pwd.getpwall() if p.pw_gid == gid}
    return bool(members) and members <= {os.geteuid(), 0}


# the flags of each writing mode of open(), "+" adds reading; "w" truncates once the
# file opened was checked
_MODES = {"w": 0, "x": os.O_EXCL, "a": os.O_APPEND}


def create(path: str | Path, mode: str = "w", perm: int = 0o666) -> IO[Any]:
    """``path`` opened for writing as ``open(path, mode)`` would ("w", "x" or "a", with
    "b" and "+"), made if missing, but never through a symlink at its name, never a
    FIFO or device, nor another user's file or a hard link in a directory others can
    write (``planted``), and in a directory no other user can change
    (``open_directory``).
    The command checked the path before it started (meshimp.cli.args), yet a local
    user can plant a symlink (in /tmp, to /etc/...) between that check and this open:
    it fails here, nothing written. ``perm``: a new file's mode bits (less the umask).

    Raises:
        OSError: the open failed; a symlink, a file not regular, another user's file
            or a directory another user can change there says so.
    """
    where = open_directory(Path(path).parent)
    try:
        return _open_at(where, path, mode, perm)
    finally:
        os.close(where)


@contextmanager
def replacing(
    path: Path, mode: str = "w", perm: int = 0o644, keep: bool = False
) -> Iterator[IO[Any]]:
    """A new file to write in the block, which then replaces ``path`` at once (a rename
    in the directory ``create`` checks: a reader sees the old file or the new one,
    whole, also after a crash), or is removed if the block raises. ``mode``: "w" or
    "wb"; ``perm`` as ``create``'s. With ``keep``, ``path`` must be a regular file (not
    a symlink: it would be replaced by a file, its target left as it was), and the new
    one gets its mode, owner and group; where this user may not give them (its group
    one this user is not in), nothing is replaced.

    Raises:
        OSError: the directory or ``path`` refused (as by ``create``), or the
            write failed.
    """
    where = open_directory(path.parent)
    try:
        old = os.lstat(path.name, dir_fd=where) if keep else None
        if old is not None:
            _refuse(path, old, os.fstat(where))
        tmp = f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
        fh = _open_at(where, path.parent / tmp, mode.replace("w", "x"), perm)
        try:
            with fh:
                if old is not None:
                    os.fchown(fh.fileno(), old.st_uid, old.st_gid)
                    # (after the chown, which clears a setuid bit)
                    os.fchmod(fh.fileno(), stat.S_IMODE(old.st_mode))
                yield fh
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path.name, src_dir_fd=where, dst_dir_fd=where)
        except BaseException:
            with suppress(OSError):
                os.unlink(tmp, dir_fd=where)
            raise
    finally:
        os.close(where)


def _open_at(where: int, path: str | Path, mode: str, perm: int) -> IO[Any]:
    """``create``'s open of ``path``'s name in directory ``where``."""
    flags = os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | _MODES[mode.strip("bt+")]
    flags |= os.O_RDWR if "+" in mode else os.O_WRONLY
    name = Path(path).name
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


def open_directory(path: Path) -> int:
    """A descriptor of directory ``path``, checked after it was opened: no user but
    this one and root can change what its path leads to (``exposed``), which then led
    to the directory opened (a directory of the path swapped for another user's
    symlink before or after the open is refused, not written into).

    Raises:
        OSError: it cannot be opened, or the rule refuses it.
    """
    fd = os.open(path, os.O_PATH | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        why = exposed(path)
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
    theirs = planted(entry, directory, Path(path))
    if theirs is not None:
        raise OSError(errno.EACCES, f"{theirs} (another user's): not written", str(path))
    who = writers(directory)
    if stat.S_ISREG(entry.st_mode) and entry.st_nlink > 1 and who is not None:
        # (fs.protected_hardlinks = 0 lets a user link any file there, root's own too)
        raise OSError(
            errno.EACCES,
            f"a hard link ({entry.st_nlink} names), in {shown(Path(path).parent)}, which {who} "
            "can write: not written (it may be another file's)",
            str(path),
        )


def checked_path(path: str | Path) -> Path:
    """The path, if it names an existing regular file of a supported format.

    Raises:
        MeshFileError: unsupported suffix, no such file, or not a regular file.
    """
    p = Path(path)
    if p.suffix.lower() not in FORMATS:
        raise MeshFileError(
            f"{shown(p)}: unsupported mesh format {p.suffix or '(no suffix)'!r}; "
            f"supported: {', '.join(FORMATS)}"
        )
    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        raise MeshFileError(f"{shown(p)}: mesh file not found") from None
    except OSError as exc:  # (a symlink loop, a name too long, a directory not searchable)
        raise MeshFileError(f"{shown(p)}: cannot read: {exc.strerror}") from exc
    if not stat.S_ISREG(mode):
        raise MeshFileError(
            f"{shown(p)}: {_KINDS.get(stat.S_IFMT(mode), 'a device')}, not a regular file"
        )
    return p


READ_PIECE = 1 << 24  # bytes: what a read past the file's size takes at once
_KINDS = {stat.S_IFDIR: "a directory", stat.S_IFIFO: "a FIFO", stat.S_IFSOCK: "a socket"}


def read_bytes(path: Path, max_bytes: int = MAX_FACES * MAX_BYTES_PER_FACE) -> bytes:
    """File content, for cache keys and the parse; a regular file's only, checked on the
    file opened (``checked_path`` looked at the name earlier: replaced since by a FIFO,
    a plain read would wait for a writer for ever); at most ``max_bytes``, by its size
    and by the read (a file growing meanwhile, a /proc file whose
    size says 0); by default what a mesh of MAX_FACES takes.

    Raises:
        MeshFileError: the file cannot be read, is not a regular file, or is longer
            than ``max_bytes``.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        with open(fd, "rb") as fh:
            st = os.fstat(fh.fileno())
            if not stat.S_ISREG(st.st_mode):
                kind = _KINDS.get(stat.S_IFMT(st.st_mode), "a device")
                raise MeshFileError(f"{shown(path)}: {kind}, not a regular file")
            # (a read of n bytes takes n of memory at once: the size first, more only if
            # there is more, a file growing meanwhile or a /proc file whose size says 0,
            # and that in pieces)
            data = b"" if st.st_size > max_bytes else fh.read(st.st_size + 1)
            if len(data) > st.st_size:
                parts = [data]
                n = len(data)
                while n <= max_bytes and (part := fh.read(min(READ_PIECE, max_bytes + 1 - n))):
                    parts.append(part)
                    n += len(part)
                data = b"".join(parts)
            if st.st_size > max_bytes or len(data) > max_bytes:
                faces = max_bytes // MAX_BYTES_PER_FACE
                size = max(st.st_size, len(data))
                raise MeshFileError(
                    f"{shown(path)}: {size / 1e6:.0f} MB, more than a mesh of {faces} faces "
                    f"takes ({MAX_BYTES_PER_FACE} bytes a face: {max_bytes / 1e6:.0f} MB)"
                )
            return data
    except OSError as exc:
        raise MeshFileError(f"{shown(path)}: cannot read: {exc.strerror}") from exc


def read_mesh(
    path: str | Path, max_faces: int = MAX_SCAN_FACES
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """``parse_mesh`` of the file's bytes, at most ``max_faces`` faces and their bytes
    (by default a raw scan's: ``mesh prepare``'s and ``register``'s read). Raises: as
    ``parse_mesh``, and MeshFileError: the file cannot be read or is larger."""
    p = checked_path(path)
    return parse_mesh(read_bytes(p, max_faces * MAX_BYTES_PER_FACE), p, max_faces)


def parse_mesh(
    data: bytes, path: Path, max_faces: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertices and faces of a mesh file's bytes, ``data`` as read from ``path`` (its
    suffix the format, its name in messages; a caller that keys a cache by the bytes
    parses those, not a second read, which another user could make of another mesh),
    welded: vertices at one position are one (``_weld``,
    ignoring texture coordinates and normals). trimesh
    reads the file; what it would misread or report without saying where is checked
    here first: a binary STL's size against its triangle count, text that is not
    UTF-8 (trimesh would guess an encoding), an OBJ's lines (``_obj_defect``), an ASCII
    PLY's rows against its header (``_check_ascii_ply``).

    Args:
        data: the file's content.
        path: an .stl, .obj or .ply file.
        max_faces: refuse more faces (triangles) than this: a binary STL's by its
            header, before its triangles are read; any other once trimesh parsed it,
            before the weld. None: any number.

    Returns:
        V (N, 3) float64 in the file's units and F (M, 3) int64.

    Raises:
        MeshFileError: unsupported, not a triangle mesh, or more than ``max_faces``
            faces.
        NonFiniteVertexError: NaN/Inf coordinates.
    """
    p = path
    name = shown(p)
    kind = p.suffix.lower()[1:]
    if not data:  # (trimesh's words for it differ by format: 'Not a ply file!')
        raise MeshFileError(f"{name}: empty file (0 bytes)")
    text = ""
    stl_text = ""
    if kind == "stl":
        count = _check_stl(data, name)
        _fits(count, max_faces, p)
        if count is None:  # (an ASCII one: trimesh counts its vertices in threes, not facets)
            stl_text = data.decode()
            defect = _stl_defect(stl_text) if _stl_suspect(data) else None
            if defect is not None:
                raise MeshFileError(f"{name}:{defect}")
            # (the solids' names dropped: trimesh splits a solid at each "vertex", its
            # name's too, and a "solid VERTEX scan" was refused as unmatched data)
            data = _SOLID_NAME.sub(r"\1", stl_text).encode()
    elif kind == "obj":
        data = _plain_obj(data.removeprefix(codecs.BOM_UTF8))  # (Windows exporters write a BOM)
        text = _text(data, name)
    elif kind == "ply":
        _check_ply_format(data, name)
        _check_ascii_ply(data, name)
    if text and _suspect(data):
        text = _absolute(text)
        data = text.encode()
    defect = _obj_defect(text) if text and _suspect(data) else None
    if defect is not None:
        raise MeshFileError(f"{name}:{defect}")
    try:
        # (a PLY is one mesh as read: forced, trimesh copies it, and the copy of a face
        # colour per polygon on its triangles failed, 'shapes (441, 800) and (400, 4)')
        force = None if kind == "ply" else "mesh"
        mesh = trimesh.load(BytesIO(data), file_type=kind, process=False, force=force)
    except Exception as exc:  # trimesh raises many types for bad files
        # (where trimesh failed, if a line says)
        defect = _obj_defect(text) or (_stl_defect(stl_text) if stl_text else None)
        if defect is None and kind == "ply":
            defect = _binary_ply_defect(data) or _ascii_ply_defect(data)
        why = f":{defect}" if defect else f": cannot read as {kind.upper()}: {exc}"
        raise MeshFileError(name + why) from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshFileError(f"{name}: holds no triangle mesh (got {type(mesh).__name__})")
    if stl_text and not len(mesh.faces) and (defect := _stl_defect(stl_text)):
        raise MeshFileError(f"{name}:{defect}")  # (trimesh read no vertex: a facet says why)
    if kind == "ply":
        _check_ply_faces(mesh.metadata.get("_ply_raw"), data, name)
    elif text:
        _check_obj_polygons(data, text, name)
    if mesh.faces.size and mesh.faces.shape[1] != 3:
        raise MeshFileError(f"{name}: faces have {mesh.faces.shape[1]} corners, need triangles")
    _fits(len(mesh.faces), max_faces, p)
    bad = np.flatnonzero(~np.isfinite(mesh.vertices).all(axis=1))
    if bad.size:
        raise NonFiniteVertexError(f"{name}: vertices with NaN/Inf coordinates: {preview(bad)}")
    V, F = as_arrays(mesh.vertices, mesh.faces, name)  # (the ids, before the weld)
    return _weld(V, F)


def _weld(
    V: NDArray[np.float64], F: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The corners that share a position as one vertex: an STL stores each triangle's
    apart, so does an OBJ or PLY "triangle soup" (scanners, exporters), and an OBJ's UV
    seam splits a vertex by its texture coordinates (trimesh's parse keeps them apart;
    the geometry ignores UVs and normals). Exactly one position, -0.0 as 0.0: trimesh's
    merge rounds to 1e-8 of the file's unit in int64, which welds distinct vertices
    (beyond 9.2e10 every coordinate is one value); near ones are ``mesh prepare``'s.
    Vertices no face uses stay, apart, for the validation's note; the first of each
    position keeps its place."""
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    ids = np.flatnonzero(used)
    bits = (V[ids] + 0.0).view(np.uint64)  # (positions by their bits: NaN is refused)
    # stable, so a position's first vertex sorts first; np.unique(axis=0) is the same
    # several times slower, on a scan's millions of corners
    order = np.lexsort(bits.T)
    rows = bits[order]
    starts = np.ones(len(ids), dtype=bool)
    starts[1:] = (rows[1:] != rows[:-1]).any(axis=1)
    to = np.arange(len(V))
    to[ids[order]] = ids[order[starts]][np.cumsum(starts) - 1]
    kept = to == np.arange(len(V))
    return V[kept], (np.cumsum(kept) - 1)[to][F]


def _fits(faces: int | None, limit: int | None, path: Path) -> None:
    """Refuse ``faces`` (None: not known yet) above ``limit`` (None: any), naming the
    ``mesh prepare`` that makes the mesh coarser: its faces go as 1 / edge^2, so
    edges sqrt(faces / limit) times longer make about ``limit``; above a raw scan's
    limit (prepare's own read), the scanner's software."""
    if faces is None or limit is None or faces <= limit:
        return
    name = shown(path)
    if limit >= MAX_SCAN_FACES:  # (mesh prepare's own read: nothing here makes it coarser)
        raise MeshFileError(
            f"{name}: {faces} faces, more than the {limit} of a raw scan mesh prepare and "
            "register read; decimate it in the scanner's software first"
        )
    longer = np.ceil(10 * np.sqrt(faces / limit)) / 10
    raise MeshFileError(
        f"{name}: {faces} faces, more than the {limit} the controller takes; make it coarser: "
        f"meshimp mesh prepare {name} --out OUT{path.suffix.lower()} --edge MM (MM at least "
        f"{longer:.1f} times its edges now)"
    )


def _check_stl(data: bytes, name: str) -> int | None:
    """Refuse an STL that is neither a whole binary one (an 80-byte header, a uint32
    triangle count N, then 50 bytes a triangle: 84 + 50 N bytes) nor text starting
    with "solid" (an ASCII one; a binary one's header may start so too).

    Returns:
        A binary STL's triangle count; None for an ASCII one.
    """
    count = int.from_bytes(data[80:84], "little") if len(data) >= 84 else None
    if count is not None and len(data) == 84 + 50 * count:
        return count
    binary = (
        f"{len(data)} bytes, shorter than a binary STL's 84-byte header"
        if count is None
        else f"binary STL declares {count} triangles, the file holds room for "
        f"{(len(data) - 84) // 50} ({len(data)} bytes, not 84 + 50 x {count})"
    )
    if data[:1000].lstrip()[:5].lower() == b"solid":
        _text(
            data, name, f", as an ASCII STL (it starts with 'solid') is; nor whole binary: {binary}"
        )
        if b"endsolid" not in data[-1000:].lower():  # (trimesh then reads no facet)
            last = data.rstrip().count(b"\n") + 1
            raise MeshFileError(f"{name}:{last}: ASCII STL ends without 'endsolid' (cut short?)")
        return None
    raise MeshFileError(f"{name}: {binary}")


def _check_ascii_ply(data: bytes, name: str) -> None:
    """Refuse an ASCII PLY cut short: trimesh reads one row a line of what there is and
    says nothing (209 of 392 faces; a row cut within a number as a wrong face), where
    it refuses a binary one of the wrong length. Its header's elements declare the rows;
    the last one ends its line (a cut within it leaves none), and none is blank (trimesh
    would take it for a row). Which header trimesh refuses
    (no 'end_header', a count that is not a number), it names."""
    head, sep, body = data.partition(b"end_header")
    words = [line.split() for line in head.decode("ascii", "replace").splitlines()]
    if not sep or ["format", "ascii"] not in (w[:2] for w in words):
        return
    try:
        rows = sum(int(w[2]) for w in words if w[:1] == ["element"] and len(w) == 3)
    except ValueError:
        return
    end = body.find(b"\n") + 1  # (the rows start on the line after end_header's)
    lines = body[end:].splitlines() if end else []
    last = len(words) + 1 + len(lines)  # (end_header's line, then the body's)
    if len(lines) < rows:
        raise MeshFileError(
            f"{name}:{last}: ASCII PLY ends after {len(lines)} of the {rows} rows its header "
            "declares (cut short?)"
        )
    if len(lines) == rows and rows and not body.endswith((b"\n", b"\r")):
        raise MeshFileError(
            f"{name}:{last}: ASCII PLY ends within its last row, no line end after it (cut "
            "short? a cut within a number cannot be told from a whole row: if the file is "
            "complete, end its last row with a line end)"
        )
    if b"" in lines[:rows]:  # (trimesh takes it for a row, and fails naming no line)
        blank = len(words) + 2 + lines.index(b"")
        raise MeshFileError(f"{name}:{blank}: ASCII PLY has a blank line among its rows")
    more = [k for k, line in enumerate(lines[rows:], rows) if line.strip()]
    if more:  # (trimesh reads the rows the header declares and drops the rest unsaid)
        counts = ", ".join(f"{w[2]} {w[1]}" for w in words if w[:1] == ["element"] and len(w) == 3)
        raise MeshFileError(
            f"{name}:{len(words) + 2 + more[0]}: ASCII PLY has {len(more)} rows past the {rows} "
            f"its header declares ({counts}): a count in the header is wrong"
        )


_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


def _check_ply_format(data: bytes, name: str) -> None:
    """Refuse a PLY whose 'format' is none of PLY's three (trimesh reads any word but
    'ascii' and 'binary_big_endian' as little-endian: a big-endian file misspelt is
    read as other numbers), or an element of a negative count, naming the line."""
    head = data.partition(b"end_header")[0].decode("ascii", "replace").splitlines()
    for k, line in enumerate(head, 1):
        w = line.split()
        if w[:1] == ["format"] and (len(w) < 2 or w[1] not in _PLY_FORMATS):
            raise MeshFileError(
                f"{name}:{k}: PLY format {' '.join(w[1:2])!r}; a PLY's is one of "
                f"{', '.join(_PLY_FORMATS)}"
            )
        if w[:1] == ["element"] and len(w) == 3 and w[2].startswith("-"):
            # (trimesh reads -5 rows as none, or the file's bytes a row too short)
            raise MeshFileError(f"{name}:{k}: PLY element {w[1]} has {w[2]} rows")


_PLY_TYPES = {
    **dict.fromkeys(("char", "int8"), "i1"),
    **dict.fromkeys(("uchar", "uint8"), "u1"),
    **dict.fromkeys(("short", "int16"), "i2"),
    **dict.fromkeys(("ushort", "uint16"), "u2"),
    **dict.fromkeys(("int", "int32"), "i4"),
    **dict.fromkeys(("uint", "uint32"), "u4"),
    **dict.fromkeys(("float", "float32"), "f4"),
    **dict.fromkeys(("double", "float64"), "f8"),
}
# rows a binary PLY's walk (on the way to a refusal's words) looks at, at most
_WALK_ROWS = 2_000_000


def _binary_ply_defect(data: bytes) -> str | None:
    """Where a binary PLY trimesh refused ("PLY is unexpected length!") differs from its
    header, as ": what" (no line: binary), or None: a list (a face's corners) of another
    length than the element's first (trimesh reads only those: a PLY of triangles and
    quads), rows cut short, or bytes past the last row. The rows walked in turn,
    at most _WALK_ROWS of them."""
    head, sep, body = data.partition(b"end_header")
    if not sep:
        return None
    body = body[body.find(b"\n") + 1 :]
    elements: list[tuple[str, int, list[list[str]]]] = []
    endian = ""
    for line in head.decode("ascii", "replace").splitlines():
        w = line.split()
        if w[:1] == ["format"] and len(w) > 1:
            endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(w[1], "")
        elif w[:1] == ["element"] and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[:1] == ["property"] and elements:
            elements[-1][2].append(w[1:])
    if not endian:
        return None
    try:
        sizes = [
            [
                (np.dtype(endian + _PLY_TYPES[q[1]]), np.dtype(_PLY_TYPES[q[2]]).itemsize)
                if q[0] == "list"
                else (None, np.dtype(_PLY_TYPES[q[0]]).itemsize)
                for q in props
            ]
            for _, _, props in elements
        ]
    except (KeyError, IndexError):
        return None  # (a type trimesh names itself)
    pos = walked = 0
    for (element, count, _), layout in zip(elements, sizes, strict=True):
        if all(length is None for length, _ in layout):
            size = sum(item for _, item in layout)
            if pos + count * size > len(body):
                return (
                    f" binary PLY ends within its {count} {element} rows, after "
                    f"{(len(body) - pos) // max(size, 1)} ({len(body)} bytes after its header: "
                    "cut short?)"
                )
            pos += count * size
            continue
        first = None
        for row in range(count):
            walked += 1
            if walked > _WALK_ROWS:
                return None
            for length, item in layout:
                if length is None:
                    pos += item
                    continue
                if pos + length.itemsize > len(body):
                    break
                n = int(np.frombuffer(body, length, 1, pos)[0])
                pos += length.itemsize + n * item
                if first is None:
                    first = n
                elif n != first:
                    return (
                        f" binary PLY {element} {row} has {n} corners, {element} 0 {first}: "
                        f"{element}s of different sizes, which this reader takes in an "
                        "ASCII PLY only (save it with triangles only), or a count in its "
                        "header wrong"
                    )
            if pos > len(body):
                return (
                    f" binary PLY ends within {element} {row} of {count}, "
                    f"{pos - len(body)} bytes short (cut short?)"
                )
    if pos < len(body):
        return (
            f" binary PLY has {len(body) - pos} bytes past the rows its header declares "
            f"({', '.join(f'{c} {e}' for e, c, _ in elements)}): a count in the header is wrong"
        )
    return None


def _ascii_ply_defect(data: bytes) -> str | None:
    """The first row of an ASCII PLY trimesh failed on ("setting an array element with a
    sequence", "could not be read to its end") as "K: what", or None: a value that is
    not a number, or a row of other than the values its header's properties take (a
    list: its count, then as many). Walked in Python: on the way to a refusal only."""
    head, sep, body = data.partition(b"end_header")
    if not sep:
        return None
    lines = head.decode("ascii", "replace").splitlines()
    if not any(line.split()[:2] == ["format", "ascii"] for line in lines):
        return None
    elements: list[tuple[str, int, list[list[str]]]] = []
    for line in lines:
        w = line.split()
        if w[:1] == ["element"] and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[:1] == ["property"] and elements:
            elements[-1][2].append(w[1:])
    rows = body.decode("utf-8", "replace").split("\n")[1:]  # (after end_header's line)
    k = 0
    for element, count, props in elements:
        for row in range(count):
            if k >= len(rows):
                return None  # (cut short: _check_ascii_ply's)
            at, words = len(lines) + 2 + k, rows[k].split()
            k += 1
            for word in words:
                try:
                    float(word)
                except ValueError:
                    return f"{at}: {element} {row}: {word[:40]!r} is not a number"
            want = 0
            for prop in props:
                if prop[:1] == ["list"] and want < len(words):
                    n = float(words[want])
                    if not (n.is_integer() and n >= 0):
                        return f"{at}: {element} {row}: list count {words[want]!r} is no count"
                    want += 1 + int(n)
                else:
                    want += 1
            if len(words) != want:
                return (
                    f"{at}: {element} {row} has {len(words)} values, its header's "
                    f"properties ({', '.join(p[-1] for p in props)}) {want}"
                )
    return None


def _check_ply_faces(raw: Any, data: bytes, name: str) -> None:
    """Refuse the faces of a PLY trimesh read (its elements as parsed, ``raw``) that it
    would make another surface of, naming the face (counted from 0; in an ASCII PLY, its
    line too): a vertex index that is not an integer (trimesh cuts 5.5 to 5), a face of
    fewer than 3 corners (dropped unsaid), and a polygon its fan folds
    (``_fan_folds``)."""
    if not isinstance(raw, dict) or "face" not in raw or not raw["face"].get("length"):
        return
    order = list(raw)
    fd = raw["face"].get("data")
    dtype = getattr(fd, "dtype", None)
    names = list(fd) if isinstance(fd, dict) else list(getattr(dtype, "names", None) or ())
    key = next((k for k in ("vertex_indices", "vertex_index") if k in names), None)
    if key is None and len(names) == 1:
        key = names[0]
    if key is None:
        return
    faces = fd[key] if isinstance(fd, dict) else fd[key]["f1"]
    ascii_ = b"format ascii" in data.partition(b"end_header")[0]
    first_row = (
        data.partition(b"end_header")[0].count(b"\n")
        + 2
        + sum(int(raw[e].get("length", 0)) for e in order[: order.index("face")])
    )

    def where(j: int) -> str:
        return f":{first_row + j}: face {j}" if ascii_ else f": face {j}"

    ragged = isinstance(faces, np.ndarray) and faces.dtype == object
    rows = list(faces) if ragged else None
    lengths = (
        np.array([len(f) for f in rows], dtype=np.int64)
        if rows is not None
        else np.full(len(faces), np.shape(faces)[1] if np.ndim(faces) == 2 else 0)
    )
    if rows is not None:
        frac = [j for j, f in enumerate(rows) if np.any(np.mod(np.asarray(f), 1) != 0)]
    elif np.ndim(faces) == 2:
        frac = np.flatnonzero(np.any(np.mod(faces, 1) != 0, axis=1)).tolist()
    else:
        frac = []
    if frac:
        j = frac[0]
        values = np.asarray(rows[j] if rows is not None else faces[j]).tolist()
        raise MeshFileError(
            f"{name}{where(j)}: vertex index not an integer: {values} ({len(frac)} such faces)"
        )
    short = np.flatnonzero(lengths < 3)
    if short.size:
        j = int(short[0])
        raise MeshFileError(
            f"{name}{where(j)} has {lengths[j]} corners; a face needs 3 ({short.size} such faces)"
        )
    if lengths.max(initial=0) <= 3:
        return
    vd = raw.get("vertex", {}).get("data")
    try:
        V = np.column_stack([np.asarray(vd[c], dtype=np.float64) for c in "xyz"])
    except (KeyError, TypeError, ValueError):
        return
    if rows is None:
        groups = [(np.arange(len(faces)), np.asarray(faces, np.int64))]
    else:
        groups = []
        for k in np.unique(lengths[lengths > 3]).tolist():
            at = np.flatnonzero(lengths == k)
            groups.append((at, np.array([rows[j] for j in at], np.int64)))
    folded = _first_fold(groups, V)
    if folded is not None:
        j, k = folded
        raise MeshFileError(f"{name}{where(j)}, of {k} corners: {_FOLD}")


# a fan triangle turned more than 120 degrees from its polygon's normal is folded back
# (in a flat concave polygon: 180); one near 90 is a sliver along collinear corners of a
# convex one, which the validation weighs as a sliver
FOLD_COS = -0.5
FOLD_AREA = 1e-3  # of the polygon's: a fan triangle below it is a sliver, not a fold
_FOLD = (
    "its triangles from its first corner (as the reader makes them) fold over: it is not "
    "convex, or not flat, and read so it would be another surface; split it into "
    "triangles in the software that wrote it"
)


def _first_fold(
    groups: list[tuple[NDArray[np.int64], NDArray[np.int64]]], V: NDArray[np.float64]
) -> tuple[int, int] | None:
    """The first (by tag) polygon of ``groups`` (tags (m,), vertex ids (m, k) of
    polygons of k corners) of more than 3 corners whose fan from its first corner,
    trimesh's triangulation, has a triangle facing against the polygon's own normal
    (Newell's, the sum of its edges' cross products), as (tag, corners); None if none.
    A convex polygon's fan lies inside it from any corner; a concave one's fan from some
    corners covers the outside, folded (its triangles sum to the polygon's area only
    with the outer ones counted negative): turned against the normal by more than
    FOLD_COS says. Polygons with ids outside V are left to the checks of the ids."""
    first: tuple[int, int] | None = None
    for tags, ids in groups:
        k = ids.shape[1]
        inside = (ids.min(axis=1) >= 0) & (ids.max(axis=1) < len(V))
        if k <= 3 or not inside.any():
            continue
        tags, ids = tags[inside], ids[inside]
        P = V[ids]  # (m, k, 3)
        Q = P - P[:, :1]  # (about the first corner: far from the origin, no cancellation)
        newell = np.cross(Q, np.roll(Q, -1, axis=1)).sum(axis=1)  # (m, 3)
        fan = np.cross(Q[:, 1:-1], Q[:, 2:])  # (m, k - 2, 3)
        cos = np.einsum("mij,mj->mi", fan, newell) / np.maximum(
            np.linalg.norm(fan, axis=2) * np.linalg.norm(newell, axis=1)[:, None], 1e-300
        )
        # (a sliver folds nothing: a corner rounding left 1e-7 m on the concave side
        # turns a zero-area fan triangle over, which validate names and prepare collapses)
        sliver = np.linalg.norm(fan, axis=2) < FOLD_AREA * np.linalg.norm(newell, axis=1)[:, None]
        bad = np.flatnonzero(((cos < FOLD_COS) & ~sliver).any(axis=1))
        if bad.size and (first is None or int(tags[bad].min()) < first[0]):
            first = (int(tags[bad].min()), k)
    return first


def _check_obj_polygons(data: bytes, text: str, name: str) -> None:
    """Refuse an OBJ face of more than 3 corners that trimesh's fan from its first
    corner folds (``_first_fold``), naming its line. Looked at only if a face line has
    more than three vertices (found in numpy over the bytes, as ``_suspect``)."""
    b = np.frombuffer(b"\n" + data + b"\n\n", np.uint8)
    nl = np.flatnonzero(b == ord("\n"))[:-2]  # (the newline before each line)
    face = (b[nl + 1] == ord("f")) & (b[nl + 2] == ord(" "))
    word = (b[:-1] == ord(" ")) & (b[1:] > ord(" "))
    words = np.add.reduceat(word, nl, dtype=np.int32)
    if not np.any(face & (words > 3)):
        return
    lines = text.split("\n")
    is_v = np.fromiter((line.startswith("v ") for line in lines), bool, len(lines))
    v_lines = [lines[i] for i in np.flatnonzero(is_v)]
    counts = np.fromiter((len(line.split()) for line in v_lines), np.int64, len(v_lines))
    if not len(v_lines) or np.any(counts != counts[0]) or counts[0] < 4:
        return  # (vertices of mixed forms: trimesh's parse and the checks of the ids say)
    V = _numbers(" ".join(line[2:] for line in v_lines), len(v_lines), int(counts[0]) - 1)
    if V is None:
        return
    V = V[:, :3]
    f_at = [i for i, line in enumerate(lines) if line.startswith("f ")]
    corners = np.fromiter((len(lines[i].split()) - 1 for i in f_at), np.int64, len(f_at))
    before = np.cumsum(is_v)  # (vertices up to each line: a negative index counts back)
    polygons: list[tuple[NDArray[np.int64], NDArray[np.int64]]] = []
    for k in np.unique(corners[corners > 3]).tolist():
        at = [f_at[j] for j in np.flatnonzero(corners == k)]
        # (the vertex of each corner: what precedes its first slash)
        ids = _numbers(re.sub(r"/\S*", "", " ".join(lines[i][2:] for i in at)), len(at), k)
        if ids is None or np.any(ids % 1):
            return
        given = ids.astype(np.int64)
        index = np.where(given > 0, given - 1, given + before[at][:, None]).astype(np.int64)
        polygons.append((np.array(at, dtype=np.int64) + 1, index))
    folded = _first_fold(polygons, V)
    if folded is not None:
        k, n = folded
        raise MeshFileError(f"{name}:{k}: a face of {n} corners: {_FOLD}")


def _numbers(text: str, rows: int, per_row: int) -> NDArray[np.float64] | None:
    """The whitespace-separated words of ``text``, ``rows`` times ``per_row`` of them,
    as (rows, per_row) numbers, or None if one is not a number (one C parse, not a
    Python float() a word)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # (numpy's on a word it cannot parse)
            values = np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        return None
    if values.size != rows * per_row:  # (the parse stops at a word not a number)
        return None
    return values.reshape(-1, per_row)


_SOLID_NAME = re.compile(r"(?im)^([ \t]*(?:end)?solid)\b[^\r\n]*")


def _stl_suspect(data: bytes) -> bool:
    """Whether an ASCII STL has a 'vertex' line of other than three values, or a loop of
    other than three vertices, which trimesh reads without a word (it takes the
    numbers after every 'vertex' in threes: a facet of 4 and one of 2 shift every
    triangle between them). In numpy over the bytes, ``_stl_defect`` then says where."""
    b = np.frombuffer(data, np.uint8)
    v, e = np.flatnonzero((b | 0x20) == ord("v")), np.flatnonzero((b | 0x20) == ord("e"))

    def at(hits: NDArray[np.int64], word: bytes) -> NDArray[np.int64]:
        """Where ``word`` (lower case) starts, in any case, of the places its first
        letter is (a look at each following byte of the few left)."""
        hits = hits[hits <= len(b) - len(word)]
        for i, c in enumerate(word[1:], 1):
            hits = hits[(b[hits + i] | 0x20) == c]
        return hits

    vertex, endloop = at(v, b"vertex"), at(e, b"endloop")
    ends = np.flatnonzero(b == ord("\n"))
    ends = np.append(ends, len(b))
    line_end = ends[np.searchsorted(ends, vertex + 6)]
    # where each word starts (after a blank), and how many from each vertex's numbers to
    # its line's end
    words = np.flatnonzero((b[1:] > ord(" ")) & (b[:-1] <= ord(" "))) + 1
    values = np.searchsorted(words, line_end) - np.searchsorted(words, vertex + 6)
    if np.any(values != 3):
        return True
    per_loop = np.diff(np.searchsorted(vertex, endloop), prepend=0)
    return bool(np.any(per_loop != 3) or (len(endloop) and np.any(vertex > endloop[-1])))


def _stl_defect(text: str) -> str | None:
    """The first line of an ASCII STL's text where trimesh misreads or fails without
    saying where, as "K: what", or None: a vertex of other than 3 numbers, a facet
    (named by its 'facet' line) of other than 3 vertices."""
    facet_line, vertices, facets = 0, 0, 0
    for k, line in enumerate(text.split("\n"), 1):
        words = line.split()
        key = words[0].lower() if words else ""
        if key == "facet":
            facet_line, vertices, facets = k, 0, facets + 1
        elif key == "vertex":
            vertices += 1
            if len(words) != 4:
                return f"{k}: a vertex needs 3 coordinates, got {len(words) - 1}: {line.strip()!r}"
            for word in words[1:]:
                try:
                    float(word)
                except ValueError:
                    return f"{k}: vertex coordinate {word!r} is not a number"
        elif key == "endloop" and vertices != 3:
            return f"{facet_line or k}: facet {facets} has {vertices} vertices, a triangle 3"
    return None


def _text(data: bytes, name: str, why: str = "") -> str:
    """``data`` decoded as UTF-8 (what trimesh tries before a guess it cannot make).

    Raises:
        MeshFileError: not UTF-8, naming the line and the byte.
    """
    try:
        return data.decode()
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise MeshFileError(
            f"{name}:{line}: not UTF-8 text (byte {exc.start} is {data[exc.start]:#04x}){why}"
        ) from None


def _plain_obj(data: bytes) -> bytes:
    """An OBJ's bytes as trimesh reads them right, each line where it was: a tab as a
    space (trimesh reads no 'v\\t' line), a comment after a line's values cut (a
    face's made trimesh fail), and lines ended by CR alone (classic Mac OS) by LF;
    all legal OBJ."""
    if b"\n" not in data:
        data = data.replace(b"\r", b"\n")
    data = data.replace(b"\t", b" ")
    return re.sub(rb" +#[^\r\n]*", b"", data) if b" #" in data else data


def _suspect(data: bytes) -> bool:
    """Whether an OBJ holds a line trimesh reads without a word, which ``_obj_defect``
    then names: a 'v' or 'f' line of fewer than three values (a short face is dropped,
    a short vertex clips every other), a face's vertex 0 (OBJ counts from 1), or a
    relative (negative) one before a vertex line (trimesh counts it back from the
    file's last vertex). Over the bytes at once, in numpy: cheaper than even the
    simplest Python look at each line (docs/benchmarks-log.md, 2026-12-17 s17)."""
    b = np.frombuffer(b"\n" + data + b"\n\n", np.uint8)
    nl = np.flatnonzero(b == ord("\n"))[:-2]  # (the newline before each line)
    blank = (b[nl + 2] == ord(" ")) | (b[nl + 2] == ord("\t"))
    face = blank & (b[nl + 1] == ord("f"))
    vert = blank & (b[nl + 1] == ord("v"))
    at, after = b[1:-1], b[2:]
    word = ((b[:-2] == ord(" ")) | (b[:-2] == ord("\t"))) & (at > ord(" "))  # (at i + 1)
    values = np.add.reduceat(word, nl, dtype=np.int32)
    if np.any((face | vert) & (values < 3)):
        return True
    digit = ((after >= ord("0")) & (after <= ord("9"))) | (after == ord("."))
    zero = np.flatnonzero(word & (at == ord("0")) & ~digit)
    if np.any(face[np.searchsorted(nl, zero, side="right") - 1]):
        return True
    negative = np.searchsorted(nl, np.flatnonzero(word & (at == ord("-"))), side="right") - 1
    back = negative[face[negative]]
    return bool(back.size and vert.any() and back[0] < np.flatnonzero(vert)[-1])


def _absolute(text: str) -> str:
    """An OBJ's text with each face's relative (negative) indices counted from 1, as
    OBJ means them (back from the line): trimesh counts them back from the file's last
    vertex, wrong where vertices follow. One past the first is left for
    ``_obj_defect`` to name."""
    seen = {"v": 0, "vt": 0, "vn": 0}
    lines = text.split("\n")
    for k, line in enumerate(lines):
        words = line.split()
        if words and words[0] in seen:
            seen[words[0]] += 1
        elif words and words[0] == "f" and "-" in line:
            out = []
            for word in words[1:]:
                parts = word.split("/")
                for j, (part, kind) in enumerate(zip(parts, ("v", "vt", "vn"), strict=False)):
                    if part.startswith("-") and part[1:].isdigit() and seen[kind] + int(part) >= 0:
                        parts[j] = str(seen[kind] + int(part) + 1)
                out.append("/".join(parts))
            lines[k] = " ".join(["f", *out])
    return "\n".join(lines)


def _obj_defect(text: str) -> str | None:
    """The first line of an OBJ's text that trimesh would misread or fail on without
    saying where, as "K: what" (K counts the lines from 1), or None. Only the 'v' and
    'f' lines are looked at, and only what trimesh does not check: a vertex's three
    numbers, a face's three or more vertex indices, each in the list (OBJ counts from
    1; -1 is the last vertex so far)."""
    lines = text.split("\n")
    total = sum(1 for line in lines if line.startswith("v") and line.split(None, 1)[0] == "v")
    seen = 0
    for k, line in enumerate(lines, 1):
        words = line.split()
        if not words or words[0] not in ("v", "f"):
            continue
        if len(words) < 4:
            what = "a vertex needs 3 coordinates" if words[0] == "v" else "a face needs 3 vertices"
            return f"{k}: {what}, got {len(words) - 1}: {line.strip()!r}"
        if words[0] == "v":
            seen += 1
            for word in words[1:4]:
                try:
                    float(word)
                except ValueError:
                    return f"{k}: vertex coordinate {word!r} is not a number"
            continue
        for word in words[1:]:
            try:
                i = int(word.split("/")[0])
            except ValueError:
                return f"{k}: face vertex {word!r} is not a vertex index"
            if i == 0:
                return f"{k}: face vertex 0: OBJ counts vertices from 1"
            if i > total:
                return f"{k}: face vertex {i} is past the {total} vertices"
            if i < 0 and seen + i < 0:
                return f"{k}: face vertex {i} counts back past the first vertex ({seen} so far)"
    return None


def to_metres(V: NDArray[np.float64], units: str, where: str) -> NDArray[np.float64]:
    """Scale V from ``units`` to metres and check the extent is plausible; ``where``
    names the mesh in messages (a path as ``errors.shown`` prints it).

    Raises:
        UnitsError: unknown units, or an extent outside ``EXTENT_RANGE_M``.
    """
    if units not in UNITS:
        raise UnitsError(
            f"{where}: unknown units {units!r}; allowed: {', '.join(UNITS)} (a mesh in inches: "
            f"{_INCHES})"
        )
    Vm = V * UNITS[units]
    extent = float(np.max(np.ptp(Vm, axis=0))) if len(Vm) else 0.0
    lo, hi = EXTENT_RANGE_M
    if not (extent > hi or 0.0 < extent < lo):  # (NaN coordinates are validate's)
        return Vm
    side = f"larger than {hi} m" if extent > hi else f"smaller than {lo} m"
    raise UnitsError(
        f"{where}: extent {extent:.4g} m with units {units!r} is {side}; "
        + _units_hint(extent / UNITS[units], units)
    )


_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}
INCH = 0.0254  # m
# inches are no unit a config's surface takes: the file is converted (an inch file given
# as cm is 2.54 times too small, a plausible size, so its extent cannot tell)
_INCHES = "scale it by 25.4 and declare units: mm"


def _units_hint(extent: float, units: str) -> str:
    """The units a file whose numbers span ``extent`` is likeliest in, declared as
    ``units``: those that make it nearest, by ratio, a typical surface's extent (the
    middle of ``EXTENT_RANGE_M``, 16 cm); any other that puts it in the range too."""
    lo, hi = EXTENT_RANGE_M

    def off(unit: str) -> float:
        return abs(float(np.log(extent * UNITS[unit] / np.sqrt(lo * hi))))

    best, *others = sorted(UNITS, key=off)
    if best == units:  # (no other units come nearer)
        return f"no units of {', '.join(UNITS)} make it {lo} m to {hi} m across: check the file"
    also = [u for u in others if u != units and lo <= extent * UNITS[u] <= hi]
    alternatives = "".join(f"; or {u}: {extent * UNITS[u]:.3g} m across" for u in also)
    if lo <= extent * INCH <= hi:
        alternatives += f"; or inches: {extent * INCH:.3g} m across, {_INCHES}"
    return (
        f"the mesh is probably in {_NAMES[best]}: declare units: {best} "
        f"({extent * UNITS[best]:.3g} m across{alternatives})"
    )
