"""``meshimp mesh inspect``: load, validate, preprocess and summarize a mesh;
``meshimp mesh prepare``: turn a scan into a surface the controller accepts."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from meshimp.cli import args as args_
from meshimp.geometry.phantom import DEFAULT_PATH as PHANTOM_PATH


def mesh_inspect(args: argparse.Namespace) -> int:
    from meshimp.geometry import SurfaceModel

    model = SurfaceModel.from_file(
        args.path,
        units=args.units,
        parametrize=not args.no_parametrize,
        use_cache=not args.no_cache,
    )
    info: dict[str, Any] = {
        "path": str(args.path),
        "vertices": len(model.V),
        "faces": len(model.F),
        "kappa_max_per_m": model.kappa_max,
        "r_min_mm": model.r_min * 1e3,
        "d_max_recommended_mm": model.d_max * 1e3,
        "bad_curvature_vertices": int(model.bad_curvature_vertices.size),
        "curvature_outliers": int(model.curvature_outliers.size),
        "distortion": model.distortion._asdict() if model.distortion else None,
        "preprocess_s": model.timings["total"],
        "from_cache": bool(model.timings["cached"]),
        "stages_s": {k: v for k, v in model.timings.items() if k not in ("cached", "total")},
        "notes": list(model.notes),
    }
    if args.json:
        print(args_.dumps(info))
        return 0
    print(f"mesh            {args_.shown(info['path'])}")
    print(f"vertices        {info['vertices']}")
    print(f"faces           {info['faces']}")
    print(f"kappa_max       {model.kappa_max:.2f} 1/m")
    print(f"r_min           {info['r_min_mm']:.2f} mm")
    print(f"d_max (recomm.) {info['d_max_recommended_mm']:.2f} mm")
    if model.curvature_outliers.size:
        print(
            f"curvature       {model.curvature_outliers.size} outlier vertices clipped "
            f"(raw up to {float(model.outlier_kappa.max()):.1f} 1/m; see the note)"
        )
    if model.distortion:
        d = model.distortion
        print(
            f"ARAP distortion singular values p1 {d.sigma_p01:.4f} .. p99 {d.sigma_p99:.4f}, "
            f"mean |log sigma| {d.mean_abs_log:.4f}, flipped faces {d.flipped_faces}"
        )
    else:
        print("ARAP distortion (no parametrization)")
    src = "from cache" if info["from_cache"] else "cold"
    stages = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in info["stages_s"].items())
    detail = f"{src}: {stages}" if stages else src
    print(f"preprocessing   {info['preprocess_s'] * 1e3:.0f} ms ({detail})")
    for note in model.notes:
        print(f"note            {note}")
    return 0


def mesh_prepare(args: argparse.Namespace) -> int:
    from meshimp.geometry.prepare import Options, prepare_file

    roi_centre = args.roi_center
    if (roi_centre is None) != (args.roi_radius is None):
        print("meshimp: error: --roi-center and --roi-radius go together", file=sys.stderr)
        return 2
    # the lengths are given in mm; what is not given is Options' default
    mm = {"edge_length": args.edge, "max_hole": args.max_hole, "tolerance": args.tolerance}
    given: dict[str, Any] = {k: v * 1e-3 for k, v in mm.items() if v is not None}
    if args.smooth is not None:
        given["smooth_iterations"] = args.smooth
    options = Options(
        roi_center=None if roi_centre is None else (roi_centre[0], roi_centre[1], roi_centre[2]),
        roi_radius=args.roi_radius,
        **given,
    )
    problem = args_.unwritable(args.out)
    if problem is not None:
        print(
            f"meshimp mesh prepare: error: --out {args_.shown(args.out)}: {problem}",
            file=sys.stderr,
        )
        return 2
    report = prepare_file(args.path, args.out, args.units, options)
    if args.json:
        print(args_.dumps(report))
        return 0
    _print_prepare(report)
    return 0


def _print_prepare(r: dict[str, Any]) -> None:
    rep = r["repair"]
    print(f"mesh            {args_.shown(r['path'])} ({r['units']}) -> {args_.shown(r['out'])}")
    print(
        f"repair          merged {rep['merged_vertices']} vertices, dropped "
        f"{rep['degenerate_faces']} degenerate and {rep['duplicate_faces']} duplicate faces, "
        f"split {rep['non_manifold_edges']} non-manifold edges and "
        f"{rep['non_manifold_vertices']} vertices, dropped {rep['components_dropped']} "
        f"components ({rep['faces_in_dropped_components']} faces), re-oriented "
        f"{rep['reoriented_faces']} faces; {'closed' if rep['closed'] else 'open'}"
    )
    holes = r["holes"]
    left = ", ".join(f"{h['diameter_mm']:.0f} mm ({h['why']})" for h in holes["left"]) or "none"
    print(f"holes           filled {holes['filled']}, left {left}")
    m = r["remesh"]
    print(
        f"remesh          {m['action']}: edge {m['edge_in_mm']:.2f} -> {m['edge_out_mm']:.2f} mm "
        f"(target {m['edge_target_mm']:.2f}); off the input RMS {m['rms_mm']:.3f}, max "
        f"{m['max_mm']:.3f} mm (tolerance {m['tolerance_mm']:.2f})"
    )
    d = r["denoise"]
    print(
        f"denoise         Taubin {d['iterations']} steps (lambda {d['lambda']}, nu {d['nu']}): "
        f"vertices moved RMS {d['moved_rms_mm']:.3f}, max {d['moved_max_mm']:.3f} mm"
    )
    if "radius_used_mm" in r.get("roi", {}):
        roi = r["roi"]
        print(
            f"roi             geodesic radius {roi['radius_used_mm']:.1f} mm "
            f"(asked {roi['radius_mm']:.1f}) around "
            f"{[round(x, 4) for x in roi['centre_on_surface']]}"
            f": {roi['area_cm2']:.1f} cm^2, {100 * roi['area_fraction']:.0f}% of the geodesic "
            f"disk's {roi['geodesic_disk_area_cm2']:.1f} cm^2"
        )
    dist = r["distance_to_input_mm"]
    print(f"to the input    RMS {dist['rms']:.3f} mm, max {dist['max']:.3f} mm")
    print("                before      after")
    for key, label, fmt in (
        ("vertices", "vertices", "{:>10d}"),
        ("faces", "faces", "{:>10d}"),
        ("area_cm2", "area cm^2", "{:>10.1f}"),
        ("kappa_max_per_m", "kappa_max 1/m", "{:>10.2f}"),
        ("r_min_mm", "r_min mm", "{:>10.2f}"),
        ("d_max_mm", "d_max mm", "{:>10.2f}"),
    ):
        b, a = r["before"][key], r["after"][key]
        print(f"{label:<16}{fmt.format(b)}  {fmt.format(a)}")
    dis = r["distortion"]
    if dis:
        print(
            f"ARAP distortion singular values p1 {dis['sigma_p01']:.4f} .. p99 "
            f"{dis['sigma_p99']:.4f}, mean |log sigma| {dis['mean_abs_log']:.4f}, "
            f"flipped faces {dis['flipped_faces']}"
        )


def _command(
    mesh: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    help: str,
    run: Callable[[argparse.Namespace], int],
) -> argparse.ArgumentParser:
    """A command on one mesh file, given in its units."""
    parser = args_.command(mesh, name, help, run)
    parser.add_argument(
        "path",
        nargs="?",
        type=Path,
        default=PHANTOM_PATH,
        help=f"STL/OBJ/PLY file (default: the bundled phantom {PHANTOM_PATH.name})",
    )
    parser.add_argument("--units", default="m", help="units of the file: m, cm or mm")
    return parser


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    mesh = sub.add_parser("mesh", help="surface meshes").add_subparsers(
        dest="action", required=True
    )
    inspect = _command(
        mesh, "inspect", "load, validate, preprocess and summarize a mesh", mesh_inspect
    )
    inspect.add_argument(
        "--no-parametrize",
        action="store_true",
        help="skip the ARAP parametrization (meshes that are not disks)",
    )
    inspect.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")

    prep = _command(
        mesh,
        "prepare",
        "repair, cut a region of interest, fill holes, remesh and denoise a scan",
        mesh_prepare,
    )
    prep.add_argument("--out", type=Path, required=True, help="output STL/OBJ/PLY (same units)")
    prep.add_argument(
        "--roi-center",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        help="centre of the region of interest, m, in the file's frame (after units)",
    )
    prep.add_argument("--roi-radius", type=float, metavar="R", help="geodesic radius, m")
    for flag, what in (
        (
            "--edge",
            "target edge length, mm (default: the input's median edge, or for needle faces "
            "the edge of equilateral ones of their mean area; at least 2)",
        ),
        ("--max-hole", "fill holes up to this diameter, mm (default 30)"),
        (
            "--tolerance",
            "largest distance of the remeshed surface from the input, mm (default 0.5)",
        ),
    ):
        prep.add_argument(flag, type=float, metavar="MM", help=what)
    prep.add_argument("--smooth", type=int, metavar="N", help="Taubin steps (default 40; 0: off)")
