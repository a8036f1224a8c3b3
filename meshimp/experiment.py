"""``meshimp experiment``: the seed's Sec. III (Dyck et al. 2022) in the emulator, as the
paper describes it, beside the paper's numbers.

Each experiment is a bundled service config (``config/experiments/<name>.yaml``: the
trajectory of eq. 23, the gains of Table I, damping ratio 0.7) run by the demo's
machinery (``meshimp.demo.run_pair``): the MuJoCo emulator and the service as two
processes over authenticated UDP loopback, lockstep at 3 kHz. The metrics are those of
the paper (Sec. III-A's RMSEs, Table II's force mean and std) from the service's
telemetry and the emulator's ground truth, after the landing (the first ``SETTLE_S``):

- ``rmse_s1_mm``, ``rmse_s2_mm``: s against s_d (the mode's set-point; for
  ``cartesian_ff``, which has none in s, the trajectory's s at the mode's time);
- ``rmse_d_mm``: d against the clamped d_d where d_d > 0 (Sec. III-A), else None;
- ``d_peak_mm``: the largest d; ``d_max_mm``: the surface's distance bound;
- ``force_mean_N``, ``force_std_N``: the contact force the phantom exerts on the probe
  (ground truth, the normal component, >= 0: pressing); the paper's F_z is the F/T
  sensor's z reading, negative when pressing (Table II);
- ``force_model_N``: for a constant d_d < 0 under the mesh impedance (III-B3), the force
  of k_d and the tissue's relaxed k_O as springs in series against the body the probe
  touches: per record f = k_d k_O / (k_d + k_O) max(delta - d_d, 0), delta how far the
  body stands out of the mesh along the normal at the proxy (the emulator's body, from
  its seed: ``hw_sim.realism.Body.along``), and its mean; ``force_model_nominal_N`` the
  same where the body is the mesh (delta = 0: k_d k_O / (k_d + k_O) |d_d|,
  ``control.force.force_at_distance``). Why the relaxed k_O and the mean:
  docs/derivations.md, "Contact force set-point"; else None;
- ``contact_loss_events``: how often the force fell from above ``demo.CONTACT_N``;
- ``tilt_rms_deg``: the probe axis against the surface normal at its proxy (from eps,
  |eps| = 2 sin(theta / 2));
- ``tracking_force_peak_N``, ``tracking_torque_peak_Nm``: the largest force and torque
  the tracking feed-forward put on the tool over the whole run (telemetry's
  ``tracking_wrench``), None without it (``control.tracking_feedforward``).
"""

from __future__ import annotations

import copy
import json
import math
import tempfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from meshimp.config import path as data_path
from meshimp.demo import (
    SETTLE_S,
    DemoError,
    contact_losses,
    loopback_config,
    run_pair,
    save_figure,
)
from meshimp.geometry.io import create

EXPERIMENTS = ("III-A", "III-B1", "III-B2", "III-B3")
JOBS = 2  # experiments run at once
OFFSET_STRIDE = 10  # records: the body's offset from the mesh is taken at every 10th

# The seed's values (Dyck et al. 2022, Sec. III), quoted as printed. Table II's F_z is
# the F/T sensor's z reading, negative when the probe presses on the phantom.
PAPER: dict[str, dict[str, Any]] = {
    "III-A": {
        "rmse_s1_mm": 0.917,
        "rmse_s2_mm": 1.465,
        "rmse_d_mm": 0.871,
        "d_max_mm": 15.0,
        "where": "Sec. III-A: 'RMSE_s1 = 0.917 mm, RMSE_s2 = 1.465 mm', 'For sections where "
        "d_d > 0 mm we achieve a RMSE_d = 0.871 mm'; 'we set our allowed distance "
        "cautiously to d_max = 15 mm'",
    },
    "III-B1": {
        "F_z_mean_N": -2.178,
        "F_z_std_N": 0.521,
        "contact_loss": "t ~ 23 s",
        "where": "Table II, III-B1; Sec. III-B1: 'The high peak in the distance plot at "
        "t ~ 23 sec represents loss of contact'",
    },
    "III-B2": {
        "F_z_mean_N": -2.183,
        "F_z_std_N": 0.495,
        "contact_loss": "t ~ 7 s",
        "where": "Table II, III-B2; Sec. III-B2: 'the tool clearly loses contact to the "
        "surface at t ~ 7 sec'",
    },
    "III-B3": {
        "F_z_mean_N": -2.403,
        "F_z_std_N": 0.498,
        "contact_loss": "none ('almost continuous contact')",
        "where": "Table II, III-B3; Sec. III-B3: 'our control results in almost continuous "
        "contact between tool and phantom'",
    },
}


def config_path(name: str) -> Path:
    """The bundled config of experiment ``name``."""
    return data_path(f"experiments/{name}.yaml")


def period(cfg: Any) -> float:
    """One period of the experiment's Lissajous (s), 2 pi / omega0 for eq. (23)'s integer
    harmonics: the default length of a run."""
    return float(2 * math.pi / _mode(cfg).trajectory.omega0)


@dataclass(frozen=True)
class Series:
    """An experiment's time series, in SI units.

    t (N,) the service's records; s, s_d (N, 2); d, d_d (N,) with d_d as the controller
    clamped it (None: no d set-point, cartesian_ff); eps (N, 2); truth_t (M,) and
    force (M,) the emulator's contact force; delta (N,) how far the emulator's body
    stands out of the mesh along the normal at s (``Body.along``; 0 on the ideal one),
    None where the force model does not apply (``force_springs``: nothing uses it).
    """

    t: NDArray[np.float64]
    s: NDArray[np.float64]
    s_d: NDArray[np.float64]
    d: NDArray[np.float64]
    d_d: NDArray[np.float64] | None
    eps: NDArray[np.float64]
    truth_t: NDArray[np.float64]
    force: NDArray[np.float64]
    delta: NDArray[np.float64] | None


def _rms_mm(x: NDArray[np.float64]) -> float | None:
    return float(np.sqrt(np.mean(x**2)) * 1e3) if len(x) else None


def metrics(
    series: Series, settle: float, d_max: float, springs: tuple[float, float] | None
) -> dict[str, Any]:
    """The module docstring's metrics over ``settle`` < t <= the last record; ``springs``
    (k_d, k_O) where the series-spring force model applies (``force_springs``).

    Raises:
        DemoError: nothing to score (the run ended within the landing).
    """
    t = series.t
    if not np.any(t > settle):
        ran = f"ends at {t[-1]:.1f} s" if len(t) else "is empty"
        raise DemoError(f"nothing to score: the telemetry {ran}, scored after {settle:g} s")
    scan = t > settle
    err_s = (series.s - series.s_d)[scan]
    d = series.d[scan]
    rmse_d = None
    if series.d_d is not None:
        d_d = series.d_d[scan]
        rmse_d = _rms_mm((d - d_d)[d_d > 0])
    ft = series.truth_t
    f = series.force[(ft > settle) & (ft <= t[-1])]
    model = nominal = None
    if springs is not None and series.d_d is not None and series.delta is not None:
        k_d, k_o = springs
        k = k_d * k_o / (k_d + k_o)
        d_d = series.d_d[scan]
        model = float(np.mean(k * np.maximum(series.delta[scan] - d_d, 0.0)))
        nominal = float(np.mean(k * np.maximum(-d_d, 0.0)))
    tilt = 2 * np.arcsin(np.clip(np.linalg.norm(series.eps[scan], axis=1) / 2, 0, 1))
    return {
        "rmse_s1_mm": _rms_mm(err_s[:, 0]),
        "rmse_s2_mm": _rms_mm(err_s[:, 1]),
        "rmse_d_mm": rmse_d,
        "d_peak_mm": float(d.max() * 1e3),
        "d_max_mm": d_max * 1e3,
        "force_mean_N": float(f.mean()),
        "force_std_N": float(f.std()),
        "force_model_N": model,
        "force_model_nominal_N": nominal,
        "contact_loss_events": contact_losses(f),
        "tilt_rms_deg": float(np.degrees(np.sqrt(np.mean(tilt**2)))),
    }


def tracking_peaks(telemetry: list[dict[str, Any]]) -> dict[str, float | None]:
    """The module docstring's ``tracking_*_peak`` from the telemetry's records."""
    w = np.array([r["tracking_wrench"] for r in telemetry if r["tracking_wrench"] is not None])
    if not len(w):
        return {"tracking_force_peak_N": None, "tracking_torque_peak_Nm": None}
    return {
        "tracking_force_peak_N": float(np.linalg.norm(w[:, :3], axis=1).max()),
        "tracking_torque_peak_Nm": float(np.linalg.norm(w[:, 3:], axis=1).max()),
    }


def _mode(cfg: Any) -> Any:
    return cfg.control.modes[cfg.control.initial_mode]


def _series(
    cfg: Any, surface: Any, telemetry: list[dict[str, Any]], truth: dict[str, Any]
) -> Series:
    from meshimp.build import trajectory

    t = np.array([r["t"] for r in telemetry])
    rho = np.array([r["rho"] for r in telemetry])
    rho_d = np.array([r["rho_d"] for r in telemetry])
    if cfg.control.initial_mode == "cartesian_ff":
        # no set-point in task coordinates (its telemetry's rho_d is rho): the trajectory
        # at the mode's own time, which starts with the first active cycle (the first
        # record); the first second's blend from the start pose is within the landing
        traj = trajectory(_mode(cfg).trajectory, "experiment")
        s_d = np.array([traj.sample(x - t[0]).s for x in t])
        d_d = None
    else:
        s_d, d_d = rho_d[:, :2], rho_d[:, 2]
    return Series(
        t,
        rho[:, :2],
        s_d,
        rho[:, 2],
        d_d,
        rho[:, 3:5],
        np.array(truth["t"]),
        np.array(truth["contact_force"]),
        # at 300 Hz, interpolated: the probe moves about 0.1 mm between samples
        np.interp(t, t[::OFFSET_STRIDE], body_offset(cfg, surface, rho[::OFFSET_STRIDE, :2]))
        if force_springs(cfg) is not None
        else None,
    )


def body_offset(cfg: Any, surface: Any, s: NDArray[np.float64]) -> NDArray[np.float64]:
    """delta (N,): how far the emulator's body stands out of the mesh along the mesh's
    normal at each s (N, 2), m. The body is the one the emulator builds from the same
    config and seed (``hw_sim.realism.Body``, placed at ``surface.position`` as
    ``meshimp.sim.emulator_config`` places it); ``run_one`` checks its registration
    against the one the emulator reports.

    Raises:
        DemoError: the normal line at some s has no crossing ``Body.along`` finds (a
            body too rough for the force model's one crossing), naming that s.
    """
    from meshimp.build import surface_pose
    from meshimp.hw_sim.realism import NoCrossing

    T = surface_pose(cfg)
    at = [surface.at_s(x) for x in s]
    points = np.array([p for p, _ in at]) @ T[:3, :3].T + T[:3, 3]
    normals = np.array([n for _, n in at]) @ T[:3, :3].T
    try:
        return np.asarray(emulated_body(cfg).along(points, normals))
    except NoCrossing as exc:
        x, y = (1e3 * v for v in s[exc.index])
        raise DemoError(f"force model: the body at s = ({x:.1f}, {y:.1f}) mm: {exc}") from None


def emulated_body(cfg: Any) -> Any:
    """The body the emulator of service config ``cfg`` builds (``hw_sim.emulator``)."""
    from meshimp.hw_sim.realism import Body, Realism

    real = cfg.emulator.realism
    return Body(real.body if real else None, cfg.surface.position, (real or Realism()).rng("body"))


def force_springs(cfg: Any) -> tuple[float, float] | None:
    """(k_d, k_O) of the series-spring model, for a mesh impedance at a constant
    d_d < 0 (III-B3); else None."""
    traj = _mode(cfg).trajectory
    if cfg.control.initial_mode != "autonomous" or traj.d_amplitude != 0 or traj.d0 >= 0:
        return None
    return float(cfg.control.stiffness[2]), float(cfg.emulator.k_object)


def ideal_config(raw: dict[str, Any]) -> dict[str, Any]:
    """An experiment's config on the ideal emulator: without ``emulator.realism``, and
    without the joint friction compensation that models the realistic joints (the
    ideal ones have the robot file's own, far less: compensating the realistic friction
    there is a negative damping, docs/derivations.md "Joint friction compensation")."""
    raw["emulator"].pop("realism", None)
    raw.get("control", {}).pop("friction_compensation", None)
    return raw


class OverrideError(ValueError):
    """A ``--set`` that cannot apply; the message starts with its key."""


def with_overrides(raw: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A copy of the config mapping ``raw`` with ``overrides`` (dotted key: value, as
    YAML gives it) set in their order, making the mappings a key lacks; a null on the
    way is absent, as in the file. A null value is set as null: what the file's null
    means (no section where its default is none, that model off where it is on).

    Raises:
        OverrideError: a key through a value that is not a mapping, naming both.
    """
    out = copy.deepcopy(raw)
    for key, value in overrides.items():
        *parents, last = key.split(".")
        node = out
        for i, part in enumerate(parents):
            if node.get(part) is None:
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):
                where = ".".join(parents[: i + 1])
                raise OverrideError(f"{key}: {where} is {_kind(node)}, not a mapping")
        node[last] = copy.deepcopy(value)
    return out


_KINDS = ((bool, "a boolean"), (int | float, "a number"), (str, "a string"), (list, "a list"))


def _kind(value: object) -> str:
    return next((k for t, k in _KINDS if isinstance(value, t)), type(value).__name__)


def experiment_config(name: str, tmp: Path, ideal: bool, overrides: dict[str, Any]) -> Path:
    """Experiment ``name``'s config as it runs, written into ``tmp``: the bundled one on
    loopback (``loopback_config``), then ``ideal_config`` if ``ideal``, then
    ``with_overrides``.

    Raises:
        OverrideError: from ``with_overrides``.
    """
    config = loopback_config(tmp, config_path(name))
    if ideal or overrides:
        raw = yaml.safe_load(config.read_text())
        raw = with_overrides(ideal_config(raw) if ideal else raw, overrides)
        config.write_text(yaml.safe_dump(raw))
    return config


def check(name: str, ideal: bool, overrides: dict[str, Any]) -> None:
    """Refuse experiment ``name``'s config as it would run before any process starts,
    as ``meshimp config check`` does: the schema, the pieces together, the emulator's
    section against the rate.

    Raises:
        ConfigError: one line, ``name: problem; problem...``.
        OverrideError: from ``with_overrides``.
    """
    from meshimp.build import build_controller
    from meshimp.geometry import MeshError
    from meshimp.schema import ConfigError, load
    from meshimp.sim import emulator_config

    with tempfile.TemporaryDirectory() as tmp:
        config = experiment_config(name, Path(tmp), ideal, overrides)
        try:
            cfg = load(config)
            build_controller(cfg)
            emulator_config(cfg)
        except ConfigError as exc:  # (the whole file's: named by the experiment, not tmp)
            lines = (p.removeprefix(f"{config}: ") for p in exc.problems)
            raise ConfigError(f"{name}: {'; '.join(lines)}") from None
        except MeshError as exc:
            raise ConfigError(f"{name}: {exc}") from None


def run_one(
    name: str,
    out: Path,
    seconds: float | None,
    progress: Callable[[float, float], None],
    ideal: bool = False,
    overrides: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], Series]:
    """Run experiment ``name`` for ``seconds`` of arm time (default: one period of its
    Lissajous), on the ideal emulator if ``ideal`` (``ideal_config``) and with
    ``overrides`` (``experiment_config``); logs, telemetry, ground truth, plots and
    ``result.json`` (with the overrides) in ``out/name``. Returns the result and the
    series it was computed from."""
    from meshimp.geometry import SurfaceModel
    from meshimp.schema import load

    overrides = overrides or {}
    where = out / name
    where.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        config = experiment_config(name, Path(tmp), ideal, overrides)
        cfg = load(config)
        duration = period(cfg) if seconds is None else seconds
        telemetry, truth, service, emulator = run_pair(
            config, where, duration, progress, recording=False
        )
    s = cfg.surface
    surface = SurfaceModel.from_file(s.mesh, units=s.units, d_max=s.d_max)
    _same_body(cfg, emulator)
    series = _series(cfg, surface, telemetry, truth)
    result = metrics(series, SETTLE_S, surface.d_max, force_springs(cfg))
    result.update(tracking_peaks(telemetry))
    result.update(
        realism=cfg.emulator.realism is not None,
        seconds=duration,
        cycles=int(service["cycles"]),
        faults=int(service["faults"]),
        deadline_misses=int(service["missed"] + emulator.get("missed", 0)),
        paper=PAPER[name],
        overrides=overrides,
    )
    result["plots"] = [p.name for p in plots(where, name, cfg, surface, series, telemetry, truth)]
    with create(where / "result.json") as fh:
        json.dump(result, fh, indent=2)
    return result, series


def _same_body(cfg: Any, emulator: dict[str, Any]) -> None:
    """The body ``emulated_body`` rebuilds is the one the emulator drew (its summary's
    registration), or the force model would be against another body.

    Raises:
        DemoError: they differ (the emulator and this module build it differently).
    """
    drawn = emulator.get("realism")
    body = emulated_body(cfg)
    ours = (body.offset.tolist(), body.rotvec.tolist())
    if drawn is not None and not np.allclose(ours, (drawn["offset_m"], drawn["rotation_rad"])):
        raise DemoError(f"the emulator drew the registration {drawn}, the analysis {ours}")


def run(
    names: tuple[str, ...],
    out: Path,
    seconds: float | None,
    progress: Callable[[str, float, float], None],
    ideal: bool = False,
    overrides: dict[str, Any] | None = None,
) -> dict[str, dict[str, Any]]:
    """Run the experiments, ``JOBS`` at a time, each with ``overrides`` (``run_one``);
    ``table.md`` (and ``fig8.png`` with all three of III-B) in ``out``. One that produced
    nothing to score is ``{"error": why, "paper": ..., "overrides": ...}`` and the others
    are still scored.

    Raises:
        ConfigError, OverrideError: a config refused (``check``), before any runs.
    """
    overrides = overrides or {}
    for name in names:
        check(name, ideal, overrides)
    # a lockstep pair keeps about one core busy (each process waits for the other):
    # JOBS pairs at a time fill the machine's two
    with ThreadPoolExecutor(JOBS) as pool:
        runs = {
            name: pool.submit(
                run_one, name, out, seconds, partial(progress, name), ideal, overrides
            )
            for name in names
        }
        results, series = {}, {}
        try:
            for name, job in runs.items():
                try:
                    results[name], series[name] = job.result()
                except DemoError as exc:
                    results[name] = {
                        "error": str(exc).partition("\n")[0],
                        "paper": PAPER[name],
                        "overrides": overrides,
                    }
        except KeyboardInterrupt:  # the running pairs end with it; none queued may start
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    with create(out / "table.md") as fh:
        fh.write(table(results))
    if all(n in series for n in EXPERIMENTS[1:]):
        fig8(out, {n: series[n] for n in EXPERIMENTS[1:]})
    return results


def _num(x: float | None, fmt: str = ".3f") -> str:
    return "-" if x is None else format(x, fmt)


def table(results: dict[str, dict[str, Any]]) -> str:
    """A markdown table: the paper's numbers beside ours."""
    rows = [
        "| experiment | quantity | paper (MIRO, silicone phantom) | here (emulator) |",
        "| --- | --- | --- | --- |",
    ]
    for name, r in results.items():
        p = r["paper"]
        if "error" in r:
            rows.append(f"| {name} | (failed) | - | {r['error']} |")
            continue
        force = f"{r['force_mean_N']:.3f} +- {r['force_std_N']:.3f} N"
        if name == "III-A":
            rows += [
                f"| {name} | RMSE s1 / s2 | {p['rmse_s1_mm']} / {p['rmse_s2_mm']} mm | "
                f"{_num(r['rmse_s1_mm'])} / {_num(r['rmse_s2_mm'])} mm |",
                f"| {name} | RMSE d where d_d > 0 | {p['rmse_d_mm']} mm | "
                f"{_num(r['rmse_d_mm'])} mm |",
                f"| {name} | peak d / d_max | - / {p['d_max_mm']:g} mm | "
                f"{r['d_peak_mm']:.2f} / {r['d_max_mm']:.2f} mm |",
                f"| {name} | contact force mean +- std | (Fig. 7a; not tabulated) | {force} |",
            ]
        else:
            rows.append(
                f"| {name} | force mean +- std | F_z = {p['F_z_mean_N']} +- {p['F_z_std_N']} N "
                f"| {force} |"
            )
            if r["force_model_N"] is not None:
                rows += [
                    f"| {name} | series-spring model, {against} | - | {r[key]:.3f} N "
                    f"({100 * (r['force_mean_N'] / r[key] - 1):+.1f}%) |"
                    for against, key in (
                        ("the body", "force_model_N"),
                        ("the mesh", "force_model_nominal_N"),
                    )
                ]
            rows.append(
                f"| {name} | RMSE s1 / s2 | - | {_num(r['rmse_s1_mm'])} / "
                f"{_num(r['rmse_s2_mm'])} mm |"
            )
            rows.append(f"| {name} | peak d | - | {r['d_peak_mm']:.2f} mm |")
        rows += [
            f"| {name} | contact losses | {p.get('contact_loss', '-')} | "
            f"{r['contact_loss_events']} |",
            f"| {name} | tilt RMS | - | {r['tilt_rms_deg']:.2f} deg |",
        ]
        if r["tracking_force_peak_N"] is not None:
            rows.append(
                f"| {name} | tracking feed-forward on the tool, peak | (not the seed's) | "
                f"{r['tracking_force_peak_N']:.2f} N / {r['tracking_torque_peak_Nm']:.2f} Nm |"
            )
    sets = next(iter(results.values()), {}).get("overrides")  # (the same for each)
    if sets:
        shown = ", ".join(f"`--set {k}={json.dumps(v)}`" for k, v in sets.items())
        rows.append(f"\nHere: not the bundled configs: {shown}")
    return "\n".join(rows) + "\n"


# -- plots (Figs. 7 and 8) ------------------------------------------------------------------


def plots(
    out: Path,
    name: str,
    cfg: Any,
    surface: Any,
    series: Series,
    telemetry: list[dict[str, Any]],
    truth: dict[str, Any],
) -> list[Path]:
    """Fig. 7: s1, s2, d and the force over time (``coordinates.png``), the Lissajous in s
    and on the surface (the demo's ``trajectory.png``, ``distance_force.png``) and the
    Gauss map of n(s_d) and the probe axis (``gauss_map.png``)."""
    import matplotlib
    import matplotlib.patches

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from meshimp.build import surface_pose
    from meshimp.control.robot import RobotModel
    from meshimp.demo import plots as demo_plots

    # lines of 6000 points at most (a scan has 157 000 records, which matplotlib draws
    # slowly); the demo's plots draw rho_d as the desired s: ours (cartesian_ff has none)
    k = slice(None, None, max(len(series.t) // 6000, 1))
    shown = [
        {**r, "rho_d": [*sd, *r["rho_d"][2:]]}
        for r, sd in zip(telemetry[k], series.s_d[k].tolist(), strict=True)
    ]
    files = demo_plots(out, shown, truth)

    t = series.t[k]
    fig, ax = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    for i, label in enumerate(("s1", "s2")):
        ax[i].plot(t, series.s_d[k, i] * 1e3, "k--", lw=1, label="desired")
        ax[i].plot(t, series.s[k, i] * 1e3, "C0", lw=1, label="actual")
        ax[i].set(ylabel=f"{label} (mm)")
    ax[0].legend(loc="upper right")
    if series.d_d is not None:
        ax[2].plot(t, series.d_d[k] * 1e3, "k--", lw=1, label="d_d (clamped)")
    ax[2].plot(t, series.d[k] * 1e3, "C0", lw=1, label="d")
    ax[2].axhline(surface.d_max * 1e3, color="C3", lw=0.8, ls=":", label="d_max")
    ax[2].set(ylabel="d (mm)")
    ax[2].legend(loc="upper right")
    ax[3].plot(series.truth_t, series.force, "C3", lw=1)
    ax[3].set(xlabel="t (s)", ylabel="contact force (N)")
    for a in ax:
        a.axvspan(0, SETTLE_S, color="0.9", lw=0)  # the landing, not scored
    fig.suptitle(f"{name}: task coordinates and contact force (cf. the seed's Fig. 7a / 8)")
    fig.tight_layout()
    files.append(out / "coordinates.png")
    save_figure(fig, files[-1])
    plt.close(fig)

    # Gauss map (Fig. 7c): the desired normal n(s_d) and the probe's back axis -z_T,
    # which the controller aligns with the normal, on the unit sphere (base frame); the
    # cap they trace is small, so it is drawn from above (x, y of the unit vectors)
    robot = RobotModel(cfg.robot.model, cfg.robot.tool_frame)
    R_bs = surface_pose(cfg)[:3, :3]
    g = slice(None, None, max(len(series.t) // 3000, 1))
    n_d = np.array([R_bs @ surface.at_s(sd)[1] for sd in series.s_d[g]])
    u = np.array([-robot.tool_pose(np.array(r["q"]))[1][:, 2] for r in telemetry[g]])
    fig, ax2 = plt.subplots(figsize=(6, 6))
    for deg in (10, 20, 30, 40):  # circles of equal tilt from the base frame's z
        r = math.sin(math.radians(deg))
        ax2.add_patch(matplotlib.patches.Circle((0, 0), r, fill=False, color="0.8", lw=0.6))
        ax2.annotate(f"{deg} deg", (r * 0.71, r * 0.71), color="0.6", fontsize=7)
    ax2.plot(n_d[:, 0], n_d[:, 1], "k--", lw=1, label="n(s_d)")
    ax2.plot(u[:, 0], u[:, 1], "C0", lw=1, label="-z_T (probe axis, reversed)")
    lim = 1.1 * max(np.abs(n_d[:, :2]).max(), np.abs(u[:, :2]).max(), 0.2)
    ax2.set(
        xlim=(-lim, lim),
        ylim=(-lim, lim),
        aspect="equal",
        xlabel="x",
        ylabel="y",
        title=f"{name}: Gauss map from above (base frame; cf. Fig. 7c)",
    )
    ax2.legend(loc="upper right")
    files.append(out / "gauss_map.png")
    save_figure(fig, files[-1])
    plt.close(fig)
    return files


def fig8(out: Path, series: dict[str, Series]) -> Path:
    """The seed's Fig. 8: d and the contact force over time, a column per experiment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, len(series), figsize=(4.5 * len(series), 6), sharex=True)
    for j, (name, x) in enumerate(series.items()):
        ax[0, j].plot(x.t, x.d * 1e3, "C0", lw=1)
        ax[0, j].set(title=name, ylabel="d (mm)")
        ax[1, j].plot(x.truth_t, x.force, "C3", lw=1)
        ax[1, j].set(xlabel="t (s)", ylabel="contact force (N)")
    fig.tight_layout()
    path = out / "fig8.png"
    save_figure(fig, path)
    plt.close(fig)
    return path
