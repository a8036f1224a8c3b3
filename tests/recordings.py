"""Reading a Rerun recording back with Rerun's own query API (tests of bridge.viewer)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def columns(rrd: Path, entity: str) -> dict[str, list[Any]]:
    """Every logged (non-static) row of ``entity`` by ``time``: {column: values}, the
    columns named by their last part ("time", "scalars", "translation", ...)."""
    import rerun as rr

    server = rr.server.Server(datasets={"telemetry": [str(rrd)]})
    dataset = rr.catalog.CatalogClient(server.url()).get_dataset("telemetry")
    table = dataset.filter_contents(entity).reader(index="time").to_arrow_table()
    return {name.split(":")[-1]: table.column(name).to_pylist() for name in table.column_names}
