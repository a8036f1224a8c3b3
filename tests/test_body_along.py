"""Body.along at the edges of its input (red team): no points is no crossing to find."""

from __future__ import annotations

import numpy as np

from meshimp.hw_sim.realism import Body, BodyModel


def test_along_no_points_is_no_offsets() -> None:
    """An empty batch (a run without a record in the scan) gives an empty delta, not
    numpy's reduction error from inside the Newton loop."""
    body = Body(BodyModel(), (0.55, 0.0, 0.0), np.random.default_rng(0))
    delta = body.along(np.zeros((0, 3)), np.zeros((0, 3)))
    assert delta.shape == (0,)
