"""Trajectories: eq. (23), velocity limits, raster coverage, CSV errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from meshimp.control.trajectory import Lissajous, Polyline, raster, waypoints_csv


def test_lissajous_is_eq_23_with_consistent_rates() -> None:
    traj = Lissajous(
        amplitude=0.045,
        omega0=0.12,
        harmonics=(3.0, 4.0, 4.0),
        centre=(0.0, 0.0),
        d0=0.0,
        d_amplitude=0.045,
    )
    for t in np.linspace(0.0, 50.0, 37):
        smp = traj.sample(t)
        w = 0.12
        assert np.allclose(smp.s, 0.045 * np.array([np.sin(3 * w * t), np.sin(4 * w * t)]))
        assert smp.d == pytest.approx(0.045 * np.sin(4 * w * t))
        h = 1e-6
        a, b = traj.sample(t + h), traj.sample(t - h)
        assert np.allclose(smp.s_dot, (a.s - b.s) / (2 * h), atol=1e-8)
        assert smp.d_dot == pytest.approx((a.d - b.d) / (2 * h), abs=1e-8)
        assert np.allclose(smp.s_ddot, (a.s_dot - b.s_dot) / (2 * h), atol=1e-8)
        assert smp.d_ddot == pytest.approx((a.d_dot - b.d_dot) / (2 * h), abs=1e-8)


def test_polyline_respects_the_speed_and_ends_at_rest() -> None:
    W = np.array([[0, 0, 0.0], [0.05, 0, 0.0], [0.05, 0.02, -0.003], [0, 0, 0.002]])
    traj = Polyline(W, speed=0.02)
    t = np.linspace(0, traj.duration + 1, 4000)
    v = [np.hypot(np.linalg.norm(s.s_dot), s.d_dot) for s in map(traj.sample, t)]
    assert max(v) <= 0.02 + 1e-12 and max(v) > 0.019
    end = traj.sample(traj.duration + 1)
    assert np.allclose(end.s, W[-1, :2]) and end.d == W[-1, 2] and not end.s_dot.any()
    assert np.allclose(traj.sample(0.0).s, W[0, :2])
    h = 1e-6
    for tt in (0.3, 2.0, 4.1):
        a, b = traj.sample(tt + h), traj.sample(tt - h)
        assert np.allclose(traj.sample(tt).s_dot, (a.s - b.s) / (2 * h), atol=1e-7)
        assert np.allclose(traj.sample(tt).s_ddot, (a.s_dot - b.s_dot) / (2 * h), atol=1e-6)
        assert traj.sample(tt).d_ddot == pytest.approx((a.d_dot - b.d_dot) / (2 * h), abs=1e-6)
    one = Polyline(W[:1], speed=0.02)  # a single waypoint is held, at any time
    for tt in (-1.0, 0.0, 5.0):
        smp = one.sample(tt)
        assert np.allclose(smp.s, W[0, :2]) and smp.d == W[0, 2] and not smp.s_dot.any()
        assert not smp.s_ddot.any() and smp.d_ddot == 0.0


def test_raster_covers_the_rectangle() -> None:
    traj = raster(0.06, 0.04, 0.01, -0.002, 0.03, centre=(0.0, 0.0))
    pts = np.array([traj.sample(t).s for t in np.linspace(0, traj.duration, 3000)])
    assert np.allclose(pts.min(axis=0), [-0.03, -0.02], atol=1e-9)
    assert np.allclose(pts.max(axis=0), [0.03, 0.02], atol=1e-9)
    assert len(traj.W) == 10  # 5 lines, two ends each


def test_waypoints_csv(tmp_path: Path) -> None:
    good = tmp_path / "w.csv"
    good.write_text("s1,s2,d\n0,0,0\n0.01,0,-0.002\n")
    assert np.allclose(waypoints_csv(good, 0.01).W[1], [0.01, 0, -0.002])
    bad = tmp_path / "bad.csv"
    bad.write_text("s1,s2,d\n0,0,0\n0.01,x,0\n")
    with pytest.raises(ValueError, match=r"bad\.csv:3: not a number"):
        waypoints_csv(bad, 0.01)
    cols = tmp_path / "cols.csv"
    cols.write_text("s1,d\n0,0\n")
    with pytest.raises(ValueError, match=r"missing columns \['s2'\]"):
        waypoints_csv(cols, 0.01)
    with pytest.raises(ValueError, match="cannot read"):
        waypoints_csv(tmp_path / "none.csv", 0.01)
    with pytest.raises(ValueError, match="speed"):
        Polyline(np.zeros((2, 3)), 0.0)
