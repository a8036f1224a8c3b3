"""The compiled-kernel cache: one directory per version of the kernel sources."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from meshimp.geometry.kernel_cache import source_digest

ROOT = Path(__file__).resolve().parent.parent


def _copy_sources(dst: Path) -> None:
    for package in ("geometry", "control"):
        (dst / package).mkdir(parents=True)
        for path in (ROOT / package).glob("*.py"):
            shutil.copy(path, dst / package / path.name)


def test_the_digest_follows_the_kernel_sources_only(tmp_path: Path) -> None:
    """A change in a callee's module (the projection, inlined into the control step)
    must give a new directory; a change in a module without kernels must not."""
    _copy_sources(tmp_path)
    original = source_digest(tmp_path)
    assert original == source_digest(ROOT)
    errors = tmp_path / "geometry" / "errors.py"
    errors.write_text(errors.read_text() + "\n# no kernels here\n")
    assert source_digest(tmp_path) == original
    query = tmp_path / "geometry" / "query.py"
    query.write_text(query.read_text() + "\n# a changed kernel module\n")
    assert source_digest(tmp_path) != original


def _import_kernels(cache: Path) -> subprocess.CompletedProcess[str]:
    code = (
        "import numba, control.law, bridge.protocol\n"
        "from geometry import kernel_cache\n"
        "print(kernel_cache.CACHE_DIR, numba.config.CACHE_DIR, sep='\\n')\n"
    )
    env = {**os.environ, "MESHIMP_CACHE_DIR": str(cache)}
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )


def test_kernels_are_cached_in_the_directory_of_this_version(tmp_path: Path) -> None:
    run = _import_kernels(tmp_path)
    assert run.returncode == 0, run.stderr
    expected = tmp_path / "numba" / source_digest()
    ours, numbas = run.stdout.split()
    assert Path(ours) == expected and Path(numbas) == expected
    # the kernels compiled at import (explicit signatures) were written there
    names = {p.name.split("-")[0] for p in expected.rglob("*.nbi")}
    assert {"law.finite_state", "protocol._unpack_state", "protocol._pack_torque"} <= names


def test_an_unwritable_cache_leaves_numba_its_default_with_a_warning(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    run = _import_kernels(blocker / "cache")  # under a regular file: mkdir fails, even as root
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[0] == "None"
    assert "kernel cache" in run.stderr and "not used" in run.stderr


def test_a_read_only_install_without_a_home_caches_in_the_service_cache_dir(
    tmp_path: Path,
) -> None:
    """The deployed service (deploy/meshimp.service): the install tree is read-only and
    the home (/opt/meshimp) too, so numba finds no place to cache a kernel and refuses to
    import it; the unit's MESHIMP_CACHE_DIR (/var/cache/meshimp) is that place. As root,
    which ignores permission bits, a read-only place is a path under a regular file."""
    # laid out as the wheel installs it: meshimp/ with the rooms beneath it
    tree = tmp_path / "opt"
    (tree / "meshimp").mkdir(parents=True)
    shutil.copy(ROOT / "meshimp" / "__init__.py", tree / "meshimp" / "__init__.py")
    for package in ("geometry", "control", "bridge", "config"):
        shutil.copytree(
            ROOT / package, tree / "meshimp" / package, ignore=shutil.ignore_patterns("__pycache__")
        )
        (tree / "meshimp" / package / "__pycache__").write_text("")  # no cache beside the sources
    home = tmp_path / "home"
    home.write_text("")  # no cache in the home either
    env = {**os.environ, "PYTHONPATH": str(tree), "HOME": str(home)}
    env["XDG_CACHE_HOME"] = str(home / "cache")
    code = (
        "import meshimp.bridge.protocol, meshimp.control.law, meshimp.geometry as g; "
        "print(g.__file__)"
    )

    def run(cache: Path) -> subprocess.CompletedProcess[str]:
        env["MESHIMP_CACHE_DIR"] = str(cache)
        cmd = [sys.executable, "-c", code]
        # (cwd: `python -c` puts the working directory before PYTHONPATH)
        return subprocess.run(
            cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600
        )

    refused = run(home / "meshimp")
    assert refused.returncode != 0 and "no locator available" in refused.stderr
    service = run(tmp_path / "var-cache")
    assert service.returncode == 0, service.stderr
    assert service.stdout.strip() == str(tree / "meshimp" / "geometry" / "__init__.py")
    assert any((tmp_path / "var-cache" / "numba").rglob("*.nbi"))


def test_a_cache_another_user_can_write_is_not_used_for_kernels(tmp_path: Path) -> None:
    """A kernel in the cache is machine code this process runs: in a cache directory
    another user can write (or made: their ``numba`` directory under a private root),
    a planted entry would run as the service. Such a cache is not used for kernels, as
    the geometry cache refuses it (``geometry.cache``: ssh's StrictModes)."""
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    theirs = tmp_path / "private"
    (theirs / "numba").mkdir(parents=True)
    os.chown(theirs / "numba", 65534, 65534)
    for cache in (shared, theirs):
        run = _import_kernels(cache)
        assert run.returncode == 0, run.stderr
        assert run.stdout.split()[0] == "None", (cache, run.stdout)
        assert "kernel cache" in run.stderr and "not used" in run.stderr, run.stderr
        assert not list(cache.rglob("*.nbi"))  # nothing written there either


def test_a_cache_below_a_directory_another_user_can_write_is_not_used_for_kernels(
    tmp_path: Path,
) -> None:
    """numba opens its entries by path at each kernel load, long after the check: with a
    directory above the cache root that others can write (not sticky), they could
    rename the checked cache away and put theirs there, and its index (a pickle) and
    machine code would run as the service. Every directory up to / is checked, as the
    geometry cache's (``geometry.io.exposed``), and the one at fault named."""
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    run = _import_kernels(shared / "meshimp")
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[0] == "None", run.stdout
    warning = [line for line in run.stderr.splitlines() if "kernel cache" in line]
    assert len(warning) == 1 and "not used" in warning[0] and f"{shared} " in warning[0], warning
    assert not (shared / "meshimp").exists()  # nothing made there either
