"""One controller and one arm per bus: the lock a service (and an emulator, the arm's
end: ``hold_bus(bus, "arm")`` in ``meshimp sim``, a lock of its own) holds on its bus.

Two controllers on one bus both answer every state (a second service, INACTIVE, with a
zero torque of the same seq), and either may brake the arm at shutdown; the arm cannot
tell them apart, and python-can's filter by sender hides each from the other. So
``meshimp run`` takes ``hold_bus(bus, "controller")`` before it builds, opens or sends
anything, and keeps it while the process lives: flock(2) on a file named after the bus,
which the kernel drops when the process ends, however it ends (a file left by a killed
process is no lock; its next holder takes it over). The one refused names the holder
by its pid as the kernel has it (/proc/locks), else as the holder wrote it into the file
(a file of another user's it cannot write keeps the last one's pid: a clue, not proof).

The bus's identity (``bus_key``): a CAN interface by its name (an altname's interface by
its own; socketcan, or python-can's socketcan interface on it), another python-can
interface by interface and channel (udp_multicast with its port), UDP by the arm's end
(``bus.peer``, resolved): two controllers of one arm conflict from any local port; a
local port itself is the kernel's to guard (``bind``). python-can's ``virtual`` bus is
its process's own: no lock.

Where (``lock_dir``): ``$MESHIMP_LOCK_DIR`` (absolute; empty is unset), else
``/run/lock``, else ``/tmp`` (not ``$TMPDIR``, which may be a user's own). A bus is the
machine's, not a user's: two users' services on can0 must see each other's lock, so not
a per-user directory (``$XDG_RUNTIME_DIR``, ``/tmp/meshimp-<uid>``), nor the unit's
``RuntimeDirectory`` (the service user's only, removed when the unit stops), nor
``/tmp`` under systemd's ``PrivateTmp``. ``/run/lock`` is the FHS's place for locks on
devices the machine's users share (a serial port's ``LCK..ttyS0``): a tmpfs, empty at
boot, sticky and writable by all, so each user creates and removes only their own files
there. A file in it may be another user's, or planted: the lock file is opened without
following a link, must be a regular file with one link (nothing written through a link,
nor an open held on a FIFO), and the directory, and every one above it, must be root's
or this user's, and sticky if others may write it (``geometry.io.open_directory``, as
for every file meshimp writes).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import ipaddress
import os
import re
import socket
import stat
from pathlib import Path
from types import TracebackType

from meshimp.bridge.transport import BusConfig, TransportError, udp_addresses
from meshimp.control.messages import show
from meshimp.geometry.errors import shown
from meshimp.geometry.io import open_directory

ENV = "MESHIMP_LOCK_DIR"
DEFAULT_DIR = Path("/run/lock")
FALLBACK_DIR = Path("/tmp")
UDP_MULTICAST_PORT = 43113  # python-can's default for udp_multicast (its ``port``)
PID_BYTES = 32  # more than any pid's digits: what is read of a holder's file
PID_MAX = 2**22  # the kernel's largest pid_max: a larger number in the file is no pid
_SAFE = re.compile(r"[A-Za-z0-9._-]")
_NAME_MAX = 200  # of a lock file's name (NAME_MAX is 255): longer ones end in a hash
_TRIES = 8  # opens of a lock file its holder removed meanwhile, before giving up


class BusLockError(TransportError):
    """The bus is held by another controller (or arm), or its lock cannot be taken."""


def bus_key(bus: BusConfig, side: str) -> tuple[str, str] | None:
    """(the bus's name in a file name, the bus as the user named it) for ``side``'s
    lock, or None for a bus no other process can share.

    Raises:
        TransportError: a UDP host that does not resolve (``udp_addresses``).
    """
    if side not in ("controller", "arm"):
        raise ValueError(f"side must be 'controller' or 'arm', not {side!r}")
    if bus.transport == "udp":
        ip, port = udp_addresses(bus, side)[1 if side == "controller" else 0]
        return f"udp-{ip}-{port}", f"bus.peer {show(list(bus.peer))} (UDP {ip}:{port}, the arm)"
    # (python-can's channel is free text: shown, never raw, in a message)
    channel = bus.channel
    if bus.transport == "socketcan" or (
        bus.transport == "python-can" and bus.interface == "socketcan"
    ):
        with contextlib.suppress(OSError, ValueError):  # an altname: its interface's name
            channel = socket.if_indextoname(socket.if_nametoindex(channel))
        return f"can-{channel}", f"bus.channel {show(bus.channel)} (CAN {shown(channel)})"
    if bus.transport == "python-can" and bus.interface not in (None, "virtual"):
        if bus.interface == "udp_multicast":  # a group is an address, however written
            with contextlib.suppress(ValueError):
                channel = str(ipaddress.ip_address(channel))
        where = f"python-can {bus.interface} {shown(channel)}"
        name = f"{bus.interface}-{channel}"
        if bus.interface == "udp_multicast":
            port = bus.options.get("port", UDP_MULTICAST_PORT)
            where, name = f"{where} port {port}", f"{name}-{port}"
        return name, f"bus.channel {show(bus.channel)} ({where})"
    return None


def lock_dir() -> tuple[Path, str]:
    """The directory of bus locks, and what chose it (for messages). An empty
    ``$MESHIMP_LOCK_DIR`` is unset (``Environment=MESHIMP_LOCK_DIR=``, as XDG's
    variables); a relative one is refused: each service would resolve it in its own
    working directory, two locks for one bus.

    Raises:
        BusLockError: a relative ``$MESHIMP_LOCK_DIR``.
    """
    if named := os.environ.get(ENV):
        if not os.path.isabs(named):
            raise BusLockError(
                f"{ENV} {shown(named)}: not an absolute path (two services in two working "
                f"directories would not see each other's lock){_HINT}"
            )
        return Path(named), ENV
    if DEFAULT_DIR.is_dir():
        return DEFAULT_DIR, "the default"
    # (not tempfile's: that is $TMPDIR, which may be each user's own)
    return FALLBACK_DIR, f"the default, {DEFAULT_DIR} being absent"


def lock_path(bus: BusConfig, side: str) -> Path | None:
    """Where ``side``'s lock of ``bus`` is (None: a bus of no lock)."""
    key = bus_key(bus, side)
    return None if key is None else lock_dir()[0] / _file_name(side, key[0])


def _file_name(side: str, key: str) -> str:
    # (each byte escaped alone: one name, one bus)
    name = "".join(
        c if _SAFE.fullmatch(c) else "".join(f"%{b:02X}" for b in c.encode()) for c in key
    )
    if len(name) > _NAME_MAX:  # (an slcan channel's long path)
        name = name[: _NAME_MAX - 17] + "~" + hashlib.sha256(key.encode()).hexdigest()[:16]
    return f"meshimp-{side}-{name}.lock"


class BusLock:
    """A held bus lock (``path`` None: a bus of no lock). ``release`` (or the end of a
    ``with``) removes its file where this user may (another user's in a sticky
    directory stays) and drops the lock; the process's end drops it too."""

    def __init__(self, path: Path | None, fd: int = -1, dir_fd: int = -1) -> None:
        self.path = path
        self._fd, self._dir_fd = fd, dir_fd

    def release(self) -> None:
        if self._fd < 0:
            return
        assert self.path is not None
        try:  # removed while held: whoever opened it meanwhile sees the inode change
            mine, now = (
                os.fstat(self._fd),
                os.stat(self.path.name, dir_fd=self._dir_fd, follow_symlinks=False),
            )
            if (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
                os.unlink(self.path.name, dir_fd=self._dir_fd)
        except OSError:
            pass  # (another user's file in a sticky directory: left, unlocked)
        os.close(self._fd)
        os.close(self._dir_fd)
        self._fd = self._dir_fd = -1

    def __enter__(self) -> BusLock:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


def hold_bus(bus: BusConfig, side: str) -> BusLock:
    """Take ``side``'s lock of ``bus`` (``side``: "controller" or "arm"), without waiting.

    Raises:
        BusLockError: held by another process (named by its pid, if it wrote one), or
            the lock directory or file unfit (missing, not writable, open to others
            without the sticky bit, a link or a FIFO at the file's place).
        TransportError: a UDP host that does not resolve.
    """
    key = bus_key(bus, side)
    if key is None:
        return BusLock(None)
    directory, chosen = lock_dir()
    dir_fd = _open_dir(directory, chosen)
    path = directory / _file_name(side, key[0])
    try:
        for _ in range(_TRIES):
            fd = _open_file(path, dir_fd, chosen)
            try:
                if _take(fd, path, dir_fd, key[1], side):
                    _write_pid(fd)
                    return BusLock(path, fd, dir_fd)
            except BaseException:
                os.close(fd)
                raise
            os.close(fd)  # its holder removed it on release meanwhile: open it again
    except BaseException:
        os.close(dir_fd)
        raise
    os.close(dir_fd)
    raise BusLockError(f"{key[1]}: the lock {shown(path)} kept being replaced; try again")


def _open_dir(directory: Path, chosen: str) -> int:
    """The lock directory, checked as every directory meshimp writes in: no user but
    this one and root can change what its path leads to (sticky ones may be shared)."""
    try:
        return open_directory(directory)
    except OSError as exc:
        raise BusLockError(
            f"bus lock directory ({chosen}) {shown(directory)}: {exc.strerror or exc}{_HINT}"
        ) from None


_HINT = (
    f" (set {ENV} to a directory every user of the bus may write, sticky if shared: "
    "deploy/README.md, 'One controller per bus')"
)
_FLAGS = os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK | os.O_NOCTTY


def _open_file(path: Path, dir_fd: int, chosen: str) -> int:
    """The lock file, opened (created if missing) without following a link; checked."""
    name = path.name
    for _ in range(_TRIES):
        try:
            fd = os.open(name, os.O_RDWR | _FLAGS, dir_fd=dir_fd)
        except FileNotFoundError:
            try:
                fd = os.open(
                    name, os.O_RDWR | os.O_CREAT | os.O_EXCL | _FLAGS, 0o644, dir_fd=dir_fd
                )
            except FileExistsError:
                continue  # another created it first: open that one
            except OSError as exc:
                raise BusLockError(
                    f"cannot create the bus lock {shown(path)} ({chosen}): "
                    f"{exc.strerror or exc}{_HINT}"
                ) from None
            os.fchmod(fd, 0o644)  # whatever the umask: another user can open it to lock
        except PermissionError:  # another user's lock file (0644): locked, not written
            try:
                fd = os.open(name, os.O_RDONLY | _FLAGS, dir_fd=dir_fd)
            except OSError as exc:
                raise BusLockError(_unfit(path, dir_fd, exc.strerror or str(exc))) from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise BusLockError(_unfit(path, dir_fd, "")) from None
            raise BusLockError(f"bus lock {shown(path)}: {exc.strerror or exc}{_HINT}") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise BusLockError(_unfit(path, dir_fd, ""))
        return fd
    raise BusLockError(f"bus lock {shown(path)} kept being replaced; try again")


def _unfit(path: Path, dir_fd: int, why: str) -> str:
    """What is at the lock's place that is not a lock file this may take."""
    try:
        st = os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
    except OSError:
        return f"bus lock {shown(path)}: {why or 'cannot be opened'}"
    owner = f"owned by uid {st.st_uid}"
    if stat.S_ISLNK(st.st_mode):
        what = f"is a symbolic link ({owner}), not followed: a lock is never written through one"
    elif not stat.S_ISREG(st.st_mode):
        what = f"is not a regular file ({owner}, {stat.filemode(st.st_mode)})"
    elif st.st_nlink != 1:
        what = f"has {st.st_nlink} hard links ({owner}): not written through another name"
    else:
        what = f"cannot be opened ({owner}, mode {stat.S_IMODE(st.st_mode):o}): {why}"
    return f"bus lock {shown(path)} {what}; remove it if no service is running"


def _take(fd: int, path: Path, dir_fd: int, bus: str, side: str) -> bool:
    """Lock ``fd``; False if its file is no longer at ``path`` (its last holder removed
    it on release between our open and our lock: a lock on that one is no one's)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        raise BusLockError(
            f"{bus}: another {side} holds this bus ({holder}; lock {shown(path)}): one "
            f"{side} per bus, stop that one first"
        ) from None
    except OSError as exc:  # (a file system without flock: ENOLCK)
        raise BusLockError(f"bus lock {shown(path)}: {exc.strerror or exc}{_HINT}") from None
    try:
        now = os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino)


def _holder(fd: int) -> str:
    """'pid N' of the process holding the flock on ``fd``'s file, as the kernel says
    (/proc/locks); else of the one that wrote its pid into the file, if it lives. The
    file alone may lie: a holder that could not write it (another user's file) left
    the last one's pid there, which may be another process's by now."""
    pid = _kernel_holder(os.fstat(fd))
    if pid is not None:
        return f"pid {pid}"
    try:
        pid = int(os.pread(fd, PID_BYTES, 0).decode("ascii").strip())
        if not 0 < pid <= PID_MAX:
            raise ValueError(pid)
        os.kill(pid, 0)
    except PermissionError:  # another user's process: alive
        pass
    except (OSError, ValueError, UnicodeDecodeError):  # gone (a stale pid), or none yet
        return "pid unknown"
    return f"pid {pid}"


def _kernel_holder(st: os.stat_result) -> int | None:
    """The pid /proc/locks gives the flock on the file ``st`` (None: not listed, or
    its holder outside this pid namespace)."""
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as locks:
            for line in locks:
                fields = line.split()  # n: FLOCK ADVISORY WRITE pid maj:min:inode ...
                if len(fields) >= 6 and fields[1] == "FLOCK" and fields[5] == inode:
                    pid = int(fields[4])
                    return pid if pid > 0 else None
    except (OSError, ValueError):
        pass
    return None


def _write_pid(fd: int) -> None:
    """This process's pid into its lock file, if this user may write it (another
    user's stays as that user left it)."""
    if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE != os.O_RDWR:
        return
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
