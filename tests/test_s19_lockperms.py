"""A bus lock as a hostile local user would use it (session 19): a lock file left by a
killed service, which any user could open read-only and flock (flock needs no write
permission) to keep every service off the bus; and, in the shared sticky /run/lock, a
lock file another user planted, which its owner may remove while a service holds it, so
that the next service locks a new file: two controllers on one bus. Real processes:
forks turned other users (root only)."""

from __future__ import annotations

# (the children, other users, cannot read root's Python install to import a codec when
# first asked: buslock's ascii, imported here)
import encodings.ascii  # noqa: F401
import fcntl
import functools
import os
import stat
from collections.abc import Iterator
from multiprocessing.connection import Connection
from pathlib import Path

import pytest

from meshimp.bridge import buslock
from tests.services import hold_and_report, shared_locks
from tests.test_s18_buslock import (
    CAN0,
    OPERATOR,
    ROOT_ONLY,
    SERVICE,
    STRANGER,
    _as,
    applied_tmpfiles,
)


@pytest.fixture()
def own_dir(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    with applied_tmpfiles(monkeypatch) as made:
        yield made


@pytest.fixture()
def shared(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    with shared_locks(monkeypatch, "meshimp-s19-") as path:
        yield path


def _flock(pipe: Connection, path: str) -> None:
    """What a hostile user does to a lock file it may read: open it, flock it, keep it."""
    try:
        fd = os.open(path, os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        pipe.send(("refused", exc.strerror))
        return
    pipe.send(("held", path))
    pipe.recv()
    os._exit(0)


def _plant(pipe: Connection, path: str, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    os.fchmod(fd, mode)
    os.close(fd)
    pipe.send(("done", path))


def _remove(pipe: Connection, path: str) -> None:
    try:
        os.unlink(path)
    except OSError as exc:
        pipe.send(("refused", exc.strerror))
        return
    pipe.send(("done", path))


class _Child:
    """A fork turned ``uid`` (its groups ``groups``) running ``target(pipe)``: what it
    said first, and (``let_go``) its end."""

    def __init__(self, uid: int, groups: list[int], target: object) -> None:
        self.proc, self.pipe = _as(uid, groups, target)
        if not self.pipe.poll(60):
            self.proc.kill()  # (not left running behind the failure)
            raise AssertionError("the child said nothing")
        self.what, self.said = self.pipe.recv()

    def let_go(self) -> None:
        if self.what == "held":
            self.pipe.send("go")
        self.proc.join(30)
        if self.proc.is_alive():
            self.proc.kill()


def _once(uid: int, groups: list[int], target: object) -> tuple[str, str]:
    child = _Child(uid, groups, target)
    child.let_go()
    return child.what, child.said


# -- a lock file left by a killed service: no stranger's to hold ----------------------


@ROOT_ONLY
def test_a_lock_left_in_meshimps_own_directory_is_the_groups_alone(own_dir: Path) -> None:
    """The service, killed (its umask 077, as a unit's UMask= may be), leaves its lock
    file: a user outside group meshimp opened it read-only (0644) and flocked it, and the
    next service was refused naming the stranger's pid. Now 0640 and the directory's
    group (setgid): the stranger can neither open it nor take the bus, in one line
    naming the group to join; an operator of the group is refused too, naming the
    owner (who could remove it under the operator's lock: red team helper-72); once the
    owner removes it, the operator's own lock is the group's, refused to the service
    user alike."""
    assert stat.S_IMODE(own_dir.stat().st_mode) & stat.S_ISGID, oct(own_dir.stat().st_mode)
    what, path = _once(SERVICE, [SERVICE], functools.partial(hold_and_report, umask=0o077))
    assert what == "held", path
    st = Path(path).stat()
    assert (stat.S_IMODE(st.st_mode), st.st_gid) == (0o640, SERVICE), (oct(st.st_mode), st)
    what, said = _once(STRANGER, [STRANGER], functools.partial(_flock, path=path))
    assert what == "refused" and said == "Permission denied", said
    what, said = _once(STRANGER, [STRANGER], hold_and_report)
    assert what == "refused" and "\n" not in said and path in said, said
    assert "group" in said and ("nogroup" in said or str(SERVICE) in said), said
    what, said = _once(OPERATOR, [OPERATOR, SERVICE], hold_and_report)
    assert what == "refused" and "\n" not in said and f"uid {SERVICE}" in said, said
    Path(path).unlink()
    what, path = _once(OPERATOR, [OPERATOR, SERVICE], hold_and_report)  # the operator's own file
    assert what == "held", path
    st = Path(path).stat()
    assert (st.st_uid, st.st_gid, stat.S_IMODE(st.st_mode)) == (OPERATOR, SERVICE, 0o640)
    what, said = _once(SERVICE, [SERVICE], hold_and_report)
    assert what == "refused" and f"uid {OPERATOR}" in said, said


@ROOT_ONLY
def test_a_group_member_cannot_take_away_the_lock_another_holds(own_dir: Path) -> None:
    """Red team helper-72: the operator's service killed, the service user took over its
    file; the operator removed it (the sticky bit lets an entry's owner) and ran again,
    locking a new file: two controllers on one bus in meshimp's own directory. A lock
    file is held by its owner or root only: the takeover is refused, so no lock of
    another user's can be removed from under it."""
    what, path = _once(OPERATOR, [OPERATOR, SERVICE], hold_and_report)
    assert what == "held", path
    service = _Child(SERVICE, [SERVICE], hold_and_report)
    try:
        if service.what == "held":  # the defect: the lock is the operator's to remove
            Path(path).unlink()
            second = _Child(OPERATOR, [OPERATOR, SERVICE], hold_and_report)
            second.let_go()
            assert second.what != "held", "two controllers on one bus"
        assert service.what == "refused" and f"uid {OPERATOR}" in service.said, service.said
    finally:
        service.let_go()


@ROOT_ONLY
def test_roots_lock_in_meshimps_own_directory_is_the_groups(own_dir: Path) -> None:
    """Root's service (umask 077) held the bus in a file of group root's: the group's
    users could not see it held without /proc/locks, nor take it once root's service
    was killed. Group meshimp's, 0640: an operator is refused naming root's pid, and a
    stranger too (who cannot open it: the kernel's word), not told the bus is free."""
    old = os.umask(0o077)
    try:
        held = buslock.hold_bus(CAN0, "controller")
    finally:
        os.umask(old)
    try:
        assert held.path is not None
        st = held.path.stat()
        assert (st.st_uid, st.st_gid, stat.S_IMODE(st.st_mode)) == (0, SERVICE, 0o640)
        for uid, groups in ((OPERATOR, [OPERATOR, SERVICE]), (STRANGER, [STRANGER])):
            what, said = _once(uid, groups, hold_and_report)
            assert what == "refused" and "\n" not in said, said
            assert "another controller holds" in said and f"pid {os.getpid()}" in said, said
    finally:
        held.release()


@ROOT_ONLY
def test_a_lock_left_in_the_shared_directory_is_no_strangers_to_hold(shared: Path) -> None:
    """The same in the shared /run/lock (no meshimp directory): a killed service's file,
    0644, was any user's to flock. Now 0640: the stranger cannot, and while the service
    holds it, a stranger's service is refused naming the holder (the kernel's word: it
    cannot open the file)."""
    holder = _Child(SERVICE, [SERVICE], hold_and_report)
    try:
        assert holder.what == "held", holder.said
        what, said = _once(STRANGER, [STRANGER], hold_and_report)
        assert what == "refused" and "\n" not in said, said
        assert f"pid {holder.proc.pid}" in said and "another controller holds" in said, said
    finally:
        holder.let_go()
    assert stat.S_IMODE(Path(holder.said).stat().st_mode) == 0o640
    what, said = _once(STRANGER, [STRANGER], functools.partial(_flock, path=holder.said))
    assert what == "refused", said


# -- a lock file another user planted in the shared sticky directory -----------------


@ROOT_ONLY
@pytest.mark.parametrize("mode", [0o666, 0o644])
def test_a_lock_file_another_user_planted_in_the_shared_directory_is_not_held(
    shared: Path, mode: int
) -> None:
    """A stranger creates the lock file before the service starts (0666: the service
    opened it to write; 0644: read-only), lets the service lock it, removes it (the
    sticky bit lets an entry's owner remove it), and the next service creates a new file
    and locks that one: two controllers on one bus. A lock file of a user but this one
    and root in a directory every user may write is refused, one line naming the file
    and its owner."""
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None
    what, _ = _once(STRANGER, [STRANGER], functools.partial(_plant, path=str(path), mode=mode))
    assert what == "done" and path.stat().st_uid == STRANGER
    first = _Child(SERVICE, [SERVICE], hold_and_report)
    try:
        if first.what == "held":  # the defect: its lock is the stranger's to remove
            removed = _once(STRANGER, [STRANGER], functools.partial(_remove, path=str(path)))
            assert removed[0] == "done", removed
            second = _Child(OPERATOR, [OPERATOR], hold_and_report)
            second.let_go()
            assert second.what != "held", "two controllers on one bus"
        assert first.what == "refused" and "\n" not in first.said, first.said
        assert str(path) in first.said and f"uid {STRANGER}" in first.said, first.said
    finally:
        first.let_go()


@ROOT_ONLY
def test_root_replaces_a_strangers_stale_lock_file_with_its_own(shared: Path) -> None:
    """Root's service found the stranger's file (a killed service's, or planted), took
    it, and the stranger could remove it under the held lock: the next service then held
    a new file. Root replaces it with a file of its own (removed once locked): then only
    root removes it, and the next service is refused naming root's pid."""
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None
    planted = _once(STRANGER, [STRANGER], functools.partial(_plant, path=str(path), mode=0o644))
    assert planted[0] == "done", planted
    with buslock.hold_bus(CAN0, "controller") as held:
        # (and the directory's group, not the planter's: red team helper-72, whose
        # users could open it and flock it once root's service was gone)
        assert held.path == path and (path.stat().st_uid, path.stat().st_gid) == (0, 0)
        what, said = _once(STRANGER, [STRANGER], functools.partial(_remove, path=str(path)))
        assert what == "refused" and said == "Operation not permitted", said
        what, said = _once(SERVICE, [SERVICE], hold_and_report)
        assert what == "refused" and f"pid {os.getpid()}" in said, said
    assert not path.exists()


@ROOT_ONLY
def test_a_lock_file_of_another_user_in_the_shared_directory_that_is_held_names_it(
    shared: Path,
) -> None:
    """Another user's service holding the bus is still that, not a planted file: the
    refusal names the holder's pid, whether this user can open the file or not; once it
    is gone (killed), its file is refused to other users, naming its owner (who may
    remove it while held), not taken."""
    holder = _Child(SERVICE, [SERVICE], hold_and_report)
    try:
        assert holder.what == "held", holder.said
        for uid, groups in ((OPERATOR, [OPERATOR, SERVICE]), (STRANGER, [STRANGER])):
            what, said = _once(uid, groups, hold_and_report)
            assert what == "refused" and f"pid {holder.proc.pid}" in said, said
    finally:
        holder.let_go()
    for uid, groups in ((OPERATOR, [OPERATOR, SERVICE]), (STRANGER, [STRANGER])):
        what, said = _once(uid, groups, hold_and_report)
        assert what == "refused" and "\n" not in said, said
        assert holder.said in said and f"uid {SERVICE}" in said, said
    what, said = _once(SERVICE, [SERVICE], hold_and_report)  # its owner's next service takes it
    assert what == "held" and said == holder.said, said


def _plant_and_keep(pipe: Connection, path: str) -> None:
    """A stranger's lock file, its descriptor kept open, then (told) its flock on it."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o640)
    pipe.send(("done", path))
    pipe.recv()
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        pipe.send(("refused", exc.strerror))
    else:
        pipe.send(("held", path))
    pipe.recv()
    os._exit(0)


@ROOT_ONLY
def test_a_planter_who_keeps_its_descriptor_cannot_hold_roots_lock(shared: Path) -> None:
    """Red team helper-73: root made a planted file its own (fchown), but the planter's
    descriptor, opened before, still flocked it once root's service was gone: root's next
    service was refused, "held" by the planter. Root no longer adopts another user's
    file: it removes it and locks a fresh one of its own, which that descriptor is not."""
    path = buslock.lock_path(CAN0, "controller")
    assert path is not None
    planter = _Child(STRANGER, [STRANGER], functools.partial(_plant_and_keep, path=str(path)))
    try:
        assert planter.what == "done", planter.said
        planted = path.stat().st_ino
        what, held = _once(0, [0], hold_and_report)  # root's service, then killed
        assert what == "held" and held == str(path), held
        assert path.stat().st_uid == 0 and path.stat().st_ino != planted, "adopted"
        planter.pipe.send("flock")
        assert planter.pipe.poll(60), "the planter said nothing"
        planter.pipe.recv()  # (held or not: its own removed file, no lock of the bus)
        with buslock.hold_bus(CAN0, "controller") as again:
            assert again.path == path
    finally:
        planter.pipe.send("go")
        planter.proc.join(30)
        if planter.proc.is_alive():
            planter.proc.kill()
