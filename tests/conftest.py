"""Shared fixtures: an isolated cache, the bundled phantom and a UDP key."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from meshimp.bridge.udp import write_key
from meshimp.geometry import SurfaceModel, kernel_cache
from meshimp.geometry.phantom import DEFAULT_PATH


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Keep the tests' preprocessing cache out of the user's home. The compiled kernels
    stay shared: the processes the tests start (service, emulator, CLI) find this
    process's kernel cache through a link instead of compiling their own each session."""
    cache = tmp_path_factory.mktemp("cache")
    if kernel_cache.CACHE_DIR is not None:
        (cache / "numba").symlink_to(kernel_cache.CACHE_DIR.parent, target_is_directory=True)
    mp = pytest.MonkeyPatch()
    mp.setenv("MESHIMP_CACHE_DIR", str(cache))
    yield
    mp.undo()


@pytest.fixture(scope="session")
def phantom_path() -> Path:
    return DEFAULT_PATH


@pytest.fixture(scope="session")
def phantom(phantom_path: Path) -> SurfaceModel:
    return SurfaceModel.from_file(phantom_path)


@pytest.fixture()
def udp_key(tmp_path: Path) -> Path:
    """A fresh pre-shared key of the UDP transport, in the test's own directory."""
    p = tmp_path / "udp.key"
    write_key(p)
    return p
