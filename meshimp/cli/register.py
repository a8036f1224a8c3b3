"""``meshimp register``: fit the surface's pose in the robot base frame to touched points
(``meshimp.geometry.register``), optionally into a service config."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from meshimp.cli import args as args_
from meshimp.geometry.phantom import DEFAULT_PATH as PHANTOM_PATH
from meshimp.geometry.register import MAX_RESIDUAL_MM

INIT_LIMIT = 360.0  # the largest --init value: an angle of a turn, in degrees


def command(args: argparse.Namespace) -> int:
    from meshimp.geometry.io import read_mesh, to_metres
    from meshimp.geometry.register import check, pose_matrix, read_points, register
    from meshimp.geometry.validate import as_arrays

    # (nan or inf said "points and initial pose must be finite", naming neither; an angle
    # of 1e300 degrees is whatever rotation sin and cos make of it. Metres within a
    # turn's degrees are far past any reach, which the fit's check of the guess names)
    odd = [f"{v:g}" for v in args.init if not abs(v) <= INIT_LIMIT]
    if odd:
        print(
            f"meshimp register: error: --init {' '.join(odd)}: the initial guess is six finite "
            f"numbers, the position in m and the angles in degrees, each at most {INIT_LIMIT:g} "
            "in size",
            file=sys.stderr,
        )
        return 2
    problem = None if args.write_config is None else args_.unwritable(args.write_config)
    if problem is not None:
        print(
            f"meshimp register: error: --write-config {args_.shown(args.write_config)}: {problem}",
            file=sys.stderr,
        )
        return 2
    # (a raw scan's limits, mesh prepare's: a pose registered on the raw scan holds for
    # the surface prepared from it)
    V, F = as_arrays(*read_mesh(args.mesh), args_.shown(args.mesh))
    V = to_metres(V, args.units, args_.shown(args.mesh))
    points, lines = read_points(args.points)
    if args.write_config is not None:
        # refuse a config we could not edit, or whose surface is not the one fitted, before
        # fitting
        surface_block(args.write_config, args.units)
    x, y, z, roll, pitch, yaw = args.init
    T0 = pose_matrix([x, y, z], np.radians([roll, pitch, yaw]))
    result = register(V, F, points, T0)
    check(result, lines, args.max_residual, args.allow_unconstrained)  # before writing
    out: dict[str, Any] = {"mesh": str(args.mesh), "points": str(args.points), **result.as_dict()}
    if args.write_config is not None:
        write_pose(args.write_config, out["position"], out["rpy"])
        out["config"] = str(args.write_config)
    if args.json:
        print(args_.dumps(out))
        return 0
    T = result.T_base_surface
    print(
        f"mesh            {args_.shown(args.mesh)} "
        f"({len(points)} touches from {args_.shown(args.points)})"
    )
    print(
        "T_base_surface  " + "\n                ".join(" ".join(f"{v:+.6f}" for v in r) for r in T)
    )
    print(f"position        {[round(v, 6) for v in out['position']]} m")
    rpy = out["rpy"]
    print(
        f"rpy             {[round(v, 6) for v in rpy]} rad "
        f"({[round(float(np.degrees(v)), 3) for v in rpy]} deg)"
    )
    std = "unbounded" if np.isinf(result.std_mm) else f"up to {result.std_mm:.2f} mm"
    print(f"rms             {result.rms_mm:.3f} mm (inliers), pose std {std}")
    res = ", ".join(f"{r:+.2f}" for r in result.residuals_mm)
    print(f"residuals mm    {res}")
    if result.outliers.size:
        which = ", ".join(f"{i} (line {lines[i]})" for i in result.outliers.tolist())
        print(f"outliers        touches {which} (0-based, after the header)")
    if result.unconstrained:
        for f in result.unconstrained:
            print(f"unconstrained   {f.describe()} ({f.how_free()})")
    else:
        print("unconstrained   none: the touches pin the pose down")
    if args.write_config is not None:
        print(
            "config          surface.position and surface.rpy written to "
            + args_.shown(args.write_config)
        )
    return 0


_KEY = re.compile(r"^(?P<indent>\s+)(?P<key>position|rpy)\s*:(?P<value>[^#]*)(?P<comment>#.*)?$")


def surface_block(path: Path, units: str | None = None) -> tuple[list[str], int, int]:
    """The config's lines and the range of its block-style ``surface:`` section; with
    ``units``, those the pose was fitted in, which the section's ``units`` (default m)
    must be: the pose of a mesh read in mm written for a config that reads it in cm
    puts a surface ten times the size there (both sizes plausible, neither refused).

    Raises:
        RegistrationError: the file is missing, not YAML, has no such section, or
            reads its mesh in other units.
    """
    from meshimp.geometry.register import RegistrationError

    try:
        with path.open(newline="") as fh:  # (a CRLF config's line ends kept)
            text = fh.read()
    except OSError as exc:
        raise RegistrationError(
            f"{args_.shown(path)}: cannot read the config: {exc.strerror}"
        ) from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        why = " ".join(str(exc).split())  # (PyYAML's spans lines: mark, line quoted)
        raise RegistrationError(f"{args_.shown(path)}: not YAML: {why}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("surface"), dict):
        raise RegistrationError(f"{args_.shown(path)}: no 'surface' section to write the pose into")
    declared = data["surface"].get("units", "m")
    if units is not None and declared != units:
        raise RegistrationError(
            f"{args_.shown(path)}: surface.units is {args_.shown(str(declared))[:20]!r}, the "
            f"mesh was fitted in --units {units}: the pose would be written for the surface at "
            "another scale; register with the config's units or correct them"
        )
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if re.match(r"^surface\s*:\s*(#.*)?$", ln)), None)
    if start is None:
        raise RegistrationError(
            f"{args_.shown(path)}: 'surface:' must be a block mapping to be edited"
        )
    end = start + 1
    while end < len(lines) and (not lines[end].strip() or lines[end][0] in " \t#"):
        end += 1
    return lines, start, end


def write_pose(path: Path, position: list[float], rpy: list[float]) -> None:
    """Set surface.position (m) and surface.rpy (rad, xyz Euler) in a service config,
    keeping every other line (comments included) as it is, and the file's mode, owner
    and group (``geometry.io.replacing``).

    Raises:
        RegistrationError: the file is missing, not YAML, or has no block-style
            ``surface:`` section; or it cannot be replaced: a symlink (made since the
            command's check), in a directory another user can change, or its owner
            and group not this user's to give.
    """
    from meshimp.geometry.register import RegistrationError

    lines, start, end = surface_block(path)
    values = {
        "position": "[" + ", ".join(f"{v:.6f}" for v in position) + "]",
        "rpy": "[" + ", ".join(f"{v:.6f}" for v in rpy) + "]",
    }
    indent = "  "
    seen: set[str] = set()
    for i in range(start + 1, end):
        body = lines[i].rstrip("\r\n")
        m = _KEY.match(body)
        if m is None:
            continue
        indent = m["indent"]
        key = m["key"]
        comment = f"   {m['comment']}" if m["comment"] else ""
        lines[i] = f"{indent}{key}: {values[key]}{comment}{lines[i][len(body) :]}"
        seen.add(key)
    eol = lines[start][len(lines[start].rstrip("\r\n")) :] or "\n"
    for key in ("position", "rpy"):
        if key not in seen:
            lines.insert(start + 1, f"{indent}{key}: {values[key]}{eol}")
    new = "".join(lines)
    check = yaml.safe_load(new)["surface"]
    if not (
        np.allclose(check["position"], position, atol=1e-6)
        and np.allclose(check["rpy"], rpy, atol=1e-6)
    ):  # pragma: no cover - the edit is checked, not trusted
        raise RegistrationError(
            f"{args_.shown(path)}: could not edit surface.position/rpy in place"
        )
    from meshimp.geometry.io import replacing

    try:  # (whole or not at all: a config cut short by a crash could still parse)
        with replacing(path, keep=True) as fh:
            fh.write(new)
    except OSError as exc:
        raise RegistrationError(
            f"{args_.shown(path)}: cannot write the config: {exc.strerror or exc}"
        ) from exc


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "register", help="fit the surface's pose in the robot base frame to touched points"
    )
    p.add_argument(
        "--mesh",
        type=Path,
        default=PHANTOM_PATH,
        help=f"STL/OBJ/PLY surface (default: the bundled phantom {PHANTOM_PATH.name})",
    )
    p.add_argument("--units", default="m", help="units of the mesh file: m, cm or mm")
    p.add_argument(
        "--points", type=Path, required=True, help="CSV of touched tip positions (x,y,z; m; base)"
    )
    p.add_argument(
        "--init",
        nargs=6,
        type=float,
        required=True,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="initial guess of the surface pose: position in m, xyz Euler angles in degrees "
        "(each finite, at most 360 in size)",
    )
    p.add_argument(
        "--max-residual",
        type=args_.positive_float,
        default=MAX_RESIDUAL_MM,
        metavar="MM",
        help="refuse the fit when the touches' RMS residual to the surface exceeds this "
        f"(default {MAX_RESIDUAL_MM:g} mm: see the README)",
    )
    p.add_argument(
        "--allow-unconstrained",
        action="store_true",
        help="accept a pose the touches do not pin down along some direction",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--write-config",
        type=Path,
        metavar="F",
        help="write surface.position and surface.rpy into this service config (other lines kept)",
    )
    p.set_defaults(run=command)
