"""Force set-point: springs in series, checked against a simulated contact."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from meshimp.control.force import (
    ForceDistance,
    ObjectStiffnessEstimator,
    contact_force,
    distance_for_force,
    force_at_distance,
)


def test_series_springs_rest_at_the_commanded_force() -> None:
    """Integrate a point mass between the distance spring and a tissue spring."""
    k_d, k_o, f = 1000.0, 3000.0, 4.0
    d_d = distance_for_force(f, k_d, k_o)
    assert d_d == pytest.approx(-f * (1 / k_d + 1 / k_o))
    x, v, m, c, dt = 0.01, 0.0, 2.0, 60.0, 1e-4  # start 10 mm above
    for _ in range(100_000):
        tissue = k_o * max(-x, 0.0)
        a = (k_d * (d_d - x) - c * v + tissue) / m
        v += a * dt
        x += v * dt
    assert k_o * max(-x, 0.0) == pytest.approx(f, rel=1e-6)
    assert force_at_distance(d_d, k_d, k_o) == pytest.approx(f)
    # the seed's printed d = f / (k_d - k_O) gives -2.0 mm, which rests at 1.5 N, not 4 N
    seed = f / (k_d - k_o)
    assert seed == pytest.approx(-0.002)
    assert force_at_distance(seed, k_d, k_o) == pytest.approx(1.5)


def test_estimator_converges_and_ignores_non_contact() -> None:
    rng = np.random.default_rng(0)
    est = ObjectStiffnessEstimator(k_initial=500.0, forgetting=0.995)
    for _ in range(2000):
        depth = rng.uniform(0.0, 0.006)
        est.update(2500.0 * depth + rng.normal(scale=0.05), depth)
    assert est.k == pytest.approx(2500.0, rel=0.02)
    k = est.k
    est.update(100.0, 0.0)  # no penetration: no information
    assert est.k == k


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="k_d and k_object must be > 0"):
        distance_for_force(1.0, 0.0, 100.0)
    with pytest.raises(ValueError, match="contact force"):
        distance_for_force(-1.0, 100.0, 100.0)


def test_contact_force_takes_the_tool_weight_out_along_the_probe_axis() -> None:
    R = np.diag([1.0, -1.0, -1.0])  # probe pointing down
    m = 0.3
    # free space: the flange holds the tool's weight (world +z = tool -z)
    weight_only = R.T @ np.array([0.0, 0.0, m * 9.81])
    assert contact_force(np.r_[weight_only, 0, 0, 0], R, m) == pytest.approx(0.0, abs=1e-12)
    # pressing 3 N: the flange pushes the tool down by 3 N more than it holds it up
    pressing = R.T @ np.array([0.0, 0.0, m * 9.81 - 3.0])
    assert contact_force(np.r_[pressing, 0, 0, 0], R, m) == pytest.approx(3.0)


def test_contact_force_of_a_tilted_probe_is_the_push_along_its_axis() -> None:
    """Any tool orientation, and a lateral (friction) force the sensor also feels: the
    result is the contact force's component along the probe axis."""
    rng = np.random.default_rng(3)
    m = 0.4
    for _ in range(20):
        R = pin.exp3(rng.normal(0.0, 1.0, 3))
        z = R[:, 2]
        lateral = np.cross(z, rng.normal(0.0, 1.0, 3))  # perpendicular to the axis
        f = rng.uniform(0.5, 10.0)
        contact = -f * z + lateral  # what the patient exerts on the tool (world)
        flange = -contact - m * np.array([0.0, 0.0, -9.81])  # the tool at rest
        wrench = np.r_[R.T @ flange, 0.0, 0.0, 0.0]  # the sensor reads in the tool frame
        assert contact_force(wrench, R, m) == pytest.approx(f, rel=1e-12)


def test_force_distance_moves_d_towards_the_estimated_stiffness_at_a_bounded_rate() -> None:
    k_d, k_true, f = 1000.0, 3000.0, 3.0
    fd = ForceDistance(f, k_d, 1500.0, ObjectStiffnessEstimator(1500.0), tool_mass=0.0)
    R = np.diag([1.0, -1.0, -1.0])
    d0 = fd.d
    assert d0 == pytest.approx(distance_for_force(f, k_d, 1500.0))
    dt, ds = 1 / 3000, []
    for _ in range(3000):
        depth = f / k_true  # the tissue at the force: f = k_O depth
        ds.append(fd.update(np.r_[R.T @ np.array([0, 0, -f]), 0, 0, 0], R, -depth, dt))
    assert np.abs(np.diff(ds)).max() <= 0.005 * dt + 1e-15  # rate-limited, never a step
    # (the prior fades with the forgetting factor: 0.999^3000 of its weight is left)
    assert fd.d == pytest.approx(distance_for_force(f, k_d, k_true), rel=1e-4)
    assert fd.update(None, R, -0.001, dt) == fd.d  # no F/T measurement: d holds


def test_an_estimate_the_measurements_contradict_keeps_the_last_stiffness() -> None:
    """A biased F/T (its reading below zero in contact) makes f = k p fit a k_O <= 0,
    which no tissue has: the estimator keeps its last positive k_O, and the distance
    set-point moves on from it (before: k_O -38.8 N/m, ``distance_for_force`` raised out
    of the controller and out of ``meshimp run``; red team helper-85)."""
    est = ObjectStiffnessEstimator(k_initial=1000.0, forgetting=0.99)
    fd = ForceDistance(3.0, 1000.0, 1000.0, est, tool_mass=0.0)
    for i in range(500):
        depth = 0.002 + 2e-5 * i  # (the reading crosses zero at 4.1 mm)
        fd.update(np.array([0.0, 0.0, 1000.0 * depth - 4.1, 0, 0, 0]), np.eye(3), -depth, 1e-3)
        assert est.k > 0 and math.isfinite(fd.d), (i, est.k)
    assert est.k < 1000.0  # (it did move while the fit stayed positive)
