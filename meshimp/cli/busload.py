"""``meshimp busload``: the worst-case CAN FD bus load of the protocol."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from pydantic import BaseModel

from meshimp.cli import args as args_


def command(args: argparse.Namespace) -> int:
    from meshimp.bridge import busload
    from meshimp.bridge.transport import BusConfig
    from meshimp.schema import ControlConfig, load

    if args.config is None:
        control, bus = ControlConfig(), BusConfig()
    else:
        cfg = load(args.config)
        control, bus = cfg.control, cfg.bus
    # each value: the flag, else the config's (or the default's)
    if args.rate is None:
        args.rate = control.rate_hz
    if args.bitrate_nominal is None:
        args.bitrate_nominal = bus.bitrate_nominal
    if args.bitrate_data is None:
        args.bitrate_data = bus.bitrate_data
    row = busload.report(args.rate, args.bitrate_nominal, args.bitrate_data)
    over = float(row["load"]) > busload.MAX_LOAD  # type: ignore[arg-type]
    if args.json:
        print(args_.dumps(row))
    else:
        rates = f"{args.bitrate_nominal / 1e6:g} / {args.bitrate_data / 1e6:g} Mbit/s"
        print(f"CAN FD {rates} at {args.rate:g} Hz")
        for f in row["frames"]:  # type: ignore[attr-defined]
            print(
                f"  {f['name']:<14} {f['data_bytes']:>2} bytes  {f['frame_time_us']:6.1f} us  "
                f"x {f['per_cycle']:.4g} per cycle"
            )
        print(
            f"worst-case load {float(row['load']):.1%} (limit {busload.MAX_LOAD:.0%})"  # type: ignore[arg-type]
            + ("  OVER THE LIMIT" if over else "")
        )
    return 1 if over else 0


def _in_schema(model: type[BaseModel], field: str, why: str) -> Callable[[str], float]:
    """A flag's number within the bounds the schema gives ``field`` of ``model`` (the
    value a config could say): beyond them the load is of no bus the service runs, or
    overflows (1e-320 Hz: the low-rate frames' share of a cycle is infinite)."""
    bounds = model.model_fields[field].metadata  # (pydantic's Field(ge=..., le=...))
    low = next(b.ge for b in bounds if hasattr(b, "ge"))
    high = next(b.le for b in bounds if hasattr(b, "le"))
    return args_.at_most(args_.positive_float, high, why, low=low)


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from meshimp.bridge.transport import BusConfig
    from meshimp.schema import ControlConfig

    rate = _in_schema(ControlConfig, "rate_hz", "Hz: control.rate_hz's range")
    nominal = _in_schema(BusConfig, "bitrate_nominal", "bit/s: ISO 11898-1's arbitration")
    data = _in_schema(BusConfig, "bitrate_data", "bit/s: a CAN FD transceiver's data phase")
    bus = sub.add_parser("busload", help="worst-case CAN FD bus load of the protocol")
    bus.add_argument("--config", type=Path, default=None, help="rate and bit rates from here")
    bus.add_argument("--rate", type=rate, default=None, help="control rate (Hz; 3000)")
    bus.add_argument("--bitrate-nominal", type=nominal, default=None, help="arbitration bit/s")
    bus.add_argument("--bitrate-data", type=data, default=None, help="data-phase bit/s")
    bus.add_argument("--json", action="store_true", help="print one JSON object")
    bus.set_defaults(run=command)
