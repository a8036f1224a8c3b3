"""Red team s15 (geometry): this session's checks (slivers, seams, reach, the 0.5 m cap,
the one read, strict JSON) against what a clinic's scans, a CAD exporter, marching
cubes and a hostile local user give them. Each case names what it found or that it held.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from meshimp import config
from meshimp.geometry import DegenerateFaceError, MeshError, SurfaceModel
from meshimp.geometry.io import read_bytes, read_mesh
from meshimp.geometry.prepare import Options, prepare

PHANTOM = config.path("phantoms/torso.obj")


@pytest.fixture(scope="module")
def phantom() -> tuple[np.ndarray, np.ndarray]:
    return read_mesh(PHANTOM)


def test_a_noisy_scan_of_the_phantom_has_no_other_sheet(
    phantom: tuple[np.ndarray, np.ndarray],
) -> None:
    """Gaussian noise of 0.5 mm (a hand-held scanner's) on the phantom's vertices (2.1 mm
    edges): the phantom is one height field, no fold, no second sheet. The noisy vertex
    normals tilt by more than the reach ball's 26 degrees at some vertices, and the ball
    along such a normal met the vertex's own sheet just beyond the 4-edge exclusion: a
    note said 'another sheet of the surface within 9.56 mm' and d_max fell from the
    curvature's 9.7 mm to 7.65 mm (0.2% of the vertices). Found by this test, which
    fails before: reach is inf and d_max is the curvature's."""
    V, F = phantom
    for seed in (1, 2):
        W = V + np.random.default_rng(seed).normal(0.0, 0.5e-3, V.shape)
        m = SurfaceModel.from_arrays(W, F, use_cache=False)
        assert m.reach == np.inf, (seed, m.reach, m.notes)
        assert not any("another sheet" in n for n in m.notes)
        assert m.d_max == pytest.approx(0.8 * m.r_min)


def _anisotropic_cap() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sphere cap (R = 0.1 m) on a grid of 1 x 3 mm cells, as a structured-light
    scanner's rows and columns give it, each face written from its 1 mm edge; its rows
    and columns as an index array."""
    x, y = np.arange(-0.03, 0.0301, 1e-3), np.arange(-0.03, 0.0301, 3e-3)
    X, Y = (a.ravel() for a in np.meshgrid(x, y, indexing="ij"))
    V = np.column_stack([X, Y, np.sqrt(0.1**2 - X**2 - Y**2)])
    idx = np.arange(len(V)).reshape(len(x), len(y))
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, d], -1), np.stack([c, d, b], -1)]).reshape(-1, 3)
    return V, F, idx


def test_mesh_prepare_collapses_the_slivers_the_validation_refuses() -> None:
    """The validation calls a face a sliver below 1e-3 of the median of all edges;
    prepare's collapse measured the median of each face's first edge only: on a grid of
    1 x 3 mm cells written from the 1 mm edge that is 1 mm where the validation's is
    3 mm, and a rim sliver of 2 um altitude passed the repair untouched. With the
    smoothing off (``mesh prepare --smooth 0``) the prepared mesh was refused: 'sliver
    faces ...; meshimp mesh prepare collapses them'. Fails before."""
    V, F, idx = _anisotropic_cap()
    a, b = idx[10, 0], idx[11, 0]  # a rim edge along x, a -> b in its face
    V = np.vstack([V, 0.5 * (V[a] + V[b]) + [0.0, -2e-6, 0.0]])
    F = np.vstack([F, [b, a, len(V) - 1]])
    with pytest.raises(DegenerateFaceError, match=rf"sliver faces.*\[{len(F) - 1}\]"):
        SurfaceModel.from_arrays(V, F, use_cache=False)
    p = prepare(V, F, "scan", Options(smooth_iterations=0))
    m = SurfaceModel.from_arrays(p.V, p.F, use_cache=False)
    assert m.d_max == pytest.approx(0.8 * m.r_min) and m.r_min > 0.09


def test_a_file_larger_than_a_million_faces_take_is_refused_unread(tmp_path: Path) -> None:
    """A local user's sparse file named scan.stl (``truncate -s 2G``: no disk, made at
    once) was read whole before any check: mesh inspect held 2.4 GB and took 28 s to
    say 'binary STL declares 0 triangles'; 20 GB would end the service (or the lead's
    soak) out of memory. The read now stops at what a mesh of MAX_FACES takes in any
    format (io.MAX_BYTES_PER_FACE), by the opened file's size and the read itself (a
    file growing while read, a /proc file whose size says 0). Fails before (512 MB
    here, read and refused by the STL's count, naming no size)."""
    from meshimp.geometry.io import MAX_BYTES_PER_FACE, MAX_FACES

    big = tmp_path / "scan.stl"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FACES * MAX_BYTES_PER_FACE + 1)
    with pytest.raises(
        MeshError, match=r"scan.stl: 512 MB, more than a mesh of 1000000 faces takes"
    ):
        SurfaceModel.from_file(big, use_cache=False)
    assert len(read_bytes(big, None)) == big.stat().st_size  # mesh prepare's read: any size
    with pytest.raises(MeshError, match=r"scan.stl: .*more than"):
        read_bytes(big, max_bytes=1000)
