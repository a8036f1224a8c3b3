"""What ``--json`` prints is JSON (RFC 8259): an infinite or undefined number is
``null``, never Python's ``Infinity`` / ``NaN``, which strict parsers (jq, JavaScript,
Go, Rust's serde_json) refuse."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from meshimp.cli import main
from tests.surfaces import grid_mesh


def _strict(text: str) -> object:
    def refuse(constant: str) -> None:
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture()
def flat(tmp_path: Path) -> Path:
    """A flat 0.1 m square at 5 mm: no curvature, r_min infinite."""
    u = np.linspace(-0.05, 0.05, 21)
    V, F = grid_mesh(lambda x, y: np.stack([x, y, 0.0 * x], axis=-1), u, u)
    p = tmp_path / "flat.obj"
    with open(p, "w") as fh:
        np.savetxt(fh, V, fmt="v %.17g %.17g %.17g")
        np.savetxt(fh, F + 1, fmt="f %d %d %d")
    return p


def test_mesh_inspect_json_of_a_flat_mesh(flat: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["mesh", "inspect", str(flat), "--json", "--no-cache"]) == 0
    info = _strict(capsys.readouterr().out)
    assert isinstance(info, dict) and info["kappa_max_per_m"] == 0.0
    assert info["r_min_mm"] is None and 0 < info["d_max_recommended_mm"] <= 500


def test_mesh_prepare_json_of_a_flat_mesh(
    flat: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out.obj"
    assert main(["mesh", "prepare", str(flat), "--out", str(out), "--json"]) == 0
    report = _strict(capsys.readouterr().out)
    assert isinstance(report, dict) and report["after"]["r_min_mm"] is None
