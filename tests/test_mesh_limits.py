"""The face-count limit of the surface the controller loads (``io.MAX_FACES``, the
most ``mesh prepare`` makes): a larger mesh is refused in one line naming the file,
its faces, the limit and the ``mesh prepare`` that makes it coarser, before the
preprocessing (minutes and gigabytes for a few million faces) and, for a binary STL,
before its triangles are read. Failed before: there was no limit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from meshimp.geometry import SurfaceModel
from meshimp.geometry.errors import MeshFileError
from meshimp.geometry.io import MAX_FACES, read_mesh
from meshimp.geometry.prepare import MAX_FACES as PREPARE_MAX_FACES
from tests.meshes import unwelded
from tests.surfaces import sphere_cap
from tests.test_dmax import seed_iii_a

OVER = MAX_FACES + 1


def _binary_stl(path: Path, triangles: int) -> Path:
    """A whole binary STL of ``triangles`` zero-area triangles at the origin: read and
    validated, it would be refused as degenerate; only a check of the header's count
    refuses it for its size."""
    path.write_bytes(bytes(80) + triangles.to_bytes(4, "little") + bytes(50 * triangles))
    return path


def _binary_ply(path: Path, faces: int) -> Path:
    """A binary PLY of one triangle repeated ``faces`` times (quick to parse; refused
    as non-manifold if it were validated)."""
    head = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\n"
        f"element face {faces}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    vertices = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], "<f4").tobytes()
    face = np.zeros(1, [("n", "u1"), ("v", "<i4", 3)])
    face["n"], face["v"] = 3, (0, 1, 2)
    path.write_bytes(head.encode() + vertices + np.repeat(face, faces).tobytes())
    return path


def _meshimp(*argv: str) -> str:
    """The one line a command refuses with (exit 2, no traceback)."""
    out = subprocess.run(
        [sys.executable, "-m", "meshimp", *argv], capture_output=True, text=True, timeout=300
    )
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, (out.returncode, out.stderr[-2000:])
    return lines[0]


def _names_the_fix(line: str, path: Path, faces: int) -> None:
    for word in (str(path), f"{faces} faces", f"more than the {MAX_FACES}", "meshimp mesh prepare"):
        assert word in line, line
    assert "--edge MM" in line and "1.1 times" in line, line  # (sqrt(1 + 1e-6), rounded up)


def test_the_limit_is_the_one_prepare_makes_at_most() -> None:
    assert PREPARE_MAX_FACES is MAX_FACES == 1_000_000


def test_inspect_config_check_and_run_refuse_a_binary_stl_over_the_limit_by_its_header(
    tmp_path: Path, udp_key: Path
) -> None:
    big = _binary_stl(tmp_path / "scan.stl", OVER)
    _names_the_fix(_meshimp("mesh", "inspect", str(big)), big, OVER)
    data = seed_iii_a()
    data["surface"]["mesh"] = str(big)
    data["bus"] = {"transport": "udp", "key_file": str(udp_key)}  # (run checks its
    # link before the build: inproc is none)
    config = tmp_path / "big.yaml"
    config.write_text(yaml.safe_dump(data))
    _names_the_fix(_meshimp("config", "check", str(config)), big, OVER)
    _names_the_fix(_meshimp("run", "--config", str(config)), big, OVER)


def test_a_ply_over_the_limit_is_refused_once_parsed(tmp_path: Path) -> None:
    """Formats without a count trimesh's parse need not pass (PLY's header counts
    polygons): refused after it, before the weld and the preprocessing."""
    big = _binary_ply(tmp_path / "scan.ply", OVER)
    with pytest.raises(MeshFileError) as err:
        SurfaceModel.from_file(big, use_cache=False)
    _names_the_fix(str(err.value), big, OVER)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl"])
@pytest.mark.parametrize("soup", [False, True], ids=["indexed", "soup"])
def test_the_limit_counts_the_files_faces_in_every_format(
    tmp_path: Path, suffix: str, soup: bool
) -> None:
    """At the limit a mesh is read, one face past it refused: each format, indexed or a
    soup (the faces counted, not the welded vertices), an STL binary and ASCII."""
    V, F = sphere_cap(0.1, 0.6, 12)
    mesh = trimesh.Trimesh(*(unwelded(V, F) if soup else (V, F)), process=False)
    paths = [tmp_path / f"cap{suffix}"]
    mesh.export(paths[0])
    if suffix == ".stl":
        paths.append(tmp_path / "ascii.stl")
        paths[1].write_text(trimesh.exchange.stl.export_stl_ascii(mesh))
    for p in paths:
        assert len(read_mesh(p, max_faces=len(F))[1]) == len(F)
        with pytest.raises(MeshFileError, match=rf"{len(F)} faces, more than the {len(F) - 1} "):
            read_mesh(p, max_faces=len(F) - 1)
        assert len(read_mesh(p)[1]) == len(F)  # (no limit given: prepare reads any scan)
