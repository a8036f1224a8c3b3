"""``meshimp experiment``: the metrics against series with known answers, the CLI's
refusals, and a short run of two experiments over the real two-process protocol. The
full run (`meshimp experiment all`, about 15 minutes) is by command: docs/results.md."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from meshimp.build import trajectory
from meshimp.cli import main
from meshimp.control.force import force_at_distance
from meshimp.demo import CONTACT_N, DemoError, loopback_config
from meshimp.experiment import (
    EXPERIMENTS,
    PAPER,
    OverrideError,
    Series,
    config_path,
    experiment_config,
    ideal_config,
    metrics,
    with_overrides,
)
from meshimp.schema import LissajousConfig, load

KEYS = {
    "rmse_s1_mm": float,
    "rmse_s2_mm": float,
    "rmse_d_mm": (float, type(None)),
    "d_peak_mm": float,
    "d_max_mm": float,
    "force_mean_N": float,
    "force_std_N": float,
    "force_model_N": (float, type(None)),
    "force_model_nominal_N": (float, type(None)),
    "contact_loss_events": int,
    "paper": dict,
}


def _series(d_d: np.ndarray | None, delta: float = 0.0) -> Series:
    """10 s at 1 kHz: s errors of known RMS, d = d_d + 2 mm (d_d > 0 half of the time),
    a force of 2 N with one dip to zero during the scan and one during the landing; the
    body ``delta`` above the mesh."""
    t = np.arange(1, 10001) * 1e-3
    w = 2 * math.pi * 0.5  # whole periods over the scored 7 s
    s_d = np.column_stack([0.04 * np.sin(w * t), 0.03 * np.cos(w * t)])
    err = np.column_stack([0.003 * np.sin(3 * w * t), np.full_like(t, -0.001)])
    d_true = (0.0 if d_d is None else d_d) + 0.002
    d = np.where(t > 8.0, 0.02, d_true) if d_d is None else d_true  # a peak of 20 mm
    force = np.full_like(t, 2.0)
    force[6000:6050] = 0.0  # a contact loss during the scan
    force[1000:1050] = 0.0  # one in the landing: not counted
    force[-1] = CONTACT_N  # the last sample at the threshold: not in contact
    eps = np.column_stack([np.full_like(t, 2 * math.sin(math.radians(3) / 2)), 0 * t])
    body = np.full_like(t, delta)
    return Series(t, s_d + err, s_d, np.asarray(d, float), d_d, eps, t, force, body)


def test_metrics_of_a_series_with_known_errors() -> None:
    t = np.arange(1, 10001) * 1e-3
    d_d = 0.01 * np.sin(2 * math.pi * 0.25 * t)
    m = metrics(_series(d_d), 3.0, 0.012, None)
    assert m["rmse_s1_mm"] == pytest.approx(3.0 / math.sqrt(2), rel=1e-3)
    assert m["rmse_s2_mm"] == pytest.approx(1.0, rel=1e-9)
    assert m["rmse_d_mm"] == pytest.approx(2.0, rel=1e-9)  # only where d_d > 0 counts
    assert m["d_peak_mm"] == pytest.approx(12.0, abs=1e-3) and m["d_max_mm"] == 12.0
    scored = np.full(7000, 2.0)
    scored[3000:3050], scored[-1] = 0.0, CONTACT_N
    assert m["force_mean_N"] == pytest.approx(scored.mean())
    assert m["force_std_N"] == pytest.approx(scored.std())
    assert m["contact_loss_events"] == 2  # the dip, and the end at the threshold
    assert m["force_model_N"] is None and m["force_model_nominal_N"] is None
    assert m["tilt_rms_deg"] == pytest.approx(3.0)


def test_the_force_model_is_the_series_springs_against_the_body_not_the_mesh() -> None:
    """At d_d = -10 mm, k_d = 250, k_O = 3000 N/m: on the mesh k_d k_O / (k_d + k_O)
    * 10 mm; with the body 2 mm above the mesh the springs are 12 mm long, 2 mm below it
    8 mm; a set-point above the body presses nothing."""
    k = 250.0 * 3000.0 / 3250.0
    d_d = np.full(10000, -0.010)
    for delta, expect in ((0.0, 0.010), (0.002, 0.012), (-0.002, 0.008), (-0.012, 0.0)):
        m = metrics(_series(d_d, delta), 3.0, 0.012, (250.0, 3000.0))
        assert m["force_model_N"] == pytest.approx(k * expect, abs=1e-12), delta
        assert m["force_model_nominal_N"] == pytest.approx(force_at_distance(-0.010, 250, 3000))


def test_the_body_offset_of_a_known_registration(tmp_path: Path) -> None:
    """The analysis rebuilds the emulator's body from the config's seed: moved by t
    (1 mm, no rotation, no shape error), the body stands t . n out of the mesh along its
    normal n at s, to first order (curvature times |t|^2 and the mesh's own error from
    the closed form, both well under 0.05 mm here); the series-spring force follows."""
    from meshimp.build import surface_pose
    from meshimp.experiment import body_offset, emulated_body, force_springs
    from meshimp.geometry import SurfaceModel

    raw = yaml.safe_load(config_path("III-B3").read_text())
    raw["emulator"]["realism"] = {
        "seed": 5,
        "body": {"offset": 0.001, "rotation": 0.0, "shape": None, "noise": None},
    }
    for section, key in (("robot", "model"), ("surface", "mesh")):  # the bundled file's
        raw[section][key] = str(config_path("III-B3").parent / raw[section][key])
    source = tmp_path / "III-B3.yaml"
    source.write_text(yaml.safe_dump(raw))
    cfg = load(loopback_config(tmp_path, source))
    surface = SurfaceModel.from_file(cfg.surface.mesh)
    s = np.array([[0.0, 0.0], [0.03, -0.02], [-0.04, 0.035], [0.045, 0.04]])
    delta = body_offset(cfg, surface, s)
    t = emulated_body(cfg).offset
    assert np.linalg.norm(t) == pytest.approx(0.001)
    R = surface_pose(cfg)[:3, :3]
    n = np.array([R @ surface.at_s(x)[1] for x in s])
    assert np.abs(delta - n @ t).max() < 5e-5, (delta, n @ t)
    springs = force_springs(cfg)
    assert springs == (250.0, 3000.0)
    series = _series(np.full(10000, -0.010), float(delta[0]))
    m = metrics(series, 3.0, 0.012, springs)
    assert m["force_model_N"] == pytest.approx(250 * 3000 / 3250 * (0.010 + n[0] @ t), rel=0.01)


def test_metrics_without_a_d_set_point_and_with_nothing_to_score() -> None:
    m = metrics(_series(None), 3.0, 0.012, None)
    assert m["rmse_d_mm"] is None and m["force_model_N"] is None
    assert metrics(_series(None), 3.0, 0.012, (250.0, 3000.0))["force_model_N"] is None
    assert m["d_peak_mm"] == pytest.approx(20.0)
    # a d set-point that is never positive: no RMSE of d, not NaN
    never = metrics(_series(np.full(10000, -0.01)), 3.0, 0.012, None)
    assert never["rmse_d_mm"] is None
    s = _series(None)
    short = Series(
        s.t[:2000],
        s.s[:2000],
        s.s_d[:2000],
        s.d[:2000],
        None,
        s.eps[:2000],
        s.t,
        s.force,
        s.delta[:2000],
    )
    with pytest.raises(DemoError, match=r"ends at 2.0 s, scored after 3 s"):
        metrics(short, 3.0, 0.012, None)


def test_the_papers_values_are_quoted_for_every_experiment() -> None:
    assert set(PAPER) == set(EXPERIMENTS)
    assert (PAPER["III-A"]["rmse_s1_mm"], PAPER["III-A"]["rmse_s2_mm"]) == (0.917, 1.465)
    assert PAPER["III-A"]["rmse_d_mm"] == 0.871
    table2 = {"III-B1": (-2.178, 0.521), "III-B2": (-2.183, 0.495), "III-B3": (-2.403, 0.498)}
    for name, (mean, std) in table2.items():
        assert (PAPER[name]["F_z_mean_N"], PAPER[name]["F_z_std_N"]) == (mean, std)
        assert "Table II" in PAPER[name]["where"]


def test_the_bundled_experiments_run_on_the_realistic_emulator(tmp_path: Path) -> None:
    for name in EXPERIMENTS:
        (tmp_path / name).mkdir()
        cfg = load(loopback_config(tmp_path / name, config_path(name)))
        assert cfg.emulator.realism is not None, name
        assert cfg.control.damping_ratio == 0.7 and cfg.control.rate_hz == 3000, name


def test_an_unknown_experiment_is_a_usage_error_naming_the_valid_ones(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "III-C"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "'III-C'" in err
    assert all(f"'{n}'" in err for n in (*EXPERIMENTS, "all")), err


def test_an_unwritable_out_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main(["experiment", "III-A", "--out", str(afile / "sub")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--out" in lines[0] and str(afile) in lines[0], lines


def test_short_runs_over_the_two_process_protocol(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """III-B3 and III-B1 for 8 s each (5 s scored), at once, on the ideal emulator,
    through the CLI: the JSON's keys and types, the files, and sanity bounds a broken run
    fails (no contact, s not tracked, the force far from its model, which holds where
    the body is the mesh: within 0.5% over the full III-B3, docs/results.md)."""
    out = tmp_path / "exp"
    argv = ["experiment", "III-B3", "III-B1", "--ideal", "--seconds", "8", "--out", str(out)]
    code = main([*argv, "--json"])
    printed, said = capsys.readouterr()
    assert code == 0, (printed, said)  # (said: what refused it, once exited 2 in CI)
    results = json.loads(printed)
    assert list(results) == ["III-B3", "III-B1"]
    for name, r in results.items():
        for key, kind in KEYS.items():
            assert isinstance(r[key], kind), (name, key, r[key])
        assert r["paper"] == PAPER[name] and r["faults"] == 0
        assert r["realism"] is False  # --ideal: the body is the mesh, the force model holds
        for plot in ("coordinates.png", "gauss_map.png", "trajectory.png"):
            assert (out / name / plot).stat().st_size > 10_000, plot
    b3, b1 = results["III-B3"], results["III-B1"]
    # the ideal body is the closed form the mesh samples: the model against it is the
    # nominal one within the mesh's own error
    assert b3["force_model_nominal_N"] == pytest.approx(force_at_distance(-0.010, 250.0, 3000.0))
    assert b3["force_model_N"] == pytest.approx(b3["force_model_nominal_N"], rel=0.01), b3
    assert b3["force_mean_N"] == pytest.approx(b3["force_model_N"], rel=0.25), b3
    assert b3["contact_loss_events"] == 0 and b3["rmse_d_mm"] is None
    assert b3["tracking_force_peak_N"] is None and b3["tracking_torque_peak_Nm"] is None
    assert max(b3["rmse_s1_mm"], b3["rmse_s2_mm"]) < 3.0, b3
    # the Cartesian baseline presses with its 2 N feed-forward once it has landed
    assert b1["force_model_N"] is None and b1["rmse_d_mm"] is None
    assert b1["force_mean_N"] > 0.5 and max(b1["rmse_s1_mm"], b1["rmse_s2_mm"]) < 5.0, b1
    # its s_d is rebuilt from the trajectory at the mode's time: where the mesh mode has
    # a set-point of its own (III-B3), the same rebuild gives it
    tele = [json.loads(line) for line in open(out / "III-B3" / "telemetry.jsonl")]
    spec = yaml.safe_load(config_path("III-B3").read_text())["control"]["modes"]["autonomous"]
    traj = trajectory(LissajousConfig.model_validate(spec["trajectory"]), "test")
    t0 = tele[0]["t"]
    late = [r for r in tele if r["t"] - t0 > 1.0][::300]  # after the approach's blend
    gap = max(np.abs(traj.sample(r["t"] - t0).s - np.array(r["rho_d"][:2])).max() for r in late)
    assert gap < 1e-9, gap


def test_an_experiment_with_nothing_to_score_is_reported_and_the_others_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import meshimp.experiment as experiment

    t = np.arange(1, 10001) * 1e-3
    series = _series(0.01 * np.sin(t))

    def run_one(
        name: str, out: Path, seconds: float | None, progress: object, ideal: bool, sets: object
    ) -> object:
        if name == "III-B2":
            raise DemoError("nothing to score: the telemetry is empty\nthe log's tail")
        result = {**metrics(series, 3.0, 0.012, None), **experiment.tracking_peaks([])}
        return {**result, "faults": 0, "paper": PAPER[name], "overrides": sets}, series

    monkeypatch.setattr(experiment, "run_one", run_one)
    sets = {"control.damping_ratio": 0.8}
    results = experiment.run(EXPERIMENTS, tmp_path, None, lambda *a: None, overrides=sets)
    assert results["III-B2"] == {
        "error": "nothing to score: the telemetry is empty",
        "paper": PAPER["III-B2"],
        "overrides": sets,  # a failed one names them too
    }
    assert results["III-A"]["rmse_s2_mm"] == pytest.approx(1.0)
    table = (tmp_path / "table.md").read_text()
    assert "| III-B2 | (failed) | - | nothing to score" in table and "| III-B3 |" in table
    assert "not the bundled configs: `--set control.damping_ratio=0.8`" in table, table
    assert not (tmp_path / "fig8.png").exists()  # not without all three of III-B


def test_an_interrupt_starts_no_queued_experiment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Ctrl-C while the first two run: the other two never start (the pool's exit waited
    for every queued one, each a full run). The Ctrl-C comes once both run and ``run``
    waits for their results, not at a time: a loaded machine may start the second one
    late."""
    import os
    import signal
    import sys
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    from meshimp import experiment

    started: list[str] = []
    main = threading.main_thread()

    def waiting_for_a_result() -> bool:
        frame = sys._current_frames().get(main.ident or 0)
        while frame is not None:
            code = frame.f_code
            if code.co_name == "result" and "concurrent" in code.co_filename:
                return True
            frame = frame.f_back
        return False

    def interrupt() -> None:
        deadline = time.monotonic() + 60.0
        while not waiting_for_a_result():
            assert time.monotonic() < deadline, "run never waited for a result"
            time.sleep(0.001)
        os.kill(os.getpid(), signal.SIGINT)

    both = threading.Barrier(experiment.JOBS, action=interrupt)
    cancelled = threading.Event()

    class Pool(ThreadPoolExecutor):
        def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
            if cancel_futures:
                super().shutdown(wait=False, cancel_futures=True)
                cancelled.set()
            super().shutdown(wait=wait)

    def slow(name: str, *_: object) -> tuple[dict[str, object], dict[str, object]]:
        started.append(name)
        both.wait(timeout=60.0)
        # running until the interrupt was handled (the queued ones cancelled, if run
        # does): one that ended first would let its thread take the next
        cancelled.wait(timeout=10.0)
        return {}, {}

    monkeypatch.setattr(experiment, "run_one", slow)
    monkeypatch.setattr(experiment, "ThreadPoolExecutor", Pool)
    # Python's own Ctrl-C handler, whatever an earlier in-process run left installed
    # (meshimp run and sim set theirs for the loop)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        # (run returns once the running ones did: its pool's exit joins its threads)
        with pytest.raises(KeyboardInterrupt):
            experiment.run(experiment.EXPERIMENTS, tmp_path, None, lambda *_: None)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert sorted(started) == sorted(experiment.EXPERIMENTS[: experiment.JOBS])


def test_the_ideal_emulator_drops_the_realism_and_its_friction_compensation() -> None:
    """III-A compensates the realistic joints' friction; on the ideal emulator that would
    be 6x the joints' own friction, a negative damping (measured: s 6 mm, d 19.7 mm)."""
    raw = yaml.safe_load(config_path("III-A").read_text())
    assert "realism" in raw["emulator"] and "friction_compensation" in raw["control"]
    ideal = ideal_config(raw)
    assert "realism" not in ideal["emulator"]
    assert "friction_compensation" not in ideal["control"]


# -- --set KEY=VALUE ----------------------------------------------------------------------


def test_overrides_set_a_dotted_path_making_the_mappings_it_lacks() -> None:
    raw = {"emulator": {"realism": {}, "k_object": 3000}, "control": {"stiffness": [1, 2]}}
    out = with_overrides(
        raw,
        {
            "emulator.realism.body.offset": 0,
            "emulator.k_object": 2500.5,
            "surface.d_max": 0.01,  # no surface yet: made
            "control.stiffness": [3, 4],  # a list replaced whole
        },
    )
    assert out == {
        "emulator": {"realism": {"body": {"offset": 0}}, "k_object": 2500.5},
        "control": {"stiffness": [3, 4]},
        "surface": {"d_max": 0.01},
    }
    assert raw["emulator"] == {"realism": {}, "k_object": 3000}  # the input is kept
    # null is a value, as in the file; in order: a later one sees what an earlier one
    # set, and makes a mapping where a null was
    assert with_overrides(raw, {"emulator.realism": None}) == {
        **raw,
        "emulator": {"realism": None, "k_object": 3000},
    }
    later = with_overrides(raw, {"emulator.realism": None, "emulator.realism.body.offset": 0})
    assert later["emulator"]["realism"] == {"body": {"offset": 0}}
    assert with_overrides(raw, {}) == raw


@pytest.mark.parametrize(
    ("key", "where", "kind"),
    [
        ("control.stiffness.x", "control.stiffness", "a list"),
        ("emulator.k_object.a.b", "emulator.k_object", "a number"),
    ],
)
def test_an_override_through_a_non_mapping_names_it(key: str, where: str, kind: str) -> None:
    raw = {"emulator": {"k_object": 3000}, "control": {"stiffness": [1, 2]}}
    with pytest.raises(OverrideError) as exc:
        with_overrides(raw, {key: 1})
    assert str(exc.value) == f"{key}: {where} is {kind}, not a mapping", exc.value


def _bundled(name: str, tmp: Path, sets: dict[str, object], ideal: bool = False) -> Any:
    """Experiment ``name``'s config as it would run, loaded (its files in a new folder)."""
    return load(experiment_config(name, Path(tempfile.mkdtemp(dir=tmp)), ideal, sets))


def test_null_is_what_it_is_in_the_file(tmp_path: Path) -> None:
    """null is YAML's: for a section without a default (friction_compensation) it is
    the same as leaving the section out; for a realism model whose default is on (body)
    it switches that model off, where leaving it out keeps the default."""
    from meshimp.hw_sim.realism import BodyModel

    a = _bundled("III-A", tmp_path, {"control.friction_compensation": None})
    written = experiment_config("III-A", tmp_path, False, {})
    raw = yaml.safe_load(written.read_text())
    assert raw["control"].pop("friction_compensation") is not None
    written.write_text(yaml.safe_dump(raw))
    absent = load(written)
    assert a.control.friction_compensation is None and a.control == absent.control
    off = _bundled("III-A", tmp_path, {"emulator.realism.body": None})
    assert off.emulator.realism.body is None and off.emulator.realism.tissue is not None
    assert absent.emulator.realism.body == BodyModel()
    assert _bundled("III-A", tmp_path, {"emulator.realism": None}).emulator.realism is None


def test_set_applies_after_ideal(tmp_path: Path) -> None:
    """--ideal --set emulator.realism={}: the realistic emulator without the friction
    compensation --ideal drops."""
    cfg = _bundled("III-A", tmp_path, {"emulator.realism": {}}, ideal=True)
    assert cfg.emulator.realism is not None and cfg.control.friction_compensation is None
    cfg = _bundled("III-A", tmp_path, {"emulator.realism.body.offset": 0.0}, ideal=True)
    assert cfg.emulator.realism.body.offset == 0.0 and cfg.emulator.realism.sensor is not None


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--set", "control.damping_ratio"], "--set control.damping_ratio: not KEY=VALUE"),
        (["--set", "=1"], "--set =1: an empty key"),
        (["--set", "control..damping_ratio=1"], "--set control..damping_ratio=1: an empty key"),
        (
            ["--set", "control.stiffness.x=1"],
            "--set control.stiffness.x: control.stiffness is a list, not a mapping",
        ),
        (
            ["--set", "control.stiffness=[1, 2"],
            "--set control.stiffness=[1, 2: VALUE is not YAML: ",
        ),
        (
            ["--set", "control.stiffnes=[1, 2]"],
            "--set: III-A: control: unknown field(s) ['stiffnes']",
        ),
        (["--set", "a=1"], "--set: III-A: unknown field(s) ['a']"),  # (not the tmp file's)
        (
            ["--set", "control.damping_ratio=fast"],
            "--set: III-A: control.damping_ratio: 'fast' is not a finite number",
        ),
        # what only the pieces together show (meshimp config check's): the mesh's r_min,
        # the emulator's watchdog against the rate
        (["--set", "surface.d_max=0.2"], "--set: III-A: surface: "),
        (
            ["--ideal", "--set", "emulator.t_wd=0.0001"],
            "--set: III-A: emulator.t_wd: 0.0001 s is shorter than one period",
        ),
    ],
)
def test_a_bad_set_is_one_line_before_anything_runs(
    argv: list[str], said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "exp"
    assert main(["experiment", "III-A", "--out", str(out), *argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"meshimp experiment: error: {said}"), lines
    assert not (out / "III-A").exists()  # no process started (they log there)


def test_a_short_run_with_a_set_records_it_and_runs_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """III-B3 for 4 s at d_d = -5 mm instead of -10 mm, with the tracking feed-forward
    bounded tighter than it pushes: the service's set-point and the force model are
    those of -5 mm, the feed-forward's peaks are within its bound, and the result says
    so (result.json, the JSON, the table)."""
    out = tmp_path / "exp"
    key = "control.modes.autonomous.trajectory.d0"
    track = "control.tracking_feedforward={window: 0.005, force_max: 0.5, torque_max: 0.05}"
    argv = ["experiment", "III-B3", "--ideal", "--seconds", "4", "--out", str(out), "--json"]
    sets = ["--set", f"{key}=-0.010", "--set", f"{key}=-0.005", "--set", track]
    assert main([*argv, *sets]) == 0
    printed = json.loads(capsys.readouterr().out)["III-B3"]
    saved = json.loads((out / "III-B3" / "result.json").read_text())
    bound = {"window": 0.005, "force_max": 0.5, "torque_max": 0.05}
    assert printed["overrides"] == saved["overrides"]
    assert saved["overrides"] == {key: -0.005, "control.tracking_feedforward": bound}
    # the bound acts (the Lissajous' turns ask for more) and holds
    assert 0.4 < saved["tracking_force_peak_N"] <= 0.5 * (1 + 1e-9), saved
    assert 0.0 < saved["tracking_torque_peak_Nm"] <= 0.05 * (1 + 1e-9), saved
    assert "| III-B3 | tracking feed-forward on the tool, peak |" in (out / "table.md").read_text()
    assert saved["force_model_nominal_N"] == pytest.approx(force_at_distance(-0.005, 250, 3000))
    tele = [json.loads(line) for line in open(out / "III-B3" / "telemetry.jsonl")]
    assert {r["rho_d"][2] for r in tele[-3000:]} == {-0.005}
    assert f"`--set {key}=-0.005`" in (out / "table.md").read_text()
