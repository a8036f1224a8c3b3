"""``meshimp register``: touch registration against a known pose, on a marching-cubes
torso with features, trimesh's sphere and cylinder (free directions known in closed
form), CSV and config errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial.transform import Rotation

from meshimp.cli import main
from meshimp.cli.register import write_pose
from meshimp.geometry.phantom import DEFAULT_PATH
from meshimp.geometry.register import RegistrationError, pose_matrix, read_points, register
from tests.meshes import torso_cm
from tests.surfaces import grid_mesh

T_TRUE = pose_matrix([0.55, 0.02, 0.1], [0.05, -0.1, 0.3])


def _touch(V: np.ndarray, ids: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    return (V[ids] + rng.normal(0.0, sigma, (len(ids), 3))) @ T_TRUE[:3, :3].T + T_TRUE[:3, 3]


def _off(rng: np.random.Generator, mm: float, deg: float) -> np.ndarray:
    """T_TRUE moved by mm and turned by deg about a random axis, in the surface frame."""
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    D = pose_matrix(d / np.linalg.norm(d) * mm * 1e-3, [0.0, 0.0, 0.0])
    D[:3, :3] = Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(deg)).as_matrix()
    return T_TRUE @ D


@pytest.fixture(scope="module")
def torso() -> tuple[np.ndarray, np.ndarray]:
    V, F = torso_cm(0.5)
    return V * 1e-2, F


def test_pose_from_25_touches_on_a_surface_with_features(
    torso: tuple[np.ndarray, np.ndarray],
) -> None:
    """Issue 17's target: 25 touches over the front's features, 0.5 mm noise per axis, a
    guess 20 mm / 6 degrees off. The error is measured where the touches are (their
    centroid) and as the rotation angle. Statistical: over 12 seeds at least 10 within
    1.5 mm and all within 1 degree and 3 mm; the reported std bounds the error."""
    V, F = torso
    region = np.flatnonzero(
        (V[:, 1] > 0.05) & (np.abs(V[:, 0]) < 0.11) & (V[:, 2] > -0.1) & (V[:, 2] < 0.18)
    )
    errs = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        ids = rng.choice(region, 25, replace=False)
        r = register(V, F, _touch(V, ids, 0.5e-3, rng), _off(rng, 20.0, 6.0))
        E = np.linalg.inv(T_TRUE) @ r.T_base_surface
        c = V[ids].mean(axis=0)
        err = float(np.linalg.norm(E[:3, :3] @ c + E[:3, 3] - c)) * 1e3
        angle = float(np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()))
        assert angle < 1.0 and err < 3.0
        assert err < 3.0 * r.std_mm
        assert r.unconstrained == () and r.outliers.size == 0
        assert 0.3 < r.rms_mm < 0.7  # the normal component of the noise
        errs.append(err)
    assert sum(e < 1.5 for e in errs) >= 10


def test_outlier_touches_do_not_pull_the_fit(torso: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = torso
    rng = np.random.default_rng(7)
    region = np.flatnonzero((V[:, 1] > 0.05) & (np.abs(V[:, 2]) < 0.18))
    ids = rng.choice(region, 25, replace=False)
    P = _touch(V, ids, 0.2e-3, rng)
    T0 = _off(rng, 20.0, 6.0)
    clean = register(V, F, P, T0)
    P[[3, 11]] += T_TRUE[:3, 1] * 0.015  # two touches 15 mm off the skin
    r = register(V, F, P, T0)
    assert set(r.outliers.tolist()) == {3, 11} and clean.outliers.size == 0
    # the fit is the one without them, to a fraction of its own uncertainty
    E = np.linalg.inv(clean.T_base_surface) @ r.T_base_surface
    assert np.degrees(Rotation.from_matrix(E[:3, :3]).magnitude()) < 0.1
    c = V[ids].mean(axis=0)
    assert np.linalg.norm(E[:3, :3] @ c + E[:3, 3] - c) < 0.3e-3
    assert abs(r.residuals_mm[3]) > 10 and r.rms_mm < 0.5


def test_a_sphere_leaves_its_rotations_free() -> None:
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    V, F = np.asarray(s.vertices), np.asarray(s.faces, dtype=np.int64)
    rng = np.random.default_rng(1)
    ids = rng.choice(np.flatnonzero(V[:, 2] > 0.03), 25, replace=False)
    r = register(V, F, _touch(V, ids, 0.3e-3, rng), _off(rng, 5.0, 3.0))
    kinds = sorted(f.kind for f in r.unconstrained)
    assert kinds == ["rotation"] * 3
    centre = T_TRUE[:3, 3]  # the sphere's centre in the base frame
    for f in r.unconstrained:
        # every free axis passes through the centre
        p, a = np.array(f.point), np.array(f.axis)
        assert np.linalg.norm(np.cross(centre - p, a)) < 2e-3
    # the constrained part, the centre, is found
    assert np.linalg.norm(r.T_base_surface[:3, 3] - centre) < 1e-3


def test_a_cylinder_leaves_its_axis_free() -> None:
    c = trimesh.creation.cylinder(radius=0.1, height=0.4, sections=360).subdivide_to_size(0.01)
    V, F = np.asarray(c.vertices), np.asarray(c.faces, dtype=np.int64)
    rng = np.random.default_rng(2)
    ids = rng.choice(np.flatnonzero((np.abs(V[:, 2]) < 0.15) & (V[:, 1] > 0.02)), 25, replace=False)
    r = register(V, F, _touch(V, ids, 0.3e-3, rng), _off(rng, 5.0, 3.0))
    axis = T_TRUE[:3, 2]
    by_kind = {f.kind: f for f in r.unconstrained}
    assert sorted(by_kind) == ["rotation", "translation"]
    assert abs(np.dot(by_kind["translation"].axis, axis)) > 0.99
    assert abs(np.dot(by_kind["rotation"].axis, axis)) > 0.99
    p = np.array(by_kind["rotation"].point)
    assert np.linalg.norm(np.cross(p - T_TRUE[:3, 3], axis)) < 2e-3  # on the axis


def test_read_points_names_the_line(tmp_path: Path) -> None:
    p = tmp_path / "p.csv"
    p.write_text("x,y,z\n0.1,0.2,0.3\n0.1,oops,0.3\n")
    with pytest.raises(RegistrationError, match=r"p.csv:3: not numbers"):
        read_points(p)
    p.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(RegistrationError, match=r"p.csv:1: the header must be x,y,z"):
        read_points(p)
    p.write_text("x,y,z\n1,2\n")
    with pytest.raises(RegistrationError, match=r"p.csv:2: expected 3 values"):
        read_points(p)
    p.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(RegistrationError, match="at least 6 touches"):
        register(np.eye(3), np.array([[0, 1, 2]]), read_points(p)[0], np.eye(4))


def test_write_pose_keeps_the_rest(tmp_path: Path) -> None:
    cfg = tmp_path / "service.yaml"
    text = (
        "# site config\nrobot:\n  model: robots/miro.xml\nsurface:\n  mesh: phantoms/torso.obj\n"
        "  position: [0.55, 0.0, 0.0]   # mesh frame in the base\n  units: m\ncontrol:\n"
        "  rate_hz: 3000\n"
    )
    cfg.write_text(text)
    write_pose(cfg, [0.5, 0.01, -0.02], [0.1, 0.2, 0.3])
    new = cfg.read_text()
    data = yaml.safe_load(new)
    assert data["surface"]["position"] == [0.5, 0.01, -0.02]
    assert data["surface"]["rpy"] == [0.1, 0.2, 0.3]
    assert data["control"] == {"rate_hz": 3000} and data["surface"]["units"] == "m"
    assert "# site config" in new and "# mesh frame in the base" in new
    (tmp_path / "flow.yaml").write_text("surface: {mesh: a.obj}\n")
    with pytest.raises(RegistrationError, match="block mapping"):
        write_pose(tmp_path / "flow.yaml", [0, 0, 0], [0, 0, 0])


def test_cli_register_on_the_phantom(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The README's example: touches on the bundled phantom, the pose written into a
    copy of the hands-on config, and what build.py makes of it is the fitted pose."""
    from meshimp.geometry.io import read_mesh

    V, F = read_mesh(DEFAULT_PATH)
    rng = np.random.default_rng(4)
    P = _touch(V, rng.choice(len(V), 30, replace=False), 0.2e-3, rng)
    csv = tmp_path / "touches.csv"
    csv.write_text("x,y,z\n" + "\n".join(",".join(f"{v:.6f}" for v in p) for p in P) + "\n")
    cfg = tmp_path / "hands_on.yaml"
    cfg.write_text(
        "surface:\n  mesh: phantoms/torso.obj\n  position: [0, 0, 0]\n  rpy: [0, 0, 0]\n"
    )
    rpy = np.degrees(Rotation.from_matrix(T_TRUE[:3, :3]).as_euler("xyz"))
    init = [*(T_TRUE[:3, 3] + [0.01, -0.01, 0.005]), *(rpy + [2.0, -1.0, 3.0])]
    argv = ["register", "--points", str(csv), "--init", *map(str, init), "--write-config", str(cfg)]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"T_base_surface", "rms_mm", "residuals_mm", "unconstrained"}
    assert len(out["residuals_mm"]) == 30
    s = yaml.safe_load(cfg.read_text())["surface"]
    assert np.allclose(pose_matrix(s["position"], s["rpy"]), out["T_base_surface"], atol=2e-6)
    assert np.allclose(out["T_base_surface"], T_TRUE, atol=5e-3)
    assert main(argv) == 0 and "unconstrained" in capsys.readouterr().out
    assert main(["register", "--points", str(tmp_path / "none.csv"), "--init", *["0"] * 6]) == 2
    assert "cannot read points" in capsys.readouterr().err


CONFIG = "surface:\n  mesh: phantoms/torso.obj\n  position: [0, 0, 0]\n"
STRANGER = 65534  # nobody (the tests run as root); also nogroup, a group with a member


def test_write_pose_keeps_the_configs_mode_owner_and_group(tmp_path: Path) -> None:
    """The config is replaced atomically (a new file renamed over it), so the new file
    gets the old one's mode, owner and group: a 0640 config of the operators' group
    stays readable by them and by no one else (mkstemp's 0600 root:root did not)."""
    import os

    cfg = tmp_path / "service.yaml"
    cfg.write_text(CONFIG)
    os.chown(cfg, STRANGER, STRANGER)
    os.chmod(cfg, 0o640)
    write_pose(cfg, [0.5, 0.0, 0.0], [0.0, 0.0, 0.1])
    st = os.stat(cfg)
    assert (st.st_uid, st.st_gid, st.st_mode & 0o7777) == (STRANGER, STRANGER, 0o640)
    assert yaml.safe_load(cfg.read_text())["surface"]["rpy"] == [0.0, 0.0, 0.1]
    assert [p.name for p in tmp_path.iterdir()] == ["service.yaml"]  # no temporary left


@pytest.mark.parametrize(("owner", "mode"), [(0, 0o777), (STRANGER, 0o755)])
def test_write_pose_refuses_a_directory_another_user_can_change(
    tmp_path: Path, owner: int, mode: int, capsys: pytest.CaptureFixture[str]
) -> None:
    """There the other user could swap the config for their file, or the temporary for
    a link, between the check and the rename (``geometry.io.create``'s rule): refused in
    one line naming the directory, the config as it was."""
    import os

    shared = tmp_path / "shared"
    shared.mkdir()
    os.chown(shared, owner, owner)
    shared.chmod(mode)
    cfg = shared / "service.yaml"
    cfg.write_text(CONFIG)
    with pytest.raises(RegistrationError, match=f"{cfg}: cannot write the config: .*{shared} "):
        write_pose(cfg, [0.5, 0.0, 0.0], [0.0, 0.0, 0.1])
    assert cfg.read_text() == CONFIG
    assert [p.name for p in shared.iterdir()] == ["service.yaml"]


def test_write_pose_does_not_replace_a_symlink_planted_after_the_check(tmp_path: Path) -> None:
    """The command refuses a symlinked config up front (name its target); one made
    after that check is not replaced by a file (nor written through)."""
    target = tmp_path / "real.yaml"
    target.write_text(CONFIG)
    link = tmp_path / "service.yaml"
    link.symlink_to(target)
    with pytest.raises(RegistrationError, match=f"{link}: cannot write the config: .*symlink"):
        write_pose(link, [0.5, 0.0, 0.0], [0.0, 0.0, 0.1])
    assert link.is_symlink() and target.read_text() == CONFIG


def _csv(path: Path, P: np.ndarray, blank_after: int | None = None) -> Path:
    rows = [",".join(f"{v!r}" for v in p) for p in P.tolist()]
    if blank_after is not None:
        rows.insert(blank_after, "")  # (a blank line: the touches' lines are not index + 2)
    path.write_text("x,y,z\n" + "\n".join(rows) + "\n")
    return path


def _phantom_touches(k: int, rng: np.random.Generator) -> np.ndarray:
    """k touches on the bundled phantom at T_TRUE, exact."""
    from meshimp.geometry.io import read_mesh

    V, _ = read_mesh(DEFAULT_PATH)
    return _touch(V, rng.choice(len(V), k, replace=False), 0.0, rng)


INIT_NEAR = [
    *(T_TRUE[:3, 3] + [0.005, -0.005, 0.0]),
    *np.degrees(Rotation.from_matrix(T_TRUE[:3, :3]).as_euler("xyz")) + 1.0,
]


def test_touches_off_the_surface_are_refused_and_not_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Touches 0-50 mm off the phantom along z (all but one inliers of the robust fit)
    were a pose with exit 0 that --write-config wrote. Refused in one line: the RMS
    residual, the worst touch by index and line, the limit; the config unchanged. The
    operator can widen the limit deliberately."""
    rng = np.random.default_rng(5)
    P = _phantom_touches(12, rng)
    P[:, 2] += rng.uniform(-0.05, 0.05, len(P))
    csv = _csv(tmp_path / "t.csv", P, blank_after=3)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG)
    argv = ["register", "--points", str(csv), "--init", *map(str, INIT_NEAR)]
    assert main([*argv, "--write-config", str(cfg)]) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and cap.out == "", cap
    m = re.search(
        r"RMS residual ([\d.]+) mm .* worst touch (\d+) \(line (\d+)\) ([-+][\d.]+) mm"
        r".* --max-residual 5 mm",
        err,
    )
    assert m is not None, err
    assert float(m[1]) > 10.0
    i, line = int(m[2]), int(m[3])
    assert line == i + 2 + (i >= 3)  # the header, and the blank line after the third touch
    assert cfg.read_text() == CONFIG
    # (so far off, the fit's std is also above FREE_MOTION: both widened on purpose)
    assert main([*argv, "--json", "--max-residual", "100", "--allow-unconstrained"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rms_mm"] == pytest.approx(float(m[1]), abs=0.05)
    assert abs(out["residuals_mm"][i]) == pytest.approx(abs(float(m[4])), abs=0.05)
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(SystemExit, match="2"):
            main([*argv, "--max-residual", bad])
        assert "--max-residual" in capsys.readouterr().err


def test_the_default_limit_takes_touches_on_a_real_body() -> None:
    """The README's justification of --max-residual's 5 mm: 20 touches on the emulator's
    body model (the phantom with its 1.5 mm shape error and 0.25 mm scan noise, moved by
    its registration error) pressed 0-4 mm into the skin fit the phantom's mesh at an
    RMS of 1-2 mm, well inside the limit; the pose is the body's within 10 mm where the
    touches are (the smooth shape error lets it slide along the surface: some of these
    seeds' std are above FREE_MOTION, which ``check`` refuses on its own)."""
    from meshimp.geometry.io import read_mesh
    from meshimp.geometry.register import MAX_RESIDUAL_MM, check
    from meshimp.hw_sim.realism import Body, BodyModel

    V, F = read_mesh(DEFAULT_PATH)
    origin = (0.55, 0.0, 0.0)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        body = Body(BodyModel(), origin, rng)
        u = V[rng.choice(len(V), 20, replace=False)].copy()
        u[:, 2] = body.height(u[:, 0], u[:, 1])
        pressed = rng.uniform(0.0, 4e-3, len(u))
        P = (u - pressed[:, None] * [0.0, 0.0, 1.0]) @ body.R.T + body.origin + body.offset
        r = register(V, F, P, pose_matrix(origin, [0.0, 0.0, 0.0]))
        assert r.rms_mm < MAX_RESIDUAL_MM / 2, r.rms_mm
        check(r, list(range(2, 22)), allow_unconstrained=True)  # the residuals accepted
        truth = pose_matrix(body.origin + body.offset, body.rotvec)
        truth[:3, :3] = body.R
        c = u.mean(axis=0)
        err = (
            r.T_base_surface[:3, :3] @ c
            + r.T_base_surface[:3, 3]
            - (truth[:3, :3] @ c + truth[:3, 3])
        )
        assert np.linalg.norm(err) < 10e-3


@pytest.mark.parametrize("case", ["identical", "collinear"])
def test_unconstrained_directions_are_refused_unless_allowed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    """Six touches at one point, or along a line, leave directions no touch constrains:
    their std was shown as up to 1e149 mm (a 1e-300 floor), and the pose, arbitrary
    along them, was written. Now they are reported as not constrained at all (null in
    JSON), and the registration is refused unless --allow-unconstrained."""
    t = np.linspace(-0.05, 0.05, 20)
    V, F = grid_mesh(lambda u, v: np.stack([u, v, 0 * u], axis=-1), t, t)  # a plane z = 0
    s = np.zeros(6) if case == "identical" else np.linspace(-0.03, 0.03, 6)
    P = np.column_stack([s, 0 * s, 0 * s]) + [0.55, 0.0, 0.0]
    csv = _csv(tmp_path / "t.csv", P)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG)
    argv = [
        "register",
        "--mesh",
        str(_plane_obj(tmp_path, V, F)),
        "--points",
        str(csv),
        "--init",
        "0.55",
        "0",
        "0",
        "0",
        "0",
        "0",
        "--write-config",
        str(cfg),
    ]
    assert main(argv) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and "--allow-unconstrained" in err, err
    assert "not constrained at all" in err and "e+" not in err, err
    assert cfg.read_text() == CONFIG
    assert main([*argv, "--allow-unconstrained"]) == 0
    out = capsys.readouterr().out
    assert "not constrained at all" in out and "e+" not in out, out
    assert main([*argv, "--allow-unconstrained", "--json"]) == 0
    js = json.loads(capsys.readouterr().out)  # strict JSON: no Infinity
    assert js["std_mm"] is None and None in [f["std_mm"] for f in js["unconstrained"]]


def _plane_obj(tmp_path: Path, V: np.ndarray, F: np.ndarray) -> Path:
    p = tmp_path / "plane.obj"
    trimesh.Trimesh(V, F, process=False).export(p)
    return p
