"""s18 (reach): a sheet above the 4-edge exclusion but below a tenth of the search
radius, which only a ball a decade further down the normal sees."""

from __future__ import annotations

import numpy as np
import pytest

from meshimp.geometry import bvh, differential
from tests.surfaces import grid_mesh

H = 2e-3  # edge, m


@pytest.mark.parametrize("gap", [0.010, 0.030])
def test_a_sheet_below_a_tenth_of_the_search_radius_is_seen(gap: float) -> None:
    """Two parallel 10 cm squares of 2 mm edges, 10 and 30 mm apart (5 and 15 edges: no
    exclusion hides them), searched to 0.5 m (a flat patch's d_max): the ball at 0.5 m
    spans 50 to 950 mm along the normal and the other square lies below it, so the
    reach was inf. Now gap / 1.9 (5.3 and 15.8 mm): the ball at 50 mm sees them.
    Fails before."""
    x = np.arange(-0.05, 0.05 + 1e-9, H)
    V, F = grid_mesh(lambda a, b: np.stack([a, b, 0.0 * a], -1), x, x)
    V = np.vstack([V, V + [0.0, 0.0, gap]])
    F = np.vstack([F, F + len(x) ** 2])
    N = differential.vertex_normals(V, F)
    tree, _ = bvh.build(V, F)
    r = differential.reach(V, F, N, tree, 0.5)
    assert gap / 1.9 * 0.95 < r.radius <= gap / 1.9 + 1e-4, r.radius
