"""A hostile local user against root's output files. With ``fs.protected_symlinks = 0``
(as on this machine) the kernel follows any symlink, so a user who plants
``/tmp/x -> /etc/something`` before root runs ``meshimp ... --out /tmp/x`` had root
write ``/etc/something``. Every output option refuses what the kernel's
protected_symlinks rule refuses (a symlink in a sticky world-writable directory, owned
by neither the caller nor that directory's owner), an output file is never a symlink,
and the writers open without following one at the name (a symlink planted after the
check fails the open instead of being written through)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.test_user_errors import _meshimp, _one_clear_line, _outputs

STRANGER = 65534  # nobody: neither the caller (root here) nor the sticky directory's owner
KEPT = "root's own, not yours\n"


def _sticky(where: Path, owner: int = 0, mode: int = 0o1777) -> Path:
    """A shared directory like /tmp (mode 1777 unless told)."""
    where.mkdir()
    os.chown(where, owner, owner)
    os.chmod(where, mode)  # (after mkdir: the umask would clear the world's bits)
    return where


def _plant(link: Path, target: Path, owner: int = STRANGER) -> Path:
    link.symlink_to(target)
    os.lchown(link, owner, owner)
    return link


@pytest.fixture
def victim(tmp_path: Path) -> Path:
    """A file outside the shared directory, the planted symlinks' target."""
    target = tmp_path / "etc" / "something"
    target.parent.mkdir()
    target.write_text(KEPT)
    return target


# every command line that writes a path the user names (test_user_errors' list, and
# experiment, which shares the check of demo's --out)
OUTPUTS = [*_outputs("x"), (["experiment", "III-B3", "--out", "x", "--seconds", "3.5"], "--out")]


@pytest.mark.parametrize("case", range(len(OUTPUTS)), ids=[f"{a[0]}{o}" for a, o in OUTPUTS])
def test_a_strangers_symlink_in_a_sticky_directory_is_refused_and_nothing_written(
    tmp_path: Path, victim: Path, case: int
) -> None:
    """A user planted the output's name in /tmp pointing into /etc: one line naming the
    option and the path, exit 2, the target as it was (and no directory made through
    it)."""
    argv, option = OUTPUTS[case]
    argv = list(argv)
    i = argv.index(option) + 1
    directory = argv[0] in ("soak", "demo", "experiment")
    name = "out" if directory else "out" + Path(argv[i]).suffix
    target = victim.parent if directory else victim
    link = _plant(_sticky(tmp_path / "shared") / name, target)
    argv[i] = str(link)
    out = _meshimp(*argv)
    _one_clear_line(out, f"meshimp {argv[0]}", f"{option} {link}", "symlink", str(STRANGER))
    assert victim.read_text() == KEPT
    assert sorted(victim.parent.iterdir()) == [victim]


def test_a_strangers_symlink_higher_up_the_path_is_refused_too(
    tmp_path: Path, victim: Path
) -> None:
    """The planted symlink is a directory of the path (/tmp/d -> /etc, --out
    /tmp/d/something): each component is checked, not only the last."""
    link = _plant(_sticky(tmp_path / "shared") / "d", victim.parent)
    out = _meshimp("config", "schema", "--out", str(link / victim.name))
    _one_clear_line(out, "--out", str(link / victim.name), f"symlink {link}")
    assert victim.read_text() == KEPT


def test_a_chain_is_followed_to_the_strangers_link(tmp_path: Path, victim: Path) -> None:
    """Root's own relative symlink in /tmp leading to the stranger's: the stranger's is
    named (the walk follows each link's target, as the kernel does)."""
    shared = _sticky(tmp_path / "shared")
    theirs = _plant(shared / "theirs", victim.parent)
    _plant(shared / "mine", Path("theirs"), owner=0)
    out = _meshimp("config", "schema", "--out", str(shared / "mine" / "new.json"))
    _one_clear_line(out, "--out", f"symlink {theirs}")
    assert sorted(victim.parent.iterdir()) == [victim]


def _refusal(path: Path, directory: bool = False) -> str | None:
    from meshimp.cli import args as args_

    return args_.unwritable(path, directory=directory)


@pytest.mark.parametrize(
    ("mode", "dir_owner", "link_owner", "refused"),
    [
        (0o1777, 0, STRANGER, True),  # /tmp and a stranger's link: the attack
        (0o1777, 0, 0, False),  # the caller's own link
        (0o1777, STRANGER, STRANGER, False),  # the directory's owner's link
        (0o1775, 0, STRANGER, False),  # sticky, not world-writable: the owner chose
        (0o0777, 0, STRANGER, False),  # world-writable, not sticky: the kernel follows too
    ],
)
def test_the_rule_is_the_kernels_protected_symlinks(
    tmp_path: Path, mode: int, dir_owner: int, link_owner: int, refused: bool
) -> None:
    """Refused exactly where fs.protected_symlinks = 1 would refuse to follow: in a
    sticky world-writable directory, owned by neither the follower nor the directory's
    owner. A directory output through an allowed link is made where it points, unless
    another user can change the directory the link is in (io.exposed, which the one
    writer holds to: a stranger's directory, or one world-writable and not sticky)."""
    from meshimp.geometry.io import exposed

    where = tmp_path / "elsewhere"
    where.mkdir()
    link = _plant(_sticky(tmp_path / "shared", dir_owner, mode) / "d", where, link_owner)
    why = _refusal(link / "x.json")
    assert (why is not None and f"symlink {link}" in why) == refused, why
    unsafe = refused or exposed(link) is not None
    assert unsafe == (dir_owner == STRANGER or mode & 0o1002 == 0o0002 or refused)
    assert (_refusal(link / "made", directory=True) is not None) == unsafe
    assert (where / "made").is_dir() != unsafe


def test_an_output_file_that_is_a_symlink_is_refused_even_the_callers_own(
    tmp_path: Path, victim: Path
) -> None:
    """The writers do not follow a symlink at the name, so the check says so first (not
    a failed open at the end of a long run): a dangling one too, which would create
    what it names."""
    for target in (victim, tmp_path / "made_by_the_link"):
        link = tmp_path / "link.json"
        link.unlink(missing_ok=True)
        link.symlink_to(target)
        out = _meshimp("config", "schema", "--out", str(link))
        _one_clear_line(out, f"--out {link}", "a symlink")
    assert victim.read_text() == KEPT and not (tmp_path / "made_by_the_link").exists()


def test_normal_outputs_are_still_written(tmp_path: Path) -> None:
    """Through a directory symlink of one's own, and a file that is there already."""
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "mine").symlink_to(real)
    old = real / "schema.json"
    old.write_text("yesterday's")
    for path in (tmp_path / "mine" / "schema.json", tmp_path / "new.json"):
        out = _meshimp("config", "schema", "--out", str(path))
        assert out.returncode == 0, out.stderr
        assert path.read_text().startswith("{")


# --- the race: the name becomes a symlink after the check passed ---


def test_the_one_writer_does_not_follow_a_symlink_planted_after_the_check(
    tmp_path: Path, victim: Path
) -> None:
    from meshimp.geometry.io import create

    link = _plant(_sticky(tmp_path / "shared") / "x", victim)
    dangling = _plant(tmp_path / "shared" / "y", victim.parent / "new")
    for path in (link, dangling):
        for mode in ("w", "wb", "a+b", "x"):
            with pytest.raises(OSError, match="symlink"):
                create(path, mode)
    assert victim.read_text() == KEPT
    assert sorted(victim.parent.iterdir()) == [victim]


def test_the_one_writer_refuses_a_fifo_planted_after_the_check(tmp_path: Path) -> None:
    """(opened for writing, a FIFO without a reader blocks for ever)"""
    from meshimp.geometry.io import create

    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(OSError, match="not a regular file"):
        create(tmp_path / "fifo")


def test_a_command_whose_check_was_raced_does_not_write_through(
    tmp_path: Path,
    victim: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The check passed (the name was free); the symlink appeared before the write: the
    command's own write fails in one line, the target as it was."""
    from meshimp.cli import args as args_
    from meshimp.cli import main

    link = _plant(_sticky(tmp_path / "shared") / "x.json", victim)
    monkeypatch.setattr(args_, "unwritable", lambda path, directory=False: None)
    assert main(["config", "schema", "--out", str(link)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--out {link}" in err and "symlink" in err, err
    assert victim.read_text() == KEPT


@pytest.mark.parametrize("suffix", [".jsonl", ".rrd"])
def test_the_telemetry_sinks_do_not_write_through_a_planted_symlink(
    tmp_path: Path, victim: Path, suffix: str
) -> None:
    from meshimp.bridge.telemetry_writer import open_sink
    from tests.test_telemetry import _scene

    link = _plant(_sticky(tmp_path / "shared") / f"t{suffix}", victim)
    with pytest.raises(OSError, match="symlink"):
        open_sink(str(link), _scene())
    assert victim.read_text() == KEPT


def test_the_plots_and_files_in_an_output_directory_do_not_follow_a_planted_symlink(
    tmp_path: Path, victim: Path
) -> None:
    """The directory is the user's own (say, shared with a stranger who can write in
    it): a plot's name made a symlink is not written through."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from meshimp.demo import save_figure

    out = tmp_path / "out"
    out.mkdir()
    (out / "trajectory.png").symlink_to(victim)
    fig = plt.figure()
    try:
        with pytest.raises(OSError, match="symlink"):
            save_figure(fig, out / "trajectory.png")
    finally:
        plt.close(fig)
    assert victim.read_text() == KEPT


def test_ctl_uses_the_one_check(tmp_path: Path) -> None:
    """meshimp ctl's --out refusals are unwritable's (no copy of its checks)."""
    from meshimp.cli import ctl

    (tmp_path / "dir").mkdir()
    for name in ("dir", "missing/t.csv"):
        why = ctl._touch_file_refusal(tmp_path / name)
        assert why == f"--out {tmp_path / name}: {_refusal(tmp_path / name)}"


def test_the_geometry_cache_does_not_write_through_a_planted_symlink(
    tmp_path: Path, victim: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A cache directory shared with others (MESHIMP_CACHE_DIR in /tmp): the entry's
    temporary name is predictable, and a symlink there is not written through (the
    directory is not used at all: geometry.cache trusts only a private one)."""
    import numpy as np

    from meshimp.geometry import cache

    shared = _sticky(tmp_path / "cache")
    _plant(shared / f".d.{os.getpid()}.tmp.npz", victim)
    cache.store(shared, "d", {"x": np.zeros(3)})
    assert victim.read_text() == KEPT
    assert f"geometry cache {shared} not used" in caplog.text


def test_the_one_writer_does_not_follow_a_directory_swapped_for_a_strangers_symlink(
    tmp_path: Path, victim: Path
) -> None:
    """--out /tmp/d/x checked while /tmp/d was a directory; then its owner, another
    user, renamed it and planted /tmp/d -> /etc: the file is not made in /etc."""
    from meshimp.geometry.io import create

    link = _plant(_sticky(tmp_path / "shared") / "d", victim.parent)
    for name in (victim.name, "new"):
        with pytest.raises(OSError, match=f"symlink {link}"):
            create(link / name)
    assert victim.read_text() == KEPT
    assert sorted(victim.parent.iterdir()) == [victim]


# --- red team: a stranger's regular file at the name (the protected_regular rule) ---


def _stranger_file(shared: Path, name: str, link_to: Path | None = None) -> Path:
    """A stranger's file planted at ``name`` in a sticky world-writable directory: their
    own new one, or a hard link to ``link_to`` (fs.protected_hardlinks lets them link a
    file they own)."""
    planted = shared / name
    if link_to is None:
        planted.write_text(KEPT)
    else:
        os.link(link_to, planted)
    os.chown(planted, STRANGER, STRANGER)
    os.chmod(planted, 0o666)
    return planted


def test_a_strangers_file_at_the_name_in_a_sticky_directory_is_refused_before_the_run(
    tmp_path: Path, victim: Path
) -> None:
    """A stranger pre-made /tmp/x.json (readable and writable by them): root's output
    written into it stays theirs to read and alter, and where fs.protected_regular = 1
    (most distributions) root's open fails, at the end of the run. Refused up front, in
    one line, the file as it was."""
    os.chown(victim, STRANGER, STRANGER)
    shared = _sticky(tmp_path / "shared")
    for planted in (_stranger_file(shared, "x.json"), _stranger_file(shared, "y.json", victim)):
        out = _meshimp("config", "schema", "--out", str(planted))
        _one_clear_line(out, f"--out {planted}", str(STRANGER))
        assert planted.read_text() == KEPT


def test_the_one_writer_neither_truncates_nor_writes_a_strangers_file_in_a_sticky_directory(
    tmp_path: Path, victim: Path
) -> None:
    """Planted after the check: a hard link to the stranger's file is not truncated by
    the open ("w"), nor appended to; the caller's own file there is written as before."""
    from meshimp.geometry.io import create

    os.chown(victim, STRANGER, STRANGER)
    shared = _sticky(tmp_path / "shared")
    planted = _stranger_file(shared, "x.json", victim)
    for mode in ("w", "wb", "a", "a+b"):
        with pytest.raises(OSError, match=str(STRANGER)):
            create(planted, mode)
    assert victim.read_text() == KEPT
    with create(shared / "mine.json") as f:
        f.write("ok")
    assert (shared / "mine.json").read_text() == "ok"


@pytest.mark.parametrize("case", range(len(OUTPUTS)), ids=[f"{a[0]}{o}" for a, o in OUTPUTS])
def test_a_path_with_a_newline_is_one_line_of_error(tmp_path: Path, case: int) -> None:
    """An output path holding a newline (or another control character) below a file,
    so that it cannot be made: the error is one line, the path shown escaped (its
    repr), exit 2 (red team: ``config schema --out $'/tmp/x\\n/y.json'``)."""
    argv, option = OUTPUTS[case]
    argv = list(argv)
    i = argv.index(option) + 1
    (tmp_path / "x\n").write_text(KEPT)  # (not a directory: nothing can be made below)
    path = tmp_path / "x\n" / ("o\tut" + Path(argv[i]).suffix)
    argv[i] = str(path)
    _one_clear_line(_meshimp(*argv), f"meshimp {argv[0]}", f"{option} {str(path)!r}")


# --- red team: a directory another user can write, not sticky (nothing the kernel protects) ---

OTHERS = 65534  # nogroup: the primary group of nobody, a member other than the caller


def _shared(where: Path, owner: int = 0, group: int = 0, mode: int = 0o777) -> Path:
    where.mkdir()
    os.chown(where, owner, group)
    os.chmod(where, mode)
    return where


UNSAFE = [
    (0, 0, 0o777, "every user"),  # world-writable, not sticky
    (0, OTHERS, 0o775, f"group {OTHERS}"),  # a group with a member besides the caller
    (STRANGER, STRANGER, 0o755, f"uid {STRANGER}"),  # another user's own directory
    (STRANGER, STRANGER, 0o1777, f"uid {STRANGER}"),  # sticky does not bind its owner
]


@pytest.mark.parametrize(("owner", "group", "mode", "who"), UNSAFE)
def test_the_one_writer_refuses_a_directory_another_user_can_change(
    tmp_path: Path, victim: Path, owner: int, group: int, mode: int, who: str
) -> None:
    """There the other user swaps the entries between the check and the open: a hard
    link to root's file at the name (made as root here; fs.protected_hardlinks = 0 lets
    a user do it) would be truncated, a directory swapped for their symlink written in.
    Refused in one line naming the directory and who can write it; nothing written."""
    from meshimp.geometry.io import create

    shared = _shared(tmp_path / "shared", owner, group, mode)
    os.link(victim, shared / "x.json")
    _plant(shared / "d", victim.parent)
    for path in (shared / "x.json", shared / "d" / "new", shared / "y.json"):
        with pytest.raises(OSError) as refused:
            create(path)
        why = str(refused.value)
        assert f"{shared} " in why and who in why and "\n" not in why, why
    assert victim.read_text() == KEPT
    assert sorted(victim.parent.iterdir()) == [victim]
    assert not (shared / "y.json").exists()


def test_the_one_writer_refuses_a_directory_below_one_another_user_can_change(
    tmp_path: Path, victim: Path
) -> None:
    """Our private directory, in one others can write: they rename it away and put
    their symlink in its place (the rule holds for every directory up to /)."""
    from meshimp.geometry.io import create

    shared = _shared(tmp_path / "shared")
    mine = _shared(shared / "mine", mode=0o755)
    with pytest.raises(OSError, match=f"{shared} .*every user"):
        create(mine / "x.json")
    assert not (mine / "x.json").exists()


def test_a_command_writing_into_a_directory_another_user_can_write_says_so_in_one_line(
    tmp_path: Path,
) -> None:
    shared = _shared(tmp_path / "shared")
    out = _meshimp("config", "schema", "--out", str(shared / "x.json"))
    _one_clear_line(out, f"--out {shared / 'x.json'}", f"{shared} ", "every user")
    assert not (shared / "x.json").exists()


def test_the_one_writer_still_writes_in_root_s_sticky_and_own_directories(
    tmp_path: Path,
) -> None:
    """Root's /tmp (sticky), a directory of ours, one of root's read-only to us and a
    group-writable one whose group has only us (a user private group) are fine."""
    from meshimp.geometry.io import create
    from tests.test_cache import private_group

    places = [_sticky(tmp_path / "tmp"), _shared(tmp_path / "mine", os.geteuid(), mode=0o755)]
    gid = private_group()
    if gid is not None:
        places.append(_shared(tmp_path / "upg", os.geteuid(), gid, 0o775))
    for where in places:
        with create(where / "x.json") as f:
            f.write("ok")
        assert (where / "x.json").read_text() == "ok"


def test_the_one_writer_refuses_a_strangers_file_in_a_sticky_group_shared_directory(
    tmp_path: Path, victim: Path
) -> None:
    """Sticky but writable by a group with other members (1775, as fs.protected_regular
    = 2 covers): a member's file at the name is theirs to read and alter, as in /tmp."""
    from meshimp.geometry.io import create

    os.chown(victim, STRANGER, STRANGER)
    shared = _shared(tmp_path / "shared", 0, OTHERS, 0o1775)
    planted = _stranger_file(shared, "x.json", victim)
    for mode in ("w", "a"):
        with pytest.raises(OSError, match=f"uid {STRANGER}, in {shared}, which group {OTHERS}"):
            create(planted, mode)
    assert victim.read_text() == KEPT


def test_the_one_writer_refuses_a_hard_link_to_roots_file_in_a_sticky_directory(
    tmp_path: Path, victim: Path
) -> None:
    """Where fs.protected_hardlinks = 0 a user can link root's own file (owned by root,
    so no stranger's) into /tmp at the output's name: not truncated nor appended to.
    A file of ours with one name there is written as before."""
    from meshimp.geometry.io import create

    shared = _sticky(tmp_path / "shared")
    os.link(victim, shared / "x.json")
    for mode in ("w", "a"):
        with pytest.raises(OSError, match="hard link"):
            create(shared / "x.json", mode)
    assert victim.read_text() == KEPT
    (shared / "mine.json").write_text("old")
    with create(shared / "mine.json") as f:
        f.write("ok")
    assert (shared / "mine.json").read_text() == "ok"
