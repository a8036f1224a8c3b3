"""The preprocessing cache: hits on identical input, misses on any change."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from meshimp.geometry import SurfaceModel, cache
from tests.surfaces import sphere_cap


@pytest.fixture()
def mesh_file(tmp_path: Path) -> Path:
    V, F = sphere_cap(1.0, 0.5, 15)  # 1 m: still a plausible extent when read as cm
    p = tmp_path / "cap.obj"
    with open(p, "w") as fh:
        np.savetxt(fh, V, fmt="v %.17g %.17g %.17g")
        np.savetxt(fh, F + 1, fmt="f %d %d %d")
    return p


def _load(p: Path, d: Path, **kw: object) -> SurfaceModel:
    return SurfaceModel.from_file(p, cache_dir=d, **kw)  # type: ignore[arg-type]


def test_hit_gives_the_same_model(mesh_file: Path, tmp_path: Path) -> None:
    d = tmp_path / "c"
    cold, warm = _load(mesh_file, d), _load(mesh_file, d)
    assert cold.timings["cached"] == 0.0 and warm.timings["cached"] == 1.0
    for name in ("V", "F", "normals", "shape", "S", "grad_S"):
        assert np.array_equal(getattr(cold, name), getattr(warm, name))
    x = [0.1, -0.2, 1.1]
    assert cold.query(x).distance == warm.query(x).distance
    assert cold.kappa_max == warm.kappa_max and cold.distortion == warm.distortion


def test_changed_content_misses(mesh_file: Path, tmp_path: Path) -> None:
    d = tmp_path / "c"
    _load(mesh_file, d)
    lines = mesh_file.read_text().splitlines()
    first_v = next(i for i, line in enumerate(lines) if line.startswith("v "))
    x, y, z = (float(t) for t in lines[first_v].split()[1:])
    lines[first_v] = f"v {x + 1e-6!r} {y} {z}"
    mesh_file.write_text("\n".join(lines) + "\n")
    changed = _load(mesh_file, d)
    assert changed.timings["cached"] == 0.0


@pytest.mark.parametrize(
    "options", [{"parametrize": False}, {"repair_winding": False}, {"units": "cm"}]
)
def test_changed_options_miss(mesh_file: Path, tmp_path: Path, options: dict[str, object]) -> None:
    d = tmp_path / "c"
    _load(mesh_file, d)
    m = _load(mesh_file, d, **options)
    assert m.timings["cached"] == 0.0


def test_library_version_changes_the_key(monkeypatch: pytest.MonkeyPatch) -> None:
    before = cache.key([b"mesh"], {"a": 1})
    real = metadata.version
    monkeypatch.setattr(
        cache.metadata, "version", lambda lib: "0.0.0" if lib == "libigl" else real(lib)
    )
    assert cache.key([b"mesh"], {"a": 1}) != before


def test_the_key_covers_every_module_a_cached_surface_is_made_with(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A hit skips reading the file too, so the code that reads it (geometry/io.py: the
    weld, the face limit) is part of what an entry is: every geometry module
    SurfaceModel.from_file imports, directly or through another, is in the key."""
    import ast

    here = Path(cache.__file__).resolve().parent

    def imports(name: str) -> set[str]:
        found = set()
        for node in ast.walk(ast.parse((here / name).read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "meshimp.geometry":
                found |= {f"{a.name}.py" for a in node.names}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                "meshimp.geometry."
            ):
                found.add(f"{node.module.rsplit('.', 1)[1]}.py")  # type: ignore[union-attr]
        return {f for f in found if (here / f).is_file()}

    used, todo = set(), ["surface.py"]
    while todo:
        name = todo.pop()
        if name not in used:
            used.add(name)
            todo.extend(imports(name))
    assert "io.py" in used  # (the walk finds what it must)
    read = []
    real = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda p: read.append(p.name) or real(p))
    cache.key([b"mesh"], {})
    assert used <= set(read), sorted(used - set(read))


def test_a_file_replaced_while_it_is_loaded_does_not_poison_its_entry(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The file is replaced by another mesh while from_file loads it (after the key's
    read): A's bytes, A again afterwards, must never be served B's surface (the key and
    the surface come from one read of the file)."""
    from meshimp.geometry import io

    a, b = tmp_path / "a.obj", tmp_path / "b.obj"
    for path, (V, F) in ((a, sphere_cap(0.1, 0.6, 12)), (b, sphere_cap(0.3, 0.3, 12))):
        with open(path, "w") as fh:
            np.savetxt(fh, V, fmt="v %.17g %.17g %.17g")
            np.savetxt(fh, F + 1, fmt="f %d %d %d")
    scan, original = tmp_path / "scan.obj", a.read_bytes()
    scan.write_bytes(original)
    real = io.read_bytes

    def swapping(path: Path) -> bytes:  # the other user's swap, right after a read
        data = real(path)
        path.write_bytes(b.read_bytes())
        return data

    monkeypatch.setattr(io, "read_bytes", swapping)
    import meshimp.geometry.surface as surface

    monkeypatch.setattr(surface, "read_bytes", swapping)
    first = _load(scan, tmp_path / "c")
    monkeypatch.undo()
    scan.write_bytes(original)
    again = _load(scan, tmp_path / "c")
    truth = SurfaceModel.from_file(a, use_cache=False)
    assert first.r_min == pytest.approx(truth.r_min) and again.r_min == pytest.approx(truth.r_min)
    np.testing.assert_array_equal(again.V, truth.V)


def test_a_mesh_name_replaced_by_a_fifo_after_its_check_is_refused_not_waited_on(
    mesh_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """checked_path saw a regular file; by the read the name is a FIFO no one writes:
    one clear error, not a load that waits for ever."""
    import threading

    from meshimp.geometry import io
    from meshimp.geometry.errors import MeshError

    real = io.checked_path

    def then_a_fifo(path: str | Path) -> Path:
        p = real(path)
        os.unlink(p)
        os.mkfifo(p)
        return p

    monkeypatch.setattr(io, "checked_path", then_a_fifo)
    import meshimp.geometry.surface as surface

    monkeypatch.setattr(surface, "checked_path", then_a_fifo)
    said: list[str] = []

    def load() -> None:
        try:
            SurfaceModel.from_file(mesh_file, use_cache=False)
        except MeshError as exc:
            said.append(str(exc))

    thread = threading.Thread(target=load, daemon=True)
    thread.start()
    thread.join(30)
    if thread.is_alive():  # (unblock it: a writer's open ends the reader's wait)
        os.close(os.open(mesh_file, os.O_WRONLY | os.O_NONBLOCK))
    assert not thread.is_alive() and said and "a FIFO, not a regular file" in said[0], said


def test_corrupt_entry_is_recomputed(mesh_file: Path, tmp_path: Path) -> None:
    d = tmp_path / "c"
    _load(mesh_file, d)
    (entry,) = d.glob("*.npz")
    entry.write_bytes(b"not an npz")
    m = _load(mesh_file, d)
    assert m.timings["cached"] == 0.0
    assert _load(mesh_file, d).timings["cached"] == 1.0  # rewritten


def test_unwritable_cache_still_loads(mesh_file: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    m = _load(mesh_file, blocker / "sub")  # cannot mkdir below a file
    assert m.timings["cached"] == 0.0


STRANGER = 65534  # nobody: another local user (the tests run as root)
FIELDS = ("V", "F", "normals", "shape", "S", "grad_S")


def _forged_entry(mesh_file: Path, tmp_path: Path) -> tuple[str, dict[str, np.ndarray]]:
    """The entry name ``mesh_file``'s model caches under (computable by anyone) and a
    stranger's arrays for it: the same, the surface moved 1 m."""
    d = tmp_path / "real"
    _load(mesh_file, d)
    (entry,) = d.glob("*.npz")
    arrays = cache.load(d, entry.stem)
    assert arrays is not None
    arrays["V"] = arrays["V"] + 1.0
    return entry.name, arrays


def _write(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return path


def _directory(where: Path, owner: int, mode: int) -> Path:
    where.mkdir()
    os.chown(where, owner, owner)
    os.chmod(where, mode)  # (after mkdir: the umask would clear the world's bits)
    return where


def _world_writable(tmp_path: Path) -> Path:
    return _directory(tmp_path / "shared", 0, 0o777)


def _sticky(tmp_path: Path) -> Path:  # /tmp itself as the cache directory
    return _directory(tmp_path / "tmp", 0, 0o1777)


def _strangers(tmp_path: Path) -> Path:
    return _directory(tmp_path / "theirs", STRANGER, 0o755)


def _through_a_strangers_symlink(tmp_path: Path) -> Path:
    """A private directory, reached through another user's symlink in /tmp."""
    target = _directory(tmp_path / "target", 0, 0o700)
    link = _directory(tmp_path / "tmp", 0, 0o1777) / "cache"
    link.symlink_to(target)
    os.lchown(link, STRANGER, STRANGER)
    return link


@pytest.mark.parametrize(
    "hostile",
    [_world_writable, _sticky, _strangers, _through_a_strangers_symlink],
    ids=["world-writable", "sticky-tmp-itself", "a-strangers", "via-a-strangers-symlink"],
)
def test_a_cache_directory_others_control_is_not_used_and_says_so_once(
    mesh_file: Path,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    hostile: Callable[[Path], Path],
) -> None:
    """MESHIMP_CACHE_DIR where another user can write (or chose it): a planted entry,
    named by the digest anyone computes, is never the geometry the controller uses;
    nothing is read or stored there (ssh's StrictModes), one warning names why."""
    name, forged = _forged_entry(mesh_file, tmp_path)
    d = hostile(tmp_path)
    _write(d / name, forged)
    before = sorted(os.listdir(d))
    fresh = _load(mesh_file, tmp_path / "unused", use_cache=False)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="meshimp.geometry"):
        first, second = _load(mesh_file, d), _load(mesh_file, d)
    for m in (first, second):
        assert m.timings["cached"] == 0.0
        for field in FIELDS:
            assert np.array_equal(getattr(m, field), getattr(fresh, field)), field
    assert sorted(os.listdir(d)) == before  # nothing stored there
    lines = [r.getMessage() for r in caplog.records if str(d) in r.getMessage()]
    assert len(lines) == 1 and "not used" in lines[0], caplog.text
    assert "\n" not in lines[0]


def _entry_of_a_stranger(entry: Path, forged: dict[str, np.ndarray]) -> None:
    os.chown(_write(entry, forged), STRANGER, STRANGER)


def _entry_writable_by_others(entry: Path, forged: dict[str, np.ndarray]) -> None:
    os.chmod(_write(entry, forged), 0o666)


def _symlink_entry(entry: Path, forged: dict[str, np.ndarray]) -> None:
    entry.symlink_to(_write(entry.parent.parent / "forged.npz", forged))


@pytest.mark.parametrize(
    "plant",
    [_entry_of_a_stranger, _entry_writable_by_others, _symlink_entry],
    ids=["a-strangers-entry", "writable-by-others", "a-symlink"],
)
def test_a_planted_entry_in_a_private_cache_is_not_loaded_and_is_replaced(
    mesh_file: Path,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    plant: Callable[[Path, dict[str, np.ndarray]], None],
) -> None:
    name, forged = _forged_entry(mesh_file, tmp_path)
    d = _directory(tmp_path / "mine", 0, 0o700)
    plant(d / name, forged)
    fresh = _load(mesh_file, tmp_path / "unused", use_cache=False)
    with caplog.at_level(logging.WARNING, logger="meshimp.geometry"):
        first = _load(mesh_file, d)
    assert first.timings["cached"] == 0.0
    for field in FIELDS:
        assert np.array_equal(getattr(first, field), getattr(fresh, field)), field
    assert f"ignoring cache entry {d / name}" in caplog.text
    entry = os.lstat(d / name)  # the planted one replaced by ours
    assert entry.st_uid == os.geteuid() and entry.st_mode & 0o022 == 0
    assert _load(mesh_file, d).timings["cached"] == 1.0


def test_a_private_cache_in_tmp_hits(mesh_file: Path, tmp_path: Path) -> None:
    """The cache made beneath /tmp (its own directory, made private) is used."""
    d = _sticky(tmp_path) / "meshimp" / "cache"
    old = os.umask(0o002)  # (a umask that makes group-writable files)
    try:
        assert _load(mesh_file, d).timings["cached"] == 0.0
    finally:
        os.umask(old)
    assert os.stat(d).st_mode & 0o022 == 0
    assert _load(mesh_file, d).timings["cached"] == 1.0


def test_the_cache_directory_is_not_made_through_a_strangers_symlink(
    mesh_file: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A missing MESHIMP_CACHE_DIR below another user's symlink in /tmp: not made
    where their link points, nothing stored there."""
    link = _through_a_strangers_symlink(tmp_path)
    with caplog.at_level(logging.WARNING, logger="meshimp.geometry"):
        assert _load(mesh_file, link / "sub" / "cache").timings["cached"] == 0.0
    assert os.listdir(tmp_path / "target") == []
    assert f"symlink {link}" in caplog.text


# --- the directories above the cache (ssh's StrictModes checks every one up to /) ---

OTHERS = 65534  # nogroup: the primary group of nobody, a member other than this user


def private_group() -> int | None:
    """This user's primary group if no one else is in it (read from the user and group
    databases here, not by the code under test), else None."""
    import grp
    import pwd

    me = pwd.getpwuid(os.geteuid())
    others = [p for p in pwd.getpwall() if p.pw_gid == me.pw_gid and p.pw_uid != me.pw_uid]
    if others or set(grp.getgrgid(me.pw_gid).gr_mem) - {me.pw_name}:
        return None
    return me.pw_gid


def _above_world_writable(tmp_path: Path) -> tuple[Path, Path]:
    shared = _directory(tmp_path / "shared", 0, 0o777)
    return shared, shared / "meshimp"


def _above_a_strangers(tmp_path: Path) -> tuple[Path, Path]:
    """two levels up: their home, our directory in it"""
    home = _directory(tmp_path / "home", STRANGER, 0o755)
    return home, _directory(home / "ours", 0, 0o755) / "meshimp"


def _above_a_shared_group(tmp_path: Path) -> tuple[Path, Path]:
    shared = _directory(tmp_path / "group", 0, 0o775)
    os.chown(shared, 0, OTHERS)
    return shared, shared / "meshimp"


def _through_our_link_in_a_world_writable(tmp_path: Path) -> tuple[Path, Path]:
    """our own symlink, in a directory others can write: they can point it elsewhere"""
    target = _directory(tmp_path / "target", 0, 0o755)
    shared = _directory(tmp_path / "shared", 0, 0o777)
    (shared / "link").symlink_to(target)
    return shared, shared / "link" / "meshimp"


def _to_a_target_below_a_world_writable(tmp_path: Path) -> tuple[Path, Path]:
    """our own symlink in a private directory, to a place beneath a shared one"""
    shared = _directory(tmp_path / "shared", 0, 0o777)
    target = _directory(shared / "target", 0, 0o755)
    private = _directory(tmp_path / "private", 0, 0o755)
    (private / "link").symlink_to(target)
    return shared, private / "link" / "meshimp"


ABOVE = [
    _above_world_writable,
    _above_a_strangers,
    _above_a_shared_group,
    _through_our_link_in_a_world_writable,
    _to_a_target_below_a_world_writable,
]


@pytest.mark.parametrize(
    "hostile",
    ABOVE,
    ids=["world-writable", "a-strangers", "group-writable", "link-in-shared", "link-to-shared"],
)
def test_a_cache_below_a_directory_others_can_change_is_not_used(
    mesh_file: Path,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    hostile: Callable[[Path], tuple[Path, Path]],
) -> None:
    """The cache directory is ours and private, but a directory above it is not: its
    owner or writers can rename the cache away and put theirs (or a symlink to theirs)
    in its place. The cache is not used, nothing made or stored, one warning naming the
    directory that is not safe."""
    offending, d = hostile(tmp_path)
    made = d.exists()
    with caplog.at_level(logging.WARNING, logger="meshimp.geometry"):
        first, second = _load(mesh_file, d), _load(mesh_file, d)
    assert first.timings["cached"] == 0.0 and second.timings["cached"] == 0.0
    assert d.exists() == made  # not made there either
    lines = [r.getMessage() for r in caplog.records if "not used" in r.getMessage()]
    assert len(lines) == 1 and f"{offending} " in lines[0] and "\n" not in lines[0], lines


def test_a_cache_below_a_sticky_directory_or_a_private_group_is_used(
    mesh_file: Path, tmp_path: Path
) -> None:
    """/tmp above the cache is fine (no one else can rename our entry in it), and so is
    a group-writable directory whose group has no member but this user (a user private
    group, as Debian's ssh accepts)."""
    gid = private_group()
    if gid is None:
        pytest.skip(f"uid {os.geteuid()}'s group has other members on this machine")
    private = _directory(tmp_path / "private-group", os.geteuid(), 0o775)
    os.chown(private, os.geteuid(), gid)
    for d in (_sticky(tmp_path) / "meshimp", private / "meshimp"):
        assert _load(mesh_file, d).timings["cached"] == 0.0
        assert _load(mesh_file, d).timings["cached"] == 1.0
