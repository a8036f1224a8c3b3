"""Red team s15 (geometry): this session's checks (slivers, seams, reach, the 0.5 m cap,
the one read, strict JSON) against what a clinic's scans, a CAD exporter, marching
cubes and a hostile local user give them. Each case names what it found or that it held.
"""

from __future__ import annotations

import numpy as np
import pytest

from meshimp import config
from meshimp.geometry import SurfaceModel
from meshimp.geometry.io import read_mesh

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
