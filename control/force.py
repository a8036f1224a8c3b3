"""Contact force set-points for the negative-distance impedance (seed Sec. II).

The distance spring k_d pulls the tip towards d_d < 0; the tissue, a spring k_O, pushes
back once the tip is below the surface (d < 0). At rest both carry the same force f:

    f = k_d (d - d_d) = k_O (-d)   =>   d = k_d d_d / (k_d + k_O)
                                       f = k_d k_O / (k_d + k_O) |d_d|

so the commanded distance for a force f is d_d = -f (k_d + k_O) / (k_d k_O): the two
springs in series. The seed's d = f / (k_d - k_O) does not follow from this model (it
is positive, no contact, for k_O < k_d and diverges at k_O = k_d); docs/derivations.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

GRAVITY = np.array([0.0, 0.0, -9.81])  # m/s^2, world frame


def distance_for_force(force: float, k_d: float, k_object: float) -> float:
    """d_d (m, negative) that rests at contact force ``force`` (N, >= 0).

    Raises:
        ValueError: non-positive stiffness or negative force.
    """
    if not (k_d > 0 and k_object > 0):
        raise ValueError(f"k_d and k_object must be > 0 N/m, got {k_d}, {k_object}")
    if force < 0 or not math.isfinite(force):
        raise ValueError(f"contact force must be a finite value >= 0 N, got {force}")
    return -force * (k_d + k_object) / (k_d * k_object)


def force_at_distance(d_d: float, k_d: float, k_object: float) -> float:
    """Resting contact force (N) for a commanded distance d_d <= 0."""
    return k_d * k_object / (k_d + k_object) * max(-d_d, 0.0)


class ObjectStiffnessEstimator:
    """Online k_O from measured contact force and penetration: recursive least squares
    on f = k_O p with exponential forgetting; only samples with p > ``min_depth`` count,
    and only a positive fit becomes the estimate.

    Args:
        k_initial: prior k_O (N/m); weight of the prior set by ``prior_weight`` (m^2).
        forgetting: lambda in (0, 1]; the memory is about 1 / (1 - lambda) samples.
    """

    def __init__(
        self,
        k_initial: float,
        prior_weight: float = 1e-6,
        forgetting: float = 0.999,
        min_depth: float = 5e-4,
    ) -> None:
        if not (k_initial > 0 and 0 < forgetting <= 1 and prior_weight > 0):
            raise ValueError("need k_initial > 0, 0 < forgetting <= 1, prior_weight > 0")
        self.k = k_initial
        self._sxx = prior_weight
        self._sxy = prior_weight * k_initial
        self.lam = forgetting
        self.min_depth = min_depth

    def update(self, force: float, depth: float) -> float:
        """Add one sample (force N pressing, depth m below the surface); returns k_O."""
        if depth > self.min_depth and math.isfinite(force) and math.isfinite(depth):
            self._sxx = self.lam * self._sxx + depth * depth
            self._sxy = self.lam * self._sxy + depth * force
            fit = self._sxy / self._sxx
            # a fit of k_O <= 0 (the force not rising with the depth) is no tissue's: the
            # sensor's bias or drift. The last positive one stays (the set-point's)
            if fit > 0:
                self.k = fit
        return self.k


def contact_force(
    wrench: NDArray[np.float64], R_tool: NDArray[np.float64], tool_mass: float
) -> float:
    """Normal contact force (N, > 0 pressing) on the probe from the flange F/T sensor.

    ``wrench[:3]`` is the force the arm's flange exerts on the tool, in the tool frame
    (z = probe axis, flange to tip). Quasi-static balance of the tool: flange force +
    weight + contact force = 0, and the contact pushes back along -z.
    """
    # along the probe axis z = R e3: -f_contact . z = (R w) . (R e3) + m G . z = w_z + m G . z
    # (scalars: numpy's small products go through BLAS, whose code a cold cache refetches)
    g_along_z = float(
        GRAVITY[0] * R_tool[0, 2] + GRAVITY[1] * R_tool[1, 2] + GRAVITY[2] * R_tool[2, 2]
    )
    return float(wrench[2]) + tool_mass * g_along_z


class ForceDistance:
    """d_d for a contact force set-point: from the configured k_O, or, with an
    estimator, from k_O estimated online (measured contact force against the measured
    penetration), d_d moving towards its new value at most ``rate`` m/s."""

    def __init__(
        self,
        force: float,
        k_d: float,
        k_object: float,
        estimator: ObjectStiffnessEstimator | None = None,
        tool_mass: float = 0.0,
        rate: float = 0.005,
    ):
        self.force, self.k_d, self.estimator = force, k_d, estimator
        self.tool_mass, self.rate = tool_mass, rate
        self.d = distance_for_force(force, k_d, k_object)

    def update(
        self,
        wrench: NDArray[np.float64] | None,
        R_tool: NDArray[np.float64],
        d_measured: float,
        dt: float,
    ) -> float:
        """One cycle's measurement in; the distance set-point out."""
        if self.estimator is not None and wrench is not None:
            f = contact_force(wrench, R_tool, self.tool_mass)
            k = self.estimator.update(f, -d_measured)
            step = self.rate * dt
            target = distance_for_force(self.force, self.k_d, k)
            self.d += min(max(target - self.d, -step), step)
        return self.d
