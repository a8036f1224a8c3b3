"""Red team, session 15: this session's changes as a faulty drive, a hostile local user
and a careless operator would meet them.

The weld at the read (``io.read_mesh``): vertices at one position are one, and only
those (a mesh far from the origin kept whole, where trimesh's merge, rounding to 1e-8
of the file's unit in int64, folded every x beyond 9.2e10 onto one value and welded
distinct vertices), unreferenced vertices still reach the validation's note (the merge
dropped a PLY's unsaid: a file cut short leaves vertices no face uses), -0.0 as 0.0, a
NaN named by its id in the file. An ASCII PLY cut short (a faulty drive, a copy
interrupted): trimesh reads the rows there are and nothing says so, a cut row as a
wrong face. The mode switch that waits for a ramp: a time before the switch's (an
update given an earlier t) blends within the two modes' torques, where the smoothstep
outside [0, 1] multiplied them (a = 107 for a t 1 s before the switch), and a ramp time
that is not finite is refused. The status with a pending switch is JSON while FAULT.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from meshimp.bridge.inproc import InprocTransport
from meshimp.bridge.service import ServiceLoop, WatchdogLimits
from meshimp.control.controller import JointState
from meshimp.control.modes import Autonomous, Controller, HandsOn, Teleop
from meshimp.control.scene import Scene
from meshimp.geometry import SurfaceModel, cache
from meshimp.geometry.errors import (
    DegenerateFaceError,
    MeshError,
    MeshFileError,
    NonFiniteVertexError,
    NonManifoldError,
)
from meshimp.geometry.io import read_mesh
from tests.meshes import add_bowtie, unwelded
from tests.surfaces import sphere_cap
from tests.test_modes import K_FREE_S, K, _law, _still, scene  # noqa: F401 (the fixture)

Float = np.ndarray


def _obj(path: Path, V: Float, F: np.ndarray) -> Path:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(V, float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(F).tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


CAP = sphere_cap(0.1, 0.6, 12)


# -- the weld ----------------------------------------------------------------------------


@pytest.mark.parametrize("offset", [1e10, 1e11, 1e13])
def test_the_weld_keeps_distinct_vertices_of_a_mesh_far_from_the_origin(
    tmp_path: Path, offset: float
) -> None:
    """A cap in mm at x = offset mm, a soup: welded to the indexed cap, as many vertices
    (trimesh's merge: 72 of 144 at 1e11, 'degenerate faces' and a RuntimeWarning)."""
    V, F = CAP
    Vf = V * 1000 + [offset, 0.0, 0.0]
    Vr, Fr = read_mesh(_obj(tmp_path / "far.obj", *unwelded(Vf, F)))
    assert (len(Vr), len(Fr)) == (len(V), len(F))
    np.testing.assert_array_equal(Vr[Fr], Vf[F])


def test_only_vertices_at_one_position_are_welded(tmp_path: Path) -> None:
    """Two vertices 5e-9 apart (in m) are two, whatever the file's unit; -0.0 and 0.0
    are one position (and the exact copies of a soup one vertex)."""
    V, F = CAP
    centre = 6 * 12 + 6  # (an inner vertex: six faces, six copies in the soup)
    V = V - V[centre]  # (at the origin: its copies' zeros written as -0.0 and 0.0)
    soup_V, soup_F = unwelded(V, F)
    copies = np.flatnonzero((F == centre).ravel())
    soup_V[copies[::2]] *= -1.0
    assert np.signbit(soup_V[copies]).any() and not np.signbit(soup_V[copies]).all()
    Vr, Fr = read_mesh(_obj(tmp_path / "zero.obj", soup_V, soup_F))
    assert len(Vr) == len(V)
    near = np.array([[0.1234567849, 0, 0], [0.1234567801, 0, 0], [0, 0.1, 0]])
    Vn, _ = read_mesh(_obj(tmp_path / "near.obj", near, np.array([[0, 1, 2]])))
    assert len(Vn) == 3


def test_unreferenced_vertices_are_noted_as_from_arrays_notes_them(tmp_path: Path) -> None:
    """A PLY whose last faces are lost leaves vertices no face uses: the model says so,
    as before the weld (trimesh's merge dropped them before the validation could note
    them; an OBJ's parse drops them itself, and says nothing, as it always did)."""
    V, F = CAP
    cut = F[: len(F) - 20]
    ply = tmp_path / "cut.ply"
    ply.write_bytes(trimesh.exchange.ply.export_ply(trimesh.Trimesh(V, cut, process=False)))
    model = SurfaceModel.from_file(ply, use_cache=False)
    arrays = SurfaceModel.from_arrays(V, cut, use_cache=False)
    assert any("unreferenced" in n for n in arrays.notes)
    assert [n for n in model.notes if "unreferenced" in n] == [
        n for n in arrays.notes if "unreferenced" in n
    ]


def test_a_nan_of_a_soup_is_named_by_its_id_in_the_file(tmp_path: Path) -> None:
    """(Holds) refused before the weld, by the file's vertex id, not welded together."""
    soup_V, soup_F = unwelded(*CAP)
    soup_V[[7, 40]] = np.nan
    obj = tmp_path / "nan.obj"
    obj.write_text(
        "".join(f"v {x} {y} {z}\n" for x, y, z in soup_V.tolist())
        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in soup_F.tolist())
    )
    with pytest.raises(NonFiniteVertexError, match=r"\[7, 40\]"):
        read_mesh(obj)


def _welded_defect(kind: str) -> tuple[Float, np.ndarray]:
    V, F = CAP
    centre = 6 * 12 + 6
    if kind == "duplicate face":
        return V, np.vstack([F, F[40:41]])
    if kind == "opposite duplicate":
        return V, np.vstack([F, F[40:41, ::-1]])
    if kind == "bow-tie":
        return add_bowtie(V, F, centre, 0.01)
    V = V.copy()  # (two corners of a face at one position: a zero-length edge)
    V[F[40, 1]] = V[F[40, 0]]
    return V, F


@pytest.mark.parametrize(
    ("kind", "error", "what"),
    [
        ("duplicate face", NonManifoldError, "shared by more than two faces"),
        ("opposite duplicate", NonManifoldError, "shared by more than two faces"),
        ("bow-tie", NonManifoldError, "non-manifold vertices"),
        ("zero-length edge", DegenerateFaceError, r"degenerate faces .*\b40\b"),
    ],
)
def test_a_soup_welded_into_a_defect_is_refused_as_the_indexed_mesh_is(
    tmp_path: Path, kind: str, error: type[MeshError], what: str
) -> None:
    """(Holds) what the weld makes of a soup is validated as the mesh it is: a face
    twice (either winding), a bow-tie, two corners of a face at one position."""
    V, F = _welded_defect(kind)
    with pytest.raises(error, match=what):
        SurfaceModel.from_arrays(V, F, use_cache=False)
    with pytest.raises(error, match=what):
        SurfaceModel.from_file(_obj(tmp_path / "soup.obj", *unwelded(V, F)), use_cache=False)


# -- an ASCII PLY cut short ----------------------------------------------------------------


def _ascii_ply() -> tuple[bytes, int, int]:
    V, F = CAP
    data = trimesh.exchange.ply.export_ply(trimesh.Trimesh(V, F, process=False), encoding="ascii")
    return data, len(V), len(F)


@pytest.mark.parametrize(
    "where", ["in the faces", "in the vertices", "mid-row", "mid-number", "none left"]
)
def test_an_ascii_ply_cut_short_is_refused_naming_its_last_line(tmp_path: Path, where: str) -> None:
    """trimesh reads the rows there are (209 of 392 faces at 80 %, a cut last row as a
    wrong face or none) and the model was built on what was left, no note."""
    data, nv, nf = _ascii_ply()
    head = data.index(b"end_header\n") + len(b"end_header\n")
    rows = data[head:].splitlines(keepends=True)
    keep = {"in the faces": nv + nf // 2, "in the vertices": nv // 2, "none left": 0}
    if where in keep:
        cut = data[:head] + b"".join(rows[: keep[where]])
    else:  # (the last face row without its last index, or its last digits)
        cut = data[: len(data) - (4 if where == "mid-row" else 2)]
    ply = tmp_path / "cut.ply"
    ply.write_bytes(cut)
    lines = cut.count(b"\n") + (not cut.endswith(b"\n"))
    with pytest.raises(MeshFileError, match=rf"^{ply}:{lines}: ASCII PLY .*cut short") as exc:
        read_mesh(ply)
    # (a cut within the last row reads as a whole row: the user is told what a complete
    # file needs)
    assert (where not in keep) == ("end its last row with a line end" in str(exc.value))
    for whole in (data, data.replace(b"\n", b"\r\n")):  # (whole, it reads; CRLF too)
        ply.write_bytes(whole)
        assert len(read_mesh(ply)[1]) == nf


@pytest.mark.parametrize("row", [0, 5, -1])
def test_a_blank_line_among_an_ascii_plys_rows_is_named(tmp_path: Path, row: int) -> None:
    """Before the first vertex, among them, before the last face: trimesh failed naming
    no line ('cannot read as PLY: index 0 is out of bounds for axis 0 with size 0')."""
    data, _, _ = _ascii_ply()
    head = data.index(b"end_header\n") + len(b"end_header\n")
    rows = data[head:].splitlines(keepends=True)
    k = row % len(rows)
    ply = tmp_path / "blank.ply"
    ply.write_bytes(data[:head] + b"".join(rows[:k]) + b"\n" + b"".join(rows[k:]))
    line = data[:head].count(b"\n") + k + 1
    with pytest.raises(MeshFileError, match=rf"^{ply}:{line}: ASCII PLY has a blank line"):
        read_mesh(ply)


def test_a_cache_entry_is_not_served_for_a_larger_mesh_of_the_same_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """(Holds) an entry made for scan.stl, then scan.stl replaced by one over the limit
    (here the limit lowered between the two): no hit, the limit refuses it."""
    import meshimp.geometry.surface as surface

    small, big = sphere_cap(0.1, 0.6, 10), sphere_cap(0.1, 0.6, 14)
    stl = tmp_path / "scan.stl"
    trimesh.Trimesh(*small, process=False).export(stl)
    SurfaceModel.from_file(stl, cache_dir=tmp_path / "cache")
    assert SurfaceModel.from_file(stl, cache_dir=tmp_path / "cache").timings.get("cached")
    monkeypatch.setattr(surface, "MAX_FACES", len(small[1]))
    trimesh.Trimesh(*big, process=False).export(stl)
    with pytest.raises(MeshFileError, match=rf"{len(big[1])} faces, more than the "):
        SurfaceModel.from_file(stl, cache_dir=tmp_path / "cache")


# -- the switch that waits for a ramp ----------------------------------------------------------


def _controller(scene: Scene) -> Controller:  # noqa: F811
    law = _law(scene, rate=1e9)
    q = scene.q_start
    rho0 = scene.task.evaluate(*scene.robot.dynamics(q, np.zeros(7))[:2]).rho
    modes = {
        "hands_on": HandsOn(law, K_FREE_S, d=0.005),
        "autonomous": Autonomous(law, K, _still((rho0[0] + 0.01, rho0[1] - 0.01))),
    }
    return Controller(law, modes, "hands_on", ramp_time=0.3)


def test_an_earlier_time_blends_within_the_two_modes_torques(scene: Scene) -> None:  # noqa: F811
    """A switch at t = 1 s, then an update given t = 0 (a clock set back, a caller's
    restart without ``restart()``): the torque is between the two modes' (at a = 0 and
    a = 1), not the smoothstep's a = 107 (x = -3.3) times their difference."""
    state = JointState(scene.q_start.copy(), np.zeros(7), np.zeros(7))
    ctl = _controller(scene)
    ctl.update(state, 0.9)
    ctl.switch("autonomous")
    old = ctl.update(state, 1.0).tau.copy()  # (a = 0: hands_on's)
    new = ctl.update(state, 1.3).tau.copy()  # (a = 1)
    assert np.abs(new - old).max() > 0.1  # (the two differ)
    ctl = _controller(scene)
    ctl.update(state, 0.9)
    ctl.switch("autonomous")
    ctl.update(state, 1.0)
    back = ctl.update(state, 0.0).tau
    lo, hi = np.minimum(old, new), np.maximum(old, new)
    assert np.all((back >= lo - 1e-6) & (back <= hi + 1e-6)), (back, old, new)


@pytest.mark.parametrize("ramp", [float("nan"), float("inf")])
def test_a_ramp_time_that_is_not_finite_is_refused(scene: Scene, ramp: float) -> None:  # noqa: F811
    """NaN passed ``ramp_time <= 0`` (a NaN torque blend, a ramp that never ends); inf a
    ramp that never ends, every switch asked for after the first waiting for ever."""
    ctl = _controller(scene)
    with pytest.raises(ValueError, match="ramp_time"):
        Controller(ctl.law, ctl.modes, "hands_on", ramp_time=ramp)


def test_teleop_commands_follow_the_switch_that_will_run(scene: Scene) -> None:  # noqa: F811
    """(Holds) during a ramp into teleop, a request to leave it refuses the operator's
    commands, naming it; a later request back to teleop (the last wins) takes them
    again; a hundred requests in one cycle are one, the last."""
    law = _law(scene, rate=1e9)
    modes = {"hands_on": HandsOn(law, K_FREE_S, d=0.005), "teleop": Teleop(law, K, d=0.004)}
    ctl = Controller(law, modes, "hands_on", ramp_time=0.3)
    state = JointState(scene.q_start.copy(), np.zeros(7), np.zeros(7))
    ctl.update(state, 0.0)
    ctl.switch("teleop")
    ctl.update(state, 0.1)
    v = np.array([0.01, 0.0])
    ctl.teleop(0.1, v)
    ctl.switch("hands_on")
    with pytest.raises(ValueError, match=r"now teleop \(switching to hands_on\)"):
        ctl.teleop(0.1, v)
    for k in range(100):
        ctl.switch(("hands_on", "teleop")[k % 2])
    assert ctl.pending == "teleop"
    ctl.teleop(0.1, v)
    ctl.update(state, 0.5)
    assert (ctl.mode.name, ctl.pending) == ("teleop", None)


def test_the_status_with_a_switch_waiting_is_json_while_faulted(scene: Scene) -> None:  # noqa: F811
    """(Holds) a switch asked for during a ramp, then FAULT: the status names both modes
    and is JSON; after reset the pending switch still waits (the loop runs no update)."""
    ours, _ = InprocTransport.pair()
    ctl = _controller(scene)
    loop = ServiceLoop(ours, ctl, 3000.0, WatchdogLimits())
    loop.configure()
    state = JointState(scene.q_start.copy(), np.zeros(7), np.zeros(7))
    ctl.update(state, 0.0)
    ctl.switch("autonomous")
    ctl.update(state, 0.1)
    ctl.switch("hands_on")
    loop._fault("red team")
    snap = json.loads(json.dumps(loop.snapshot(), allow_nan=False))
    assert (snap["state"], snap["mode"], snap["mode_pending"]) == (
        "fault",
        "autonomous",
        "hands_on",
    )


# -- the cache key -----------------------------------------------------------------------------


def test_an_editors_lock_file_beside_the_modules_leaves_the_key_as_it_is(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Emacs marks a buffer edited as '.#io.py', a symlink to nowhere, in the package's
    folder (an editable install's is the checkout): the key globbed '*.py', read it and
    every surface load ended in FileNotFoundError. What no import can load leaves it."""
    here = Path(cache.__file__).resolve().parent
    copy = tmp_path / "geometry"
    copy.mkdir()
    for source in here.glob("*.py"):
        if source.stem.isidentifier():
            (copy / source.name).write_bytes(source.read_bytes())
    want = cache.key([b"mesh"], {"units": "m"})
    (copy / ".#io.py").symlink_to("someone@host.1234:1700000000")
    monkeypatch.setattr(cache, "__file__", str(copy / "cache.py"))
    assert cache.key([b"mesh"], {"units": "m"}) == want
