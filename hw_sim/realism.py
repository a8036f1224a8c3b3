"""How the emulated patient and arm differ from the ideal ones the controller assumes
(issue 16 section 4): the body is not the scanned mesh (a registration error, a smooth
shape error, scan noise), the tissue is viscoelastic with stick-slip friction and
lateral compliance, the F/T sensor has noise and bias, the joints have friction.

The config sections (``emulator.realism``, validated with ranges) and the numpy models
the emulator (``hw_sim.emulator``) applies; MuJoCo-free like ``hw_sim.faults``, so the
service config can validate them without the simulator. Every random draw comes from
``realism.seed``, one independent stream per model (turning one off does not change
another's draws). The equations: docs/derivations.md, "Emulator model".
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError
from scipy.spatial.transform import Rotation

from meshimp.geometry import phantom

MODES = 32  # cosines in a random surface field: enough for a Gaussian-looking field
FRICTION_REGULARIZATION = 1e-3  # m/s: the ideal tissue's Coulomb law, smoothed below this
NEWTON_ITERATIONS = 20  # Body.along: a crossing on the default realism body takes 4
NEWTON_TOL = 1e-10  # m: Body.along's last step, below which delta is the crossing


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, strict=True, allow_inf_nan=False, extra="forbid")


Length = Annotated[float, Field(gt=0.0, le=1.0)]


class RandomSurface(_Section):
    """A band-limited random height field (m) on the body: ``rms`` its standard deviation
    over the surface, ``wavelength`` the (shortest, longest) wavelength of its cosines."""

    rms: float = Field(ge=0.0, le=0.01, description="m")
    wavelength: tuple[Length, Length] = Field(strict=False, description="m, (shortest, longest)")

    @model_validator(mode="after")
    def _ordered(self) -> RandomSurface:
        lo, hi = self.wavelength
        if not lo <= hi:
            raise PydanticCustomError(
                "order", "wavelength ({lo}, {hi}): the shortest first", {"lo": lo, "hi": hi}
            )
        return self


class BodyModel(_Section):
    """The body against the controller's mesh, as a real body differs from its scan:
    ``offset`` (m) and ``rotation`` (rad) of the registration, in a direction and about
    an axis through the mesh origin the seed draws; ``shape``, a smooth shape error
    (posture, tissue settling since the scan); ``noise``, the scan's own noise (short
    wavelengths, as a scan's smoothing leaves it). ``null`` for any: none of it."""

    offset: float = Field(default=0.003, ge=0.0, le=0.02, description="m, registration")
    rotation: float = Field(default=0.035, ge=0.0, le=0.2, description="rad, registration")
    shape: RandomSurface | None = RandomSurface(rms=0.0015, wavelength=(0.05, 0.15))
    noise: RandomSurface | None = RandomSurface(rms=0.00025, wavelength=(0.015, 0.04))


class TissueModel(_Section):
    """Viscoelastic tissue with friction. Normal: ``emulator.k_object`` and
    ``d_object`` (the relaxed spring and the damper) in parallel with a Maxwell arm
    (``k_relax`` in series with a damper of time constant ``tau_relax``): a standard
    linear solid, stiffer when pressed fast, relaxing at rest. Tangential: the skin
    sticks and stretches with ``k_lateral`` until ``emulator.friction`` times the normal
    force, then slides (Coulomb), plus ``d_lateral`` times the sliding speed (viscous)."""

    k_relax: float = Field(default=1500.0, ge=0.0, le=1e5, description="N/m")
    tau_relax: float = Field(default=2.0, gt=0.0, le=100.0, description="s")
    k_lateral: float = Field(default=500.0, gt=0.0, le=1e5, description="N/m")
    d_lateral: float = Field(default=5.0, ge=0.0, le=1e3, description="N s/m")


class SensorModel(_Section):
    """The F/T sensor's error on the wrench the state frame carries: white noise of
    standard deviation ``force_noise`` (N) and ``torque_noise`` (Nm) per axis and
    sample, and a constant bias drawn per axis with standard deviation ``force_bias``
    and ``torque_bias`` (what taring leaves, and drift)."""

    force_noise: float = Field(default=0.05, ge=0.0, le=5.0, description="N")
    torque_noise: float = Field(default=0.002, ge=0.0, le=0.5, description="Nm")
    force_bias: float = Field(default=0.2, ge=0.0, le=5.0, description="N")
    torque_bias: float = Field(default=0.01, ge=0.0, le=0.5, description="Nm")


class JointModel(_Section):
    """Friction left in every joint after its torque loop: Coulomb ``coulomb`` (Nm) and
    viscous ``viscous`` (Nm s/rad), in place of the MJCF's. The default is of the order
    identified on a torque-sensing arm whose controller does not compensate friction
    (docs/derivations.md, "Emulator model": it is most of III-A's s error)."""

    coulomb: float = Field(default=0.3, ge=0.0, le=20.0, description="Nm")
    viscous: float = Field(default=0.3, ge=0.0, le=50.0, description="Nm s/rad")


class Realism(_Section):
    """``emulator.realism``: absent (or null), the ideal emulator (the body is the mesh,
    Kelvin-Voigt tissue with smoothed Coulomb friction, exact sensors, the MJCF's joint
    friction); ``{}``, all of the models below at their defaults; a model ``null``, that
    one off."""

    seed: int = Field(default=0, ge=0, le=2**32 - 1)
    body: BodyModel | None = BodyModel()
    tissue: TissueModel | None = TissueModel()
    sensor: SensorModel | None = SensorModel()
    joints: JointModel | None = JointModel()

    def rng(self, model: str) -> np.random.Generator:
        """The random stream of one model (``body``, ``sensor``)."""
        return np.random.default_rng([self.seed, ("body", "sensor").index(model)])


def _unit(rng: np.random.Generator) -> NDArray[np.float64]:
    v = rng.standard_normal(3)
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


class SurfaceField:
    """e(x, y) = sum_i a cos(k_i . (x, y) + phi_i) with a = rms sqrt(2 / MODES): random
    directions and phases, wavelengths log-uniform in the band (the field's mean square
    over the plane is MODES a^2 / 2 = rms^2)."""

    def __init__(self, spec: RandomSurface, rng: np.random.Generator):
        lo, hi = spec.wavelength
        k = 2.0 * math.pi / np.exp(rng.uniform(math.log(lo), math.log(hi), MODES))
        theta = rng.uniform(0.0, 2.0 * math.pi, MODES)
        self.kx, self.ky = k * np.cos(theta), k * np.sin(theta)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, MODES)
        self.a = spec.rms * math.sqrt(2.0 / MODES)

    def __call__(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """e at the points (x, y) (any shape, m)."""
        arg = np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase
        return np.asarray(self.a * np.cos(arg).sum(axis=-1), dtype=np.float64)


class NoCrossing(ValueError):
    """``Body.along`` found no crossing on the line through point ``index`` (the first of
    ``count`` such points)."""

    def __init__(
        self,
        index: int,
        points: NDArray[np.float64],
        normals: NDArray[np.float64],
        step: float,
        count: int,
    ):
        def xyz(v: NDArray[np.float64]) -> str:
            return ", ".join(f"{float(c):.6g}" for c in v)

        super().__init__(
            f"point {index} ({xyz(points[index])}) m along ({xyz(normals[index])}): "
            f"no crossing of the body (Newton's step still {step:.3g} m after "
            f"{NEWTON_ITERATIONS} iterations: the line misses the body, grazes it, or "
            f"crosses it many times where it is rough); {count} such point(s) of {len(points)}"
        )
        self.index = index


class Body:
    """The surface the emulator's probe touches: the phantom's closed form
    (``geometry.phantom.height``) plus the shape error and scan noise, in a body frame
    placed at ``origin`` + the registration's offset t and rotated by its R (about the
    origin): world p = origin + t + R u for body coordinates u. Without a model, the
    closed form at ``origin``: the mesh the controller has."""

    def __init__(self, spec: BodyModel | None, origin: tuple[float, ...], rng: np.random.Generator):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.offset = np.zeros(3)
        self.rotvec = np.zeros(3)
        self.fields: list[SurfaceField] = []
        if spec is not None:
            self.offset = spec.offset * _unit(rng)
            self.rotvec = spec.rotation * _unit(rng)
            self.fields = [SurfaceField(f, rng) for f in (spec.shape, spec.noise) if f]
        self.R = Rotation.from_rotvec(self.rotvec).as_matrix()

    def height(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """z of the body's surface at body coordinates (x, y) (any shape), m."""
        z = phantom.height(x, y)
        for f in self.fields:
            z = z + f(x, y)
        return z

    def along(
        self, points: NDArray[np.float64], normals: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """delta (N,), m: where the body's surface (at rest, no scripted motion) crosses
        the line p + delta n through each world point p (N, 3) along its unit n (N, 3);
        for a point on the controller's mesh and the mesh's normal there, how far the
        body stands out of the mesh (> 0: the body is above it). Newton on
        g(delta) = u_z - z(u_x, u_y), u the body coordinates of p + delta n, from
        delta = 0: on the default body, the crossing nearest the mesh
        (tests/test_emulator_realism.py, against brentq on a dense bracket).

        Raises:
            NoCrossing: a line on which Newton's step has not fallen below
                ``NEWTON_TOL`` in ``NEWTON_ITERATIONS`` (the line misses the body,
                grazes it, or crosses it several times close together where the body
                is rough): the value Newton stopped at is no crossing, and averaged in
                (the experiment's force model) it would go unseen.
        """
        up = (np.asarray(points, dtype=np.float64) - self.origin - self.offset) @ self.R
        un = np.asarray(normals, dtype=np.float64) @ self.R  # rows: R^T n
        delta = np.zeros(len(up))
        step = np.full(len(up), math.inf)
        with np.errstate(all="ignore"):  # a tangent line's step is inf, then NaN: caught below
            for _ in range(NEWTON_ITERATIONS):
                u = up + delta[:, None] * un
                z, zx, zy = self._slope(u[:, 0], u[:, 1])
                step = (u[:, 2] - z) / (un[:, 2] - zx * un[:, 0] - zy * un[:, 1])
                delta -= step
                if np.abs(step).max(initial=0.0) < NEWTON_TOL:  # (no points: none to find)
                    break
        if len(bad := np.flatnonzero(~(np.abs(step) < NEWTON_TOL))):
            raise NoCrossing(int(bad[0]), points, normals, float(step[bad[0]]), len(bad))
        return delta

    def _slope(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(z, z_x, z_y) of the body at body coordinates (x, y) (N,): the gradient by
        central differences, in one vectorized call of ``height``."""
        eps = 1e-5
        du, dv = np.array([0, eps, -eps, 0, 0]), np.array([0, 0, 0, eps, -eps])
        hs = self.height(np.add.outer(x, du), np.add.outer(y, dv))
        return (
            hs[..., 0],
            (hs[..., 1] - hs[..., 2]) / (2 * eps),
            (hs[..., 3] - hs[..., 4]) / (2 * eps),
        )

    def contact(
        self, centre: NDArray[np.float64], radius: float, dz: float
    ) -> tuple[float, NDArray[np.float64]]:
        """(depth, n): how deep a sphere of ``radius`` at ``centre`` (world, m) is in the
        body raised by ``dz`` (scripted motion), along the outward normal n (world) at
        the point below its centre (> 0: in contact)."""
        u = self.R.T @ (centre - self.origin - self.offset - np.array([0.0, 0.0, dz]))
        h, gx, gy = (float(v) for v in self._slope(u[0], u[1]))
        n = np.array([-gx, -gy, 1.0]) / math.sqrt(1.0 + gx * gx + gy * gy)
        return radius - (float(u[2]) - h) * float(n[2]), self.R @ n


class Tissue:
    """The contact force on the probe tip from its depth, the normal and its velocity
    (world), one call a step of ``dt``: the ideal law without a model, the viscoelastic
    one with it (the class docstrings of ``TissueModel``; docs/derivations.md)."""

    def __init__(self, k: float, d: float, mu: float, spec: TissueModel | None, dt: float):
        self.k, self.d, self.mu, self.spec, self.dt = k, d, mu, spec, dt
        self.relax = 0.0 if spec is None else math.exp(-dt / spec.tau_relax)
        self.creep = 0.0  # m: the Maxwell arm's damper displacement
        self.stretch = np.zeros(3)  # m: the skin's tangential stretch while it sticks

    def force(
        self, depth: float, n: NDArray[np.float64], vel: NDArray[np.float64]
    ) -> tuple[float, NDArray[np.float64]]:
        """(normal force N >= 0, the force on the probe (3,) N)."""
        pressed = max(depth, 0.0)
        self.creep = pressed + (self.creep - pressed) * self.relax  # exact for a held depth
        if depth <= 0.0:
            self.stretch[:] = 0.0
            return 0.0, np.zeros(3)
        vn = float(vel @ n)
        vt = vel - vn * n
        fn = self.k * depth - self.d * vn
        if self.spec is None:
            fn = max(fn, 0.0)
            return fn, fn * n - self.mu * fn * vt / (np.linalg.norm(vt) + FRICTION_REGULARIZATION)
        s = self.spec
        fn = max(fn + s.k_relax * (depth - self.creep), 0.0)
        z = self.stretch - float(self.stretch @ n) * n + vt * self.dt
        limit = self.mu * fn / s.k_lateral  # the stretch at which the skin slides
        if (length := float(np.linalg.norm(z))) > limit:
            z *= limit / length
        self.stretch = z
        return fn, fn * n - s.k_lateral * z - s.d_lateral * vt


class Sensor:
    """The F/T sensor's reading: the true wrench plus the drawn bias and white noise."""

    def __init__(self, spec: SensorModel | None, rng: np.random.Generator):
        self.rng = rng
        self.sigma = np.zeros(6)
        self.bias = np.zeros(6)
        if spec is not None:
            self.sigma = np.array([spec.force_noise] * 3 + [spec.torque_noise] * 3)
            self.bias = self.rng.standard_normal(6) * np.array(
                [spec.force_bias] * 3 + [spec.torque_bias] * 3
            )
        self.on = spec is not None

    def read(self, wrench: NDArray[np.float64]) -> NDArray[np.float64]:
        if not self.on:
            return wrench
        return np.asarray(wrench + self.bias + self.sigma * self.rng.standard_normal(6))
