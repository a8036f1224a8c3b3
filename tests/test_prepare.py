"""``meshimp mesh prepare`` on meshes made by tools, as a clinic has them: a noisy scan of
the phantom (truth: its closed form), a closed marching-cubes torso in cm as STL (truth:
exact geodesics on a finer mesh of the same implicit surface), PLY/OBJ with unwelded
vertices, a CAD mesh with edges shared by three faces, holes, debris, a bow-tie vertex."""

from __future__ import annotations

import json
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh

from meshimp.cli import main
from meshimp.geometry import ComponentError, MeshError, SurfaceModel, TopologyError
from meshimp.geometry.io import read_mesh
from meshimp.geometry.phantom import DEFAULT_PATH, SEMI_AXES_M, height
from meshimp.geometry.prepare import (
    Options,
    PrepareError,
    cut_disk,
    disk_area,
    geodesic_from,
    prepare,
    prepare_file,
)
from tests.meshes import (
    add_bowtie,
    add_debris,
    add_fin,
    depth_noise,
    punch_hole,
    torso_cm,
    unwelded,
)

VIEW = np.array([0.0, 0.0, 1.0])  # the phantom seen from above


@pytest.fixture(scope="module")
def phantom() -> tuple[np.ndarray, np.ndarray]:
    return read_mesh(DEFAULT_PATH)


@pytest.fixture(scope="module")
def torso() -> tuple[np.ndarray, np.ndarray]:
    return torso_cm(0.5)


def _truth_distance(V: np.ndarray) -> np.ndarray:
    """Vertical offset from the phantom's closed form, inside 90% of its footprint (the
    rim of a height field is where smoothing may pull in)."""
    a, b = SEMI_AXES_M
    inside = (V[:, 0] / a) ** 2 + (V[:, 1] / b) ** 2 < 0.9**2
    return np.asarray(V[inside, 2] - height(V[inside, 0], V[inside, 1]))


def test_noisy_scan_meets_the_targets(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    """1 mm depth noise plus 0.2% flying pixels: the defaults give d_max >= 6 mm and stay
    within 0.5 mm RMS of the noise-free surface (issue 17's targets)."""
    V, F = phantom
    noisy = depth_noise(V, 1e-3, VIEW, seed=1, flying=0.002, flying_sigma=4e-3)
    raw = SurfaceModel.from_arrays(noisy, F, use_cache=False)
    out = prepare(noisy, F, "scan")
    model = SurfaceModel.from_arrays(out.V, out.F, use_cache=False)
    err = _truth_distance(out.V)
    assert np.sqrt(np.mean(err**2)) < 0.5e-3
    assert model.d_max >= 6e-3 > raw.d_max
    assert model.distortion is not None and model.distortion.flipped_faces == 0
    # the report measures against the noisy input it was given, not against the truth
    assert out.report["distance_to_input_mm"]["rms"] > 0.2


def test_clean_surface_is_left_nearly_alone(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = phantom
    out = prepare(V, F, "phantom")
    assert np.abs(_truth_distance(out.V)).max() < 0.2e-3
    assert out.report["remesh"]["action"] == "kept"
    k = SurfaceModel.from_arrays(out.V, out.F, use_cache=False).kappa_max
    assert k == pytest.approx(SurfaceModel.from_arrays(V, F, use_cache=False).kappa_max, rel=0.05)


def test_closed_torso_in_cm_as_stl_gives_a_disk(
    torso: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    """Closed, in cm, from marching cubes (zero-area faces included), written as binary
    STL: an 8 cm ROI gives a disk the parametrization accepts with >= 60% of the
    geodesic disk's area, the truth measured on a mesh twice as fine (the front only)."""
    V, F = torso
    stl = tmp_path / "torso.stl"
    trimesh.Trimesh(V, F, process=False).export(stl)
    centre, R = (0.0, 0.12, 0.0), 0.08
    report = prepare_file(stl, tmp_path / "roi.obj", "cm", Options(roi_center=centre, roi_radius=R))
    assert report["repair"]["closed"] and report["repair"]["degenerate_faces"] > 0
    out = SurfaceModel.from_file(tmp_path / "roi.obj", units="cm", use_cache=False)
    assert out.distortion is not None and out.distortion.flipped_faces == 0
    Vf, Ff = torso_cm(0.25, box=((-11.0, 1.0, -11.0), (11.0, 15.0, 11.0)))
    Vf, Ff = _crop(Vf * 1e-2, Ff, np.array(centre), 1.3 * R)
    d_fine = geodesic_from(Vf, Ff, np.array(centre))
    truth = disk_area(Vf, Ff, d_fine, R)
    area = float(igl.doublearea(out.V, out.F).sum() / 2)
    assert area >= 0.6 * truth
    assert area <= 1.02 * truth  # geodesic, not Euclidean: never more than the disk
    assert report["roi"]["area_fraction"] == pytest.approx(area / truth, rel=0.05)
    # every vertex of the result is within R (geodesically, on the fine mesh)
    _, face, _ = igl.point_mesh_squared_distance(out.V, Vf, Ff)
    assert d_fine[Ff[face]].min(axis=1).max() < R + 2 * 5e-3


def _crop(V: np.ndarray, F: np.ndarray, c: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    keep = (np.linalg.norm(V - c, axis=1) < r)[F].all(axis=1)
    used, Fc = np.unique(F[keep], return_inverse=True)
    return V[used], Fc.reshape(-1, 3)


def test_closed_without_roi_is_refused_with_the_hint(torso: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = torso
    with pytest.raises(TopologyError, match=r"closed surface.*--roi-center"):
        prepare(V * 1e-2, F, "torso.stl")


def test_cad_mesh_with_a_fin_debris_and_a_bowtie(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    """50+ edges shared by three faces (a fin along a path), a floating speck, a bow-tie
    vertex: the fin and the speck are split off and dropped, the sheet welded back
    where the fin stood, and the result is the phantom again."""
    V, F = phantom
    start = int(np.argmin(np.linalg.norm(V[:, :2] - [-0.06, 0.0], axis=1)))
    end = int(np.argmin(np.linalg.norm(V[:, :2] - [0.06, 0.0], axis=1)))
    Vc, Fc, shared = add_fin(V, F, start, end, 0.01)
    Vc, Fc = add_debris(Vc, Fc, np.array([0.0, 0.0, 0.2]), 0.005)
    Vc, Fc = add_bowtie(Vc, Fc, int(np.argmin(np.linalg.norm(V[:, :2] - [0, 0.05], axis=1))), 0.003)
    assert shared >= 50
    with pytest.raises(MeshError, match="shared by more than two faces"):
        SurfaceModel.from_arrays(Vc, Fc, use_cache=False)
    out = prepare(Vc, Fc, "cad", Options(smooth_iterations=0))
    rep = out.report["repair"]
    assert rep["non_manifold_edges"] == shared
    assert rep["non_manifold_vertices"] >= 1
    assert rep["components_dropped"] >= 2
    assert len(out.F) == len(F)  # the sheet welded back: no slit left where the fin was
    assert len(igl.boundary_loop_all(out.F)) == 1
    SurfaceModel.from_arrays(out.V, out.F, use_cache=False)


def test_unwelded_ply_and_obj_with_a_hole(
    phantom: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    """Exporters that write every face's corners apart (PLY, OBJ), a dropout hole of
    2 cm: welded, filled, and the filling lies on the surface (the closed form)."""
    V, F = _crop(*phantom, np.array([0.02, -0.02, 0.07]), 0.06)  # a piece: faster, same claim
    Fh = punch_hole(
        V, F, np.array([0.02, -0.02, height(np.array([0.02]), np.array([-0.02]))[0]]), 0.01
    )
    Vu, Fu = unwelded(V, Fh)
    for suffix in (".ply", ".obj"):
        path = tmp_path / f"scan{suffix}"
        trimesh.Trimesh(Vu, Fu, process=False).export(path)
        report = prepare_file(path, tmp_path / f"out{suffix}", "m", Options(smooth_iterations=0))
        # welded as read (as an STL is: tests/test_io_soup.py), none left to repair's merge
        assert len(read_mesh(path)[0]) == len(np.unique(Fh))
        assert report["repair"]["merged_vertices"] == 0
        assert report["holes"]["filled"] == 1 and not report["holes"]["left"]
        out = SurfaceModel.from_file(tmp_path / f"out{suffix}", use_cache=False)
        near = np.linalg.norm(out.V[:, :2] - [0.02, -0.02], axis=1) < 0.008
        assert near.sum() > 10
        assert np.abs(_truth_distance(out.V[near])).max() < 0.3e-3


def test_a_large_hole_is_named(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = phantom
    c = np.array([0.0, 0.0, float(height(np.array([0.0]), np.array([0.0]))[0])])
    Fh = punch_hole(V, F, c, 0.03)
    with pytest.raises(PrepareError, match=r"not a disk.*hole 6\d mm across at.*--max-hole"):
        prepare(V, Fh, "scan")
    # a ROI beside it is fine: the hole is outside
    out = prepare(V, Fh, "scan", Options(roi_center=(0.09, 0.0, 0.07), roi_radius=0.04))
    SurfaceModel.from_arrays(out.V, out.F, use_cache=False)


def test_two_large_components_need_a_roi(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = phantom
    V2 = np.vstack([V, V + [0.0, 0.0, 0.2]])
    F2 = np.vstack([F, F + len(V)])
    with pytest.raises(ComponentError, match=r"2 connected components.*--roi-center"):
        prepare(V2, F2, "two")
    out = prepare(V2, F2, "two", Options(roi_center=(0.0, 0.0, 0.25), roi_radius=0.05))
    assert out.V[:, 2].min() > 0.1  # the upper copy


def test_roi_errors(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = phantom
    with pytest.raises(PrepareError, match=r"ROI centre .* mm from the surface"):
        prepare(V, F, "p", Options(roi_center=(0.0, 0.0, 1.0), roi_radius=0.05))
    with pytest.raises(PrepareError, match="both a centre and a radius"):
        prepare(V, F, "p", Options(roi_center=(0.0, 0.0, 0.0)))


def test_cut_disk_shrinks_until_it_is_a_disk() -> None:
    """A closed cylinder (trimesh's primitive) with a ROI larger than half its
    circumference wraps around into an annulus: the cut shrinks the radius until it is
    a disk, and every vertex kept is within the radius used."""
    m = trimesh.creation.cylinder(radius=0.05, height=0.8, sections=40).subdivide_to_size(0.02)
    V, F = np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)
    d = geodesic_from(V, F, np.array([0.05, 0.0, 0.0]))
    Vd, Fd, info = cut_disk(V, F, d, 0.2, "cyl")
    assert info["shrunk"] > 0 and info["radius_used_mm"] < 0.99 * np.pi * 0.05 * 1e3
    assert len(igl.boundary_loop_all(Fd)) == 1
    SurfaceModel.from_arrays(Vd, Fd, use_cache=False)


def test_remesh_to_a_target_edge_within_tolerance(phantom: tuple[np.ndarray, np.ndarray]) -> None:
    V, F = _crop(*phantom, np.array([0.06, 0.04, 0.08]), 0.06)  # the mound and its slopes
    for edge, action in ((4e-3, "decimated"), (1.2e-3, "subdivided")):
        out = prepare(V, F, "p", Options(edge_length=edge, smooth_iterations=0))
        m = out.report["remesh"]
        assert m["action"] == action
        assert m["edge_out_mm"] == pytest.approx(edge * 1e3, rel=0.25)
        assert m["max_mm"] <= m["tolerance_mm"]
        assert np.abs(_truth_distance(out.V)).max() < 0.5e-3
    with pytest.raises(PrepareError, match="more than the tolerance"):
        prepare(V, F, "p", Options(edge_length=0.02, tolerance=1e-6, smooth_iterations=0))


def test_cli_prepare_json_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "p.obj"
    rc = main(["mesh", "prepare", str(DEFAULT_PATH), "--out", str(out), "--roi-center", "0", "0",
               "0.08", "--roi-radius", "0.06", "--json"])  # fmt: skip
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("vertices", "faces", "area_cm2", "kappa_max_per_m", "r_min_mm", "d_max_mm"):
        assert key in report["before"] and key in report["after"]
    assert report["distortion"]["flipped_faces"] == 0 and out.exists()
    assert main(["mesh", "prepare", str(out), "--out", str(tmp_path / "q.stl")]) == 0
    assert "d_max mm" in capsys.readouterr().out
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    assert main(["mesh", "prepare", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("meshimp: error:") and "Traceback" not in err
    assert main(["mesh", "prepare", str(DEFAULT_PATH), "--out", str(tmp_path / "x.txt")]) == 2
    assert "output format" in capsys.readouterr().err
