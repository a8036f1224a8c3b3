"""``meshimp bench ...``: the benchmarks (docs/benchmarks.md says how to read them)."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from typing import Any

from meshimp.cli import args as args_
from meshimp.geometry.phantom import DEFAULT_PATH as PHANTOM_PATH

_Option = tuple[str, Callable[[str], Any], Any, str]
# each timed cycle, frame or call keeps its time in an array: 1e30 of them was numpy's
# "Maximum allowed dimension exceeded", 1e9 a MemoryError
_CYCLES = args_.at_most(args_.positive_int, 10**7, "each one's time is kept in memory")
# the telemetry bench builds all its records first (WIDTH floats each, at 3 kHz: 10 min
# is a few hundred MB)
_RECORDS_S = args_.at_most(args_.positive_float, 600.0, "s: the records are built first")
# the hil bench's children keep every cycle's record (the reference arm's answers, the
# sim's truth): an hour at 3 kHz is --cycles' 1e7
_HIL_S = args_.at_most(args_.positive_float, 3600.0, "s: every cycle's record is kept")


def _show(args: argparse.Namespace, row: dict[str, Any], text: str) -> int:
    """A benchmark's one way out: with ``--json`` its row as one JSON object, else ``text``
    (the same numbers, rounded, for a reader)."""
    print(args_.dumps(row) if args.json else text)
    return 0


def _bench(
    name: str, text: Callable[[dict[str, Any], argparse.Namespace], str]
) -> Callable[[argparse.Namespace], int]:
    """The command of benchmark ``meshimp.bench.<name>`` (imported when it runs): its
    ``run`` given the command's options in the order ``add`` declares them, its row shown
    with ``text``."""

    def command(args: argparse.Namespace) -> int:
        bench = importlib.import_module(f"meshimp.bench.{name}")
        row = bench.run(*(getattr(args, dest) for dest in args.options))
        return _show(args, row, text(row, args))

    return command


def bench_geometry(args: argparse.Namespace) -> int:
    from meshimp.bench import geometry

    rows = []
    for row in geometry.run(PHANTOM_PATH, n_points=args.points, sizes=tuple(args.sizes)):
        rows.append(row)
        if args.json:
            continue
        if "seconds" in row:
            print(f"{row['case']}: {row['seconds']:.2f} s")
            continue
        print(
            f"{row['case']:<28} V={row['vertices']:>7} F={row['faces']:>7}  "
            f"preprocess cold {row['preprocess_cold_s']:7.2f} s, "
            f"cached {row['preprocess_cached_s'] * 1e3:6.1f} ms  "
            f"query median {row['query_median_us']:5.2f} us p99 {row['query_p99_us']:6.2f} us | "
            f"igl.AABB median {row['igl_median_us']:5.2f} us p99 {row['igl_p99_us']:6.2f} us | "
            f"ratio {row['ratio_median']:.2f}",
            flush=True,
        )
    if args.json:
        print(args_.dumps(rows))
    return 0


def bench_controller(args: argparse.Namespace) -> int:
    from meshimp import realtime
    from meshimp.bench import controller

    with realtime.locked_memory() as refused, realtime.pinned() as cpu:
        row = controller.run(cycles=args.cycles, tracking=args.tracking)
    row["memory_locked"], row["cpu"] = refused is None, cpu
    tracked = ", set-point moving, tracking feed-forward on" if args.tracking else ""
    return _show(
        args,
        row,
        f"controller update over {row['cycles']} cycles{tracked}: {_us(row)} | geometry (task "
        f"evaluation) {_us(row, 'geometry_')}, share {row['geometry_share']:.0%} | "
        f"fixed-work reference {_us(row, 'reference_')}{_unlocked(refused)}\n"
        f"  with the L2 cache evicted before each call ({row['evict_bytes'] >> 10} KiB "
        f"written): update median {row['cold_median_us']:.1f} us, geometry "
        f"{row['geometry_cold_median_us']:.1f} us, reference "
        f"{row['reference_cold_median_us']:.1f} us",
    )


def _us(row: dict[str, Any], prefix: str = "", fmt: str = ".1f") -> str:
    """The text of what ``meshimp.bench.median_p99(..., prefix)`` put in ``row``."""
    return f"median {row[prefix + 'median_us']:{fmt}} us, p99 {row[prefix + 'p99_us']:{fmt}} us"


def _unlocked(refused: str | None) -> str:
    return "" if refused is None else f" | memory not locked ({refused}): page faults included"


def bench_bridge(args: argparse.Namespace) -> int:
    from meshimp import realtime
    from meshimp.bench import bridge

    # as deploy/service.yaml has it (realtime.cpu_latency_us: 0), unless told otherwise
    latency = None if args.allow_idle else 0
    with realtime.locked_memory() as refused, realtime.cpu_latency(latency):
        row = bridge.run(cycles=args.cycles, busy_poll=args.busy_poll)
        row["cpu_latency_us"] = realtime.cpu_latency_in_force()
    row["memory_locked"] = refused is None
    how = "busy-polling" if args.busy_poll else "blocking"
    return _show(
        args,
        row,
        f"bridge state-in to torque-out over UDP loopback ({how}), {row['cycles']} cycles: "
        f"{_us(row)}, faults {row['faults']} | reference (bare UDP round trip + "
        f"{row['reference_work_us']:.0f} us fixed work, interleaved) "
        f"{_us(row, 'reference_')}{_unlocked(refused)}"
        f"{'' if row['cpu_latency_us'] == 0 else ' | idle CPUs may halt'}",
    )


def _socketcan_text(row: dict[str, Any], args: argparse.Namespace) -> str:
    return (
        f"64-byte CAN FD frame send + recv on {args.channel}, {row['frames']} frames each, "
        f"interleaved: raw AF_CAN {_us(row, 'raw_')} | python-can {_us(row, 'python_can_')}"
    )


def _telemetry_text(row: dict[str, Any], args: argparse.Namespace) -> str:
    lines = [f"telemetry writer, {row['seconds']:g} s of records at {row['rate_hz']:g} Hz:"]
    for name in ("json_lines", "rerun"):
        r = row[name]
        lines.append(
            f"  {name:10s} {r['cpu_share']:6.1%} of a core ({r['cpu_us_per_record']:.1f} us a "
            f"record), a read of {row['read_every']}: {_us(r, 'read_', '.0f')}"
        )
    return "\n".join(lines)


def _host_text(row: dict[str, Any], args: argparse.Namespace) -> str:
    return (
        f"core lost for > 5 us {row['gaps_per_s']:.0f} times a second over "
        f"{row['seconds']:g} s: gap median {row['gap_median_us']:.1f} us, p90 "
        f"{row['gap_p90_us']:.1f} us, max {row['gap_max_us']:.0f} us, "
        f"{row['lost_share']:.1%} of the time"
    )


def _hil_text(row: dict[str, Any], args: argparse.Namespace) -> str:
    from meshimp.bench import hil

    def side(prefix: str, faults: str = "") -> str:
        """The on-time shares and the drive-watchdog runs of one of the pair."""
        return (
            f"{row[prefix + 'on_time']:.2%} (first {hil.WARM_S:g} s "
            f"{row[prefix + 'startup_on_time']:.2%}){faults}, drive-watchdog runs "
            f"{row[prefix + 'watchdog_trips']}"
        )

    faults = f", faults {row['faults']}"
    return (
        f"realtime HIL over UDP at {row['rate_hz']:g} Hz, {row['seconds']:g} s: answered "
        f"within the period {side('', faults)} | reference (the same datagrams, no work) "
        f"{side('reference_')}"
    )


def _collision_text(row: dict[str, Any], args: argparse.Namespace) -> str:
    lines = [
        f"one link against the phantom ({row['faces']['full']} faces; clustered "
        f"{row['faces']['clustered']}), {row['calls']} calls each:"
    ]
    for r in row["rows"]:
        d = f" (distance {r['distance_m'] * 1e3:.1f} mm)" if "distance_m" in r else ""
        lines.append(f"  {r['library']:<10} {r['case']:<8} {r['mesh']:<9} {_us(r, fmt='8.1f')}{d}")
    if not row["fcl_installed"]:
        lines.append("  python-fcl is not installed (pip install python-fcl): coal only")
    ref = row["reference"]
    lines.append(f"  fixed-work reference ({ref['target_us']:g} us): {_us(ref)}")
    return "\n".join(lines)


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="target", required=True)
    geo = args_.command(
        bench,
        "geometry",
        "preprocessing and query time vs igl.AABB",
        bench_geometry,
        json_help="print one JSON list of rows",
    )
    geo.add_argument(
        "--points",
        type=args_.at_most(args_.positive_int, 10**7, "the points are held in memory"),
        default=5000,
        help="query points per mesh",
    )
    geo.add_argument(
        "--sizes",
        # (fewer than 100 faces: the generated torso is no mesh, or none to query)
        type=args_.at_most(args_.positive_int, 10**7, "faces of a generated torso", low=100),
        nargs="*",
        default=[26_000, 260_000, 1_000_000],
        help="face counts of generated meshes",
    )
    br = args_.command(
        bench, "bridge", "service loop latency over UDP between two processes", bench_bridge
    )
    br.add_argument("--cycles", type=_CYCLES, default=5000, help="timed cycles")
    br.add_argument("--busy-poll", action="store_true", help="both sides spin while waiting")
    br.add_argument(
        "--allow-idle",
        action="store_true",
        help="let idle CPUs halt (by default the run holds realtime.cpu_latency_us: 0)",
    )
    # for each: its name, help and command, then its options (flag, type, default, help)
    table: tuple[tuple[str, str, Callable[[argparse.Namespace], int], tuple[_Option, ...]], ...]
    table = (
        (
            "controller",
            "one full controller update on the phantom",
            bench_controller,
            (
                ("--cycles", _CYCLES, 6000, "closed-loop cycles to time"),
                ("--tracking", bool, False, "a moving set-point with the tracking feed-forward"),
            ),
        ),
        (
            "socketcan",
            "raw AF_CAN vs python-can per frame (vcan)",
            _bench("socketcan", _socketcan_text),
            (
                ("--channel", str, "vcan0", "CAN FD interface"),
                ("--frames", _CYCLES, 5000, "frames per transport"),
            ),
        ),
        (
            "telemetry",
            "the telemetry writer's cost, per sink",
            _bench("telemetry", _telemetry_text),
            (("--seconds", _RECORDS_S, 3.0, "records of this much arm time"),),
        ),
        (
            "host",
            "how often this machine takes the core away",
            _bench("host", _host_text),
            (("--seconds", args_.duration, 3.0, "how long to watch"),),
        ),
        (
            "hil",
            "realtime emulator + service over UDP vs a bare datagram reference",
            _bench("hil", _hil_text),
            (
                ("--rate", args_.positive_float, 3000.0, "state rate (Hz)"),
                ("--seconds", _HIL_S, 5.0, "timed seconds of each pair"),
                (
                    "--wait-factor",
                    args_.positive_float,
                    1.0,
                    "the service's watchdog.wait_factor (periods; deploy/service.yaml's 1.0)",
                ),
            ),
        ),
        (
            "collision",
            "collision monitor queries: coal vs python-fcl",
            _bench("collision", _collision_text),
            (("--calls", _CYCLES, 2000, "calls per case"),),
        ),
    )
    for name, what, command, options in table:
        parser = args_.command(bench, name, what, command)
        dests = [
            (
                parser.add_argument(flag, action="store_true", help=help)
                if kind is bool  # (a switch)
                else parser.add_argument(flag, type=kind, default=default, help=help)
            ).dest
            for flag, kind, default, help in options
        ]
        parser.set_defaults(options=dests)
