"""Set-point trajectories in surface coordinates (s1, s2, d), time-parametrized.

Each trajectory maps t (s, from its own start) to a ``Sample``: desired s (2,), d and
their first and second rates (the accelerations feed the tracking feed-forward,
``control.law.tracking_force``). Velocity limits are respected by construction (tested).
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from meshimp.geometry import table
from meshimp.geometry.errors import shown


class Sample(NamedTuple):
    s: NDArray[np.float64]  # (2,) m
    d: float  # m
    s_dot: NDArray[np.float64]  # (2,) m/s
    d_dot: float  # m/s
    s_ddot: NDArray[np.float64]  # (2,) m/s^2
    d_ddot: float  # m/s^2


class Trajectory(Protocol):
    def sample(self, t: float) -> Sample: ...


class Lissajous:
    """Seed eq. (23): s = A (sin(a w t), sin(b w t)) + centre, d = d0 + A_d sin(c w t).

    The seed uses A = A_d = 45 mm, w = 0.12 1/s, (a, b, c) = (3, 4, 4); its d swing
    exceeds d_max and was clamped by the controller. The service's defaults live in its
    config schema (``meshimp.schema.LissajousConfig``).
    """

    def __init__(
        self,
        amplitude: float,
        omega0: float,
        harmonics: tuple[float, float, float],
        centre: tuple[float, float],
        d0: float,
        d_amplitude: float,
    ) -> None:
        if amplitude < 0 or omega0 <= 0:
            raise ValueError("Lissajous amplitude must be >= 0 and omega0 > 0")
        self.A, self.w, self.h = amplitude, omega0, harmonics
        self.c = (float(centre[0]), float(centre[1]))
        self.d0, self.Ad = d0, d_amplitude
        self._freq = tuple(float(k * omega0) for k in harmonics)

    def sample(self, t: float) -> Sample:
        # scalar math, one array each for s and s_dot: it runs every cycle of a scan,
        # where numpy's per-call cost on 2-vectors is many times the arithmetic
        (a, b, c), A = self._freq, self.A
        s = np.array([self.c[0] + A * math.sin(a * t), self.c[1] + A * math.sin(b * t)])
        s_dot = np.array([A * a * math.cos(a * t), A * b * math.cos(b * t)])
        s_ddot = np.array([-A * a * a * math.sin(a * t), -A * b * b * math.sin(b * t)])
        d, d_dot = self.d0 + self.Ad * math.sin(c * t), self.Ad * c * math.cos(c * t)
        return Sample(s, d, s_dot, d_dot, s_ddot, -self.Ad * c * c * math.sin(c * t))


class Polyline:
    """Through waypoints (s1, s2, d) at most ``speed`` m/s (combined s and d).

    Each segment follows a smoothstep in time lasting 1.5 L / speed, so the peak speed
    on a segment of length L is exactly ``speed`` and it starts and stops at rest.
    The last waypoint is held.
    """

    def __init__(self, waypoints: NDArray[np.float64], speed: float) -> None:
        W = np.asarray(waypoints, dtype=np.float64)
        if W.ndim != 2 or W.shape[1] != 3 or len(W) < 1 or not np.all(np.isfinite(W)):
            raise ValueError(f"waypoints must be finite rows (s1, s2, d), got shape {W.shape}")
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.W = W
        durations = 1.5 * np.linalg.norm(np.diff(W, axis=0), axis=1) / speed
        # floats for sample(), which runs every cycle of a scan (numpy's searchsorted and
        # 3-vector arithmetic cost more than bisect and floats there)
        self._rows = W.tolist()
        self._durations = durations.tolist()
        self._starts = np.concatenate([[0.0], np.cumsum(durations)]).tolist()

    @property
    def duration(self) -> float:
        return float(self._starts[-1])

    def sample(self, t: float) -> Sample:
        i = bisect.bisect_right(self._starts, t) - 1
        if i >= len(self._durations) or not self._durations:
            s1, s2, d = self._rows[-1]
            return Sample(np.array([s1, s2]), d, np.zeros(2), 0.0, np.zeros(2), 0.0)
        i = max(i, 0)
        T = self._durations[i]
        x = min(max((t - self._starts[i]) / T, 0.0), 1.0) if T > 0 else 1.0
        blend, rate = x * x * (3 - 2 * x), (6 * x * (1 - x) / T if T > 0 else 0.0)
        accel = 6 * (1 - 2 * x) / (T * T) if T > 0 else 0.0
        (a1, a2, ad), (b1, b2, bd) = self._rows[i], self._rows[i + 1]
        s = np.array([a1 + (b1 - a1) * blend, a2 + (b2 - a2) * blend])
        s_dot = np.array([(b1 - a1) * rate, (b2 - a2) * rate])
        s_ddot = np.array([(b1 - a1) * accel, (b2 - a2) * accel])
        d = ad + (bd - ad) * blend
        return Sample(s, d, s_dot, (bd - ad) * rate, s_ddot, (bd - ad) * accel)


def raster(
    width: float,
    height: float,
    spacing: float,
    d: float,
    speed: float,
    centre: tuple[float, float],
) -> Polyline:
    """Boustrophedon lines along s1, ``spacing`` apart in s2, at distance d."""
    if width <= 0 or height < 0 or spacing <= 0:
        raise ValueError("raster needs width > 0, height >= 0, spacing > 0")
    rows = np.arange(0.0, height + 1e-12, spacing) - height / 2
    pts = []
    for i, y in enumerate(rows):
        xs = (-width / 2, width / 2) if i % 2 == 0 else (width / 2, -width / 2)
        pts += [(xs[0] + centre[0], y + centre[1], d), (xs[1] + centre[0], y + centre[1], d)]
    return Polyline(np.array(pts), speed)


# a scan's waypoints: a 30 x 30 cm raster at 1 mm spacing is 90,000 (over an hour at
# scanning speed); ten times more is a mistake (a log, a point cloud), refused unread
MAX_WAYPOINTS = 1_000_000
MAX_WAYPOINT_BYTES = 64 << 20  # a row of three numbers and commas rarely passes 60 bytes
# m, s1 and s2 on the mesh: a patient's surface is smaller than a metre each way (the
# schema's Coordinate); beyond, the rows are in mm or the wrong file
MAX_S = 1.0
# m, d from the surface: deeper than the reflex's ceiling (its max_penetration) is no
# scan, 0.5 m above it is out of reach of the surface's closest point (the schema's
# Distance too); beyond, the rows are in mm or the wrong file
MAX_DEPTH, MAX_HEIGHT = 0.05, 0.5


def waypoints_csv(path: str | Path, speed: float) -> Polyline:
    """Waypoints from a CSV file with a header ``s1,s2,d`` (metres), as
    ``geometry.table`` reads tables.

    Raises:
        ValueError: an unreadable file, a bad header, a bad number, s beyond MAX_S,
            d beyond [-MAX_DEPTH, MAX_HEIGHT] (each names the file and the line).
    """
    W = []
    columns = ("s1", "s2", "d")
    for line, row in table.rows(
        path, columns, "waypoints", MAX_WAYPOINTS, MAX_WAYPOINT_BYTES, "not a number"
    ):
        if max(abs(row[0]), abs(row[1])) > MAX_S:
            raise ValueError(
                f"{shown(Path(path))}:{line}: s ({row[0]:g}, {row[1]:g}) m is beyond "
                f"+-{MAX_S:g} m, larger than a patient's surface (mm for m?)"
            )
        if not -MAX_DEPTH <= row[2] <= MAX_HEIGHT:
            raise ValueError(
                f"{shown(Path(path))}:{line}: d {row[2]:g} m is beyond [-{MAX_DEPTH:g}, "
                f"{MAX_HEIGHT:g}] m (mm for m?)"
            )
        W.append(row)
    if not W:
        raise ValueError(f"{shown(Path(path))}: no waypoints")
    return Polyline(np.array(W, dtype=np.float64), speed)
