"""One controller and one arm per bus: the lock a service (and an emulator, the arm's
end: ``hold_bus(bus, "arm")`` in ``meshimp sim``, a lock of its own) holds on its bus.

Two controllers on one bus both answer every state (a second service, INACTIVE, with a
zero torque of the same seq), and either may brake the arm at shutdown; the arm cannot
tell them apart, and python-can's filter by sender hides each from the other. So
``meshimp run`` takes ``hold_bus(bus, "controller")`` before it builds, opens or sends
anything, and keeps it while the process lives: flock(2) on a file named after the bus,
which the kernel drops when the process ends, however it ends (a file left by a killed
process is no lock; its next holder takes it over, where it may: "Who may touch", below).
The one refused names the holder
by its pid as the kernel has it (/proc/locks), else as the holder wrote it into the file
(a file of another user's it cannot write keeps the last one's pid: a clue, not proof).

The bus's identity (``bus_key``), canonical where it can be: a CAN interface by its
name (an altname's interface by its own; socketcan, or python-can's socketcan interface
on it); a python-can channel that is a device's path by the device (its number, however
many links, /dev/serial/by-id names or nodes lead to it, whatever the interface; a path
of none by its real path); another python-can interface by interface and channel
(udp_multicast with its port, the group as an address); UDP by the arm's end
(``bus.peer``, resolved: two controllers of one arm conflict from any local port; a
local port itself is the kernel's to guard, ``bind``): an address of this machine by its
port alone (any of 127/8 or the machine's own addresses reaches an arm bound to
0.0.0.0), a name of several addresses by each of them, all locked (``_udp_key``).
python-can's ``virtual`` bus is its process's own: no lock. The file's name is the
identity with every byte but ``[A-Za-z0-9._-]`` escaped (no ``/``: never outside the
directory), cut to a hash when long.

Where (``lock_dir``): ``$MESHIMP_LOCK_DIR`` (absolute; empty is unset), else meshimp's
own ``/run/lock/meshimp`` if it is root's directory (deploy/tmpfiles.d/meshimp.conf
makes it at boot, root's, the unit's group's, sticky, setgid: for distributions whose
``/run/lock`` is root's alone, and the one place a stranger cannot touch a lock), else
``/run/lock``, else ``/tmp`` (not ``$TMPDIR``,
which may be a user's own). A bus is the machine's, not a user's: two users' services on
can0 must see each other's lock, so not a per-user directory (``$XDG_RUNTIME_DIR``,
``/tmp/meshimp-<uid>``), nor the unit's ``RuntimeDirectory`` (the service user's only,
removed when the unit stops), nor ``/tmp`` under systemd's ``PrivateTmp``. ``/run/lock``
is the FHS's place for locks on devices the machine's users share (a serial port's
``LCK..ttyS0``): a tmpfs, empty at boot, sticky and (on Debian) writable by all, so each
user creates and removes only their own files there. A file in it may be another user's,
or planted: the lock file is opened without following a link, must be a regular file
with one link (nothing written through a link, nor an open held on a FIFO), and the
directory, and every one above it, must be root's or this user's, and sticky if others
may write it (``geometry.io.open_directory``, as for every file meshimp writes).

Who may touch a lock file: it is made 0640, whatever the umask, so its owner and its
group open it (a read-only open flocks as well) and no one else: flock needs no write
permission, and a stranger's flock on the file a killed service left would keep every
service off the bus. In meshimp's own directory (setgid) every file is its group's, so
the service user and the operators see each other's lock held. A lock file is held
only by its owner or root (``_claim``): in a sticky directory (the shared
``/run/lock``, ``/tmp``, meshimp's own) its owner may remove it while another user's
service holds it, and the next service would lock a new file, two controllers on one
bus. Another user's file is refused, naming its owner; root removes such a file (once
locked) and locks a fresh one of its own. So a file another user's killed
service left keeps this user's services off the bus until its owner or root removes it
(a service that ends as it should, SIGTERM included, removes its own). One that
cannot be opened is refused naming its holder if the kernel has one.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import grp
import hashlib
import ipaddress
import os
import pwd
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
# made at boot by deploy/tmpfiles.d/meshimp.conf (root's, the unit's group's, sticky, setgid)
OWN_DIR = Path("/run/lock/meshimp")
DEFAULT_DIR = Path("/run/lock")
FALLBACK_DIR = Path("/tmp")
# python-can's interfaces whose channel may be port@baud (their __init__ split it)
PORT_AT_BAUD = ("slcan", "robotell")
UDP_MULTICAST_PORT = 43113  # python-can's default for udp_multicast (its ``port``)
PID_BYTES = 32  # more than any pid's digits: what is read of a holder's file
PID_MAX = 2**22  # the kernel's largest pid_max: a larger number in the file is no pid
_SAFE = re.compile(r"[A-Za-z0-9._-]")
_NAME_MAX = 200  # of a lock file's name (NAME_MAX is 255): longer ones end in a hash
_TRIES = 8  # opens of a lock file its holder removed meanwhile, before giving up


class BusLockError(TransportError):
    """The bus is held by another controller (or arm), or its lock cannot be taken."""


def bus_key(bus: BusConfig, side: str) -> tuple[tuple[str, ...], str] | None:
    """(the bus's names in file names, the bus as the user named it) for ``side``'s
    lock, or None for a bus no other process can share. One name, or one for each
    address of a UDP host name that has several (``_udp_key``).

    Raises:
        TransportError: a UDP host that does not resolve (``udp_addresses``).
    """
    if side not in ("controller", "arm"):
        raise ValueError(f"side must be 'controller' or 'arm', not {side!r}")
    if bus.transport == "udp":
        return _udp_key(bus, side)
    # (python-can's channel is free text: shown, never raw, in a message)
    channel = bus.channel
    if bus.transport == "socketcan" or (
        bus.transport == "python-can" and bus.interface == "socketcan"
    ):
        with contextlib.suppress(OSError, ValueError):  # an altname: its interface's name
            channel = socket.if_indextoname(socket.if_nametoindex(channel))
        return (f"can-{channel}",), f"bus.channel {show(bus.channel)} (CAN {shown(channel)})"
    if bus.transport == "python-can" and bus.interface not in (None, "virtual"):
        if (device := _device(bus.interface, channel)) is not None:
            name, where = device
            return (name,), f"bus.channel {show(bus.channel)} (python-can {bus.interface} {where})"
        if bus.interface == "udp_multicast":  # a group is an address, however written
            with contextlib.suppress(ValueError):
                channel = str(ipaddress.ip_address(channel))
        where = f"python-can {bus.interface} {shown(channel)}"
        name = f"{bus.interface}-{channel}"
        if bus.interface == "udp_multicast":
            port = bus.options.get("port", UDP_MULTICAST_PORT)
            where, name = f"{where} port {port}", f"{name}-{port}"
        return (name,), f"bus.channel {show(bus.channel)} ({where})"
    return None


def _udp_key(bus: BusConfig, side: str) -> tuple[tuple[str, ...], str]:
    """The arm's end, ``bus.peer``: for the controller, every address it resolves to;
    for the arm (the emulator), the one it binds. An address of this machine is its
    port alone: which address an arm on this machine binds is its own affair, and one
    bound to 0.0.0.0 (an arm's UDP server, as most bind) hears 127.0.0.1, 127.0.0.2
    (all of 127/8 is loopback) and the machine's own addresses alike. The cost: two
    emulators at one port of two loopback addresses refuse each other.

    A name of several addresses: the service sends to the first the resolver gives when
    the link opens, whose order is the resolver's (round-robin DNS turns it at each
    answer; glibc reorders by gai.conf), so any of them may be the arm's; each is locked,
    and a service naming the arm by any one of them, or by the name in another order,
    is refused. (Several arms behind one name would be refused too: which one such a
    service drives is chance.)"""
    ends = udp_addresses(bus, side)  # (its checks and their messages, the field named)
    host, port = bus.peer  # (the emulator binds it: the service config is its config)
    ips = [ends[1 if side == "controller" else 0][0]]
    if side == "controller":
        with contextlib.suppress(OSError):
            found = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
            ips += sorted({str(a[4][0]) for a in found} - set(ips), key=ipaddress.ip_address)
    names: dict[str, str] = {}
    local = _local_networks()
    for ip in ips:
        here = _on_this_machine(ipaddress.IPv4Address(ip), local)
        name = f"udp-this-machine-{port}" if here else f"udp-{ip}-{port}"
        names.setdefault(name, f"{ip}:{port}{', this machine' if here else ''}")
    where = ", ".join(names.values())
    if len(ips) > 1:
        where += f": each address {show(host)} resolves to"
    named = f"bus.peer {show(list(bus.peer))}"
    return tuple(sorted(names)), f"{named} (UDP {where}, the arm)"


def _on_this_machine(ip: ipaddress.IPv4Address, local: list[ipaddress.IPv4Network]) -> bool:
    return ip.is_loopback or ip.is_unspecified or any(ip in net for net in local)


def _local_networks() -> list[ipaddress.IPv4Network]:
    """The addresses this machine delivers to itself (the kernel's local routes, in this
    network namespace: each interface's address, 127/8, any range routed ``local``),
    from /proc/net/fib_trie; none if it cannot be read (loopback still counts). Not a
    bind probe: with net.ipv4.ip_nonlocal_bind every address binds."""
    try:
        text = Path("/proc/net/fib_trie").read_text(encoding="ascii", errors="replace")
    except OSError:
        return []
    networks, leaf = [], None
    for line in text.splitlines():
        words = line.split()
        if len(words) == 2 and words[0] == "|--":
            leaf = words[1]
        elif leaf and len(words) == 3 and words[2] == "LOCAL" and words[0].startswith("/"):
            with contextlib.suppress(ValueError):
                networks.append(ipaddress.IPv4Network(f"{leaf}{words[0]}", strict=False))
    return networks


def _device(interface: str, channel: str) -> tuple[str, str] | None:
    """(name, words) of a channel that is a device's path (slcan, serial, robotell, ...:
    a tty, by /dev/ttyACM0, a /dev/serial/by-id link or another node of it), else
    None. A character device is its device number, however many names, links or nodes
    lead to it; a path that is none (an adapter not plugged in) its real path, the
    links of its directories resolved. Not the interface: slcan and serial on one tty
    are one bus."""
    if interface in PORT_AT_BAUD and "@" in channel:
        channel = channel.split("@")[0]
    if not channel.startswith("/"):
        return None
    try:
        real = os.path.realpath(channel)
    except (OSError, ValueError):  # (a NUL in it; a loop raises only in strict mode)
        return f"path-{channel}", shown(channel)
    try:
        st = os.stat(real)
    except (OSError, ValueError):
        return f"path-{real}", shown(real)
    if stat.S_ISCHR(st.st_mode):
        number = f"{os.major(st.st_rdev)}:{os.minor(st.st_rdev)}"
        return f"dev-{number.replace(':', '-')}", f"{shown(real)}, device {number}"
    return f"path-{real}", shown(real)


def lock_dir() -> tuple[Path, str]:
    """The directory of bus locks, and what chose it (for messages): the module's
    "Where". The same for every user and process of the machine (but for the
    environment): meshimp's own directory only if root's (``_roots_directory``). An empty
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
    if _roots_directory(OWN_DIR):
        return OWN_DIR, _OWN
    if DEFAULT_DIR.is_dir():
        return DEFAULT_DIR, f"the default, {OWN_DIR} being absent or not root's"
    # (not tempfile's: that is $TMPDIR, which may be each user's own)
    return FALLBACK_DIR, f"the default, {OWN_DIR} and {DEFAULT_DIR} being absent"


_OWN = "the default, meshimp's own"


def _roots_directory(path: Path) -> bool:
    """Whether ``path`` is a directory of root's, not a link: only then is meshimp's own
    lock directory taken, by every user alike. Another user's (made by hand where
    /run/lock is writable by all) would be taken by its owner and refused to the rest
    (``open_directory``): two lock directories for one bus."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == 0


def lock_path(bus: BusConfig, side: str) -> Path | None:
    """Where ``side``'s lock of ``bus`` is (None: a bus of no lock); a UDP name of
    several addresses has one for each, this the first (``lock_paths``)."""
    paths = lock_paths(bus, side)
    return paths[0] if paths else None


def lock_paths(bus: BusConfig, side: str) -> list[Path]:
    """Every lock ``hold_bus`` takes for ``side`` on ``bus``, in the order it takes them
    (none: a bus of no lock)."""
    key = bus_key(bus, side)
    return [] if key is None else [lock_dir()[0] / _file_name(side, n) for n in key[0]]


def _file_name(side: str, key: str) -> str:
    # (each byte escaped alone: one name, one bus)
    name = "".join(
        c if _SAFE.fullmatch(c) else "".join(f"%{b:02X}" for b in c.encode()) for c in key
    )
    if len(name) > _NAME_MAX:  # (an slcan channel's long path)
        name = name[: _NAME_MAX - 17] + "~" + hashlib.sha256(key.encode()).hexdigest()[:16]
    return f"meshimp-{side}-{name}.lock"


class BusLock:
    """A held bus lock (``path`` None: a bus of no lock; ``paths``: each file held, a
    UDP name of several addresses has several). ``release`` (or the end of a ``with``)
    removes its files where this user may (another user's in a sticky directory stays)
    and drops the lock; the process's end drops it too."""

    def __init__(self, held: list[tuple[Path, int]] | None = None, dir_fd: int = -1) -> None:
        self._held = list(held or [])
        self.paths = [path for path, _ in self._held]
        self.path = self.paths[0] if self.paths else None
        self._dir_fd = dir_fd

    def release(self) -> None:
        while self._held:
            path, fd = self._held.pop()
            _drop(path, fd, self._dir_fd)
        if self._dir_fd >= 0:
            os.close(self._dir_fd)
            self._dir_fd = -1

    def __enter__(self) -> BusLock:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


def _drop(path: Path, fd: int, dir_fd: int) -> None:
    """Remove a held lock's file (if still the one held and this user's to remove), and
    close it, which drops the lock."""
    try:  # removed while held: whoever opened it meanwhile sees the inode change
        mine, now = os.fstat(fd), os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
        if (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
            os.unlink(path.name, dir_fd=dir_fd)
    except OSError:
        pass  # (another user's file in a sticky directory: left, unlocked)
    os.close(fd)


def hold_bus(bus: BusConfig, side: str) -> BusLock:
    """Take ``side``'s lock of ``bus`` (``side``: "controller" or "arm"), without waiting;
    a UDP name of several addresses takes one for each (``_udp_key``), in one order for
    every process, all or none.

    Raises:
        BusLockError: held by another process (named by its pid, if it wrote one), or
            the lock directory or file unfit (missing, not writable, open to others
            without the sticky bit, a link or a FIFO at the file's place, another user's
            file: ``_claim``).
        TransportError: a UDP host that does not resolve.
    """
    key = bus_key(bus, side)
    if key is None:
        return BusLock()
    directory, chosen = lock_dir()
    held = BusLock([], _open_dir(directory, chosen))
    try:
        for name in key[0]:
            path = directory / _file_name(side, name)
            held._held.append((path, _hold_file(path, held._dir_fd, chosen, key[1], side)))
    except BaseException:
        held.release()
        raise
    held.paths = [path for path, _ in held._held]
    held.path = held.paths[0]
    return held


def _hold_file(path: Path, dir_fd: int, chosen: str, bus: str, side: str) -> int:
    """The lock file at ``path``, opened and locked, this process's pid in it."""
    for _ in range(_TRIES):
        fd = _open_file(path, dir_fd, chosen, bus, side)
        try:
            if _take(fd, path, dir_fd, bus, side) and _claim(fd, path, dir_fd):
                _write_pid(fd)
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # its holder removed it on release meanwhile: open it again
    raise BusLockError(f"{bus}: the lock {shown(path)} kept being replaced; try again")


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


def _group_hint(dir_fd: int) -> str:
    """Who creates locks in meshimp's own directory: its group's members (not another
    directory, which the service would not look in)."""
    gid = os.fstat(dir_fd).st_gid
    try:
        group = grp.getgrgid(gid).gr_name
    except KeyError:
        group = str(gid)
    return (
        f" (root and the members of group {shown(group)} open and create locks there: a"
        " user of the bus joins it; deploy/README.md, 'One controller per bus')"
    )


_FLAGS = os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK | os.O_NOCTTY


MODE = 0o640  # of a lock file: its owner's and its group's (the directory's, setgid)


def _open_file(path: Path, dir_fd: int, chosen: str, bus: str, side: str) -> int:
    """The lock file, opened (created if missing) without following a link; checked.
    One this user cannot open (another user's, 0640, of a group not this user's) is
    refused: held, naming the holder (the kernel's word, ``_kernel_holder``), else what
    it is and whose."""
    name = path.name
    for _ in range(_TRIES):
        try:
            fd = os.open(name, os.O_RDWR | _FLAGS, dir_fd=dir_fd)
        except FileNotFoundError:
            try:
                fd = os.open(name, os.O_RDWR | os.O_CREAT | os.O_EXCL | _FLAGS, MODE, dir_fd=dir_fd)
            except FileExistsError:
                continue  # another created it first: open that one
            except OSError as exc:
                hint = _group_hint(dir_fd) if chosen == _OWN else _HINT
                raise BusLockError(
                    f"cannot create the bus lock {shown(path)} ({chosen}): "
                    f"{exc.strerror or exc}{hint}"
                ) from None
            # whatever the umask: the group's users open it to lock. Not others': flock
            # needs no write permission, and a stranger's flock on a killed service's
            # file would keep every service off the bus
            os.fchmod(fd, MODE)
        except PermissionError:  # another user's lock file: locked, not written
            try:
                fd = os.open(name, os.O_RDONLY | _FLAGS, dir_fd=dir_fd)
            except OSError as exc:
                why = exc.strerror or str(exc)
                raise BusLockError(_unopened(path, dir_fd, chosen, bus, side, why)) from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise BusLockError(_unfit(path, dir_fd, "")) from None
            raise BusLockError(f"bus lock {shown(path)}: {exc.strerror or exc}{_HINT}") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise BusLockError(_unfit(path, dir_fd, ""))
        if st.st_uid == os.geteuid() and stat.S_IMODE(st.st_mode) != MODE:
            os.fchmod(fd, MODE)  # (this user's file of an older meshimp's: 0644)
        return fd
    raise BusLockError(f"bus lock {shown(path)} kept being replaced; try again")


def _unopened(path: Path, dir_fd: int, chosen: str, bus: str, side: str, why: str) -> str:
    """Why the lock file at ``path`` could not be opened: held by another (whose pid
    the kernel gives), else what ``_unfit`` says; in meshimp's own directory, which
    group may open it."""
    try:
        st = os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
    except OSError:
        st = None
    if st is not None and stat.S_ISREG(st.st_mode) and st.st_nlink == 1:
        if (pid := _kernel_holder(st)) is not None:
            return _held_by(bus, side, f"pid {pid}", path)
    said = _unfit(path, dir_fd, why)
    return said + _group_hint(dir_fd) if chosen == _OWN else said


def _held_by(bus: str, side: str, holder: str, path: Path) -> str:
    return (
        f"{bus}: another {side} holds this bus ({holder}; lock {shown(path)}): one {side} "
        "per bus, stop that one first"
    )


def _owner(uid: int) -> str:
    try:
        return f"uid {uid} ({shown(pwd.getpwuid(uid).pw_name)})"
    except KeyError:
        return f"uid {uid}"


def _unfit(path: Path, dir_fd: int, why: str) -> str:
    """What is at the lock's place that is not a lock file this may take."""
    try:
        st = os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
    except OSError:
        return f"bus lock {shown(path)}: {why or 'cannot be opened'}"
    owner = f"owned by {_owner(st.st_uid)}"
    if stat.S_ISLNK(st.st_mode):
        what = f"is a symbolic link ({owner}), not followed: a lock is never written through one"
    elif not stat.S_ISREG(st.st_mode):
        what = f"is not a regular file ({owner}, {stat.filemode(st.st_mode)})"
    elif st.st_nlink != 1:
        what = f"has {st.st_nlink} hard links ({owner}): not written through another name"
    else:
        what = f"cannot be opened ({owner}, mode {stat.S_IMODE(st.st_mode):o}): {why}"
    return f"bus lock {shown(path)} {what}; {_REMOVE}"


_REMOVE = "its owner or root may remove it if no service is running"


def _take(fd: int, path: Path, dir_fd: int, bus: str, side: str) -> bool:
    """Lock ``fd``; False if its file is no longer at ``path`` (its last holder removed
    it on release between our open and our lock: a lock on that one is no one's)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise BusLockError(_held_by(bus, side, _holder(fd), path)) from None
    except OSError as exc:  # (a file system without flock: ENOLCK)
        raise BusLockError(f"bus lock {shown(path)}: {exc.strerror or exc}{_HINT}") from None
    try:
        now = os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino)


def _claim(fd: int, path: Path, dir_fd: int) -> bool:
    """Whether the locked lock file ``fd`` can be held: only if this user's or root's.
    Another user's (planted, or left by their killed service) its owner may remove
    while it is held (the sticky bit lets an entry's owner, in /run/lock and in
    meshimp's own directory alike), and the next service would create and lock a new
    one: two controllers on one bus. Root removes it (locked: no one else's lock is on
    it) if still at ``path``, and returns False: the next round creates and locks a
    file of its own. Not adopted (fchown): a descriptor its planter opened before
    keeps flocking it once root's service is gone. Any other user is refused.

    Raises:
        BusLockError: another user's file, and this user not root.
    """
    st = os.fstat(fd)
    if st.st_uid in (0, os.geteuid()):
        return True
    if os.geteuid() != 0:
        raise BusLockError(
            f"bus lock {shown(path)} is owned by {_owner(st.st_uid)}, who could remove it "
            "while a service of this user held it, and the next one would lock a new file "
            f"(two controllers on one bus); not taken. {_REMOVE[0].upper()}{_REMOVE[1:]}"
        )
    with contextlib.suppress(FileNotFoundError):
        now = os.stat(path.name, dir_fd=dir_fd, follow_symlinks=False)
        if (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
            os.unlink(path.name, dir_fd=dir_fd)
    return False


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
