"""The ``meshimp`` command line. User mistakes end in one clear line, never a traceback."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

from bridge.config import ConfigError
from bridge.transport import TransportError
from geometry import MeshError
from geometry.phantom import DEFAULT_PATH as PHANTOM_PATH


def _mesh_inspect(args: argparse.Namespace) -> int:
    from geometry import SurfaceModel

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
        "distortion": model.distortion._asdict() if model.distortion else None,
        "preprocess_s": model.timings["total"],
        "from_cache": bool(model.timings["cached"]),
        "stages_s": {k: v for k, v in model.timings.items() if k not in ("cached", "total")},
        "notes": list(model.notes),
    }
    if args.json:
        print(json.dumps(info))
        return 0
    print(f"mesh            {info['path']}")
    print(f"vertices        {info['vertices']}")
    print(f"faces           {info['faces']}")
    print(f"kappa_max       {model.kappa_max:.2f} 1/m")
    print(f"r_min           {info['r_min_mm']:.2f} mm")
    print(f"d_max (recomm.) {info['d_max_recommended_mm']:.2f} mm")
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


def _bench_geometry(args: argparse.Namespace) -> int:
    from geometry import benchmark

    rows = []
    for row in benchmark.run(PHANTOM_PATH, n_points=args.points, sizes=tuple(args.sizes)):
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
        print(json.dumps(rows))
    return 0


def _bench_controller(args: argparse.Namespace) -> int:
    from bridge import realtime
    from control import benchmark

    with realtime.locked_memory() as refused, realtime.pinned() as cpu:
        row = benchmark.run(cycles=args.cycles)
    row["memory_locked"], row["cpu"] = refused is None, cpu
    if args.json:
        print(json.dumps(row))
        return 0
    print(
        f"controller update over {row['cycles']} cycles: median {row['median_us']:.1f} us, "
        f"p99 {row['p99_us']:.1f} us | geometry (task evaluation) median "
        f"{row['geometry_median_us']:.1f} us, p99 {row['geometry_p99_us']:.1f} us, "
        f"share {row['geometry_share']:.0%} | fixed-work reference median "
        f"{row['reference_median_us']:.1f} us, p99 {row['reference_p99_us']:.1f} us"
        f"{_unlocked(refused)}\n"
        f"  with the L2 cache evicted before each call ({row['evict_bytes'] >> 10} KiB "
        f"written): update median {row['cold_median_us']:.1f} us, geometry "
        f"{row['geometry_cold_median_us']:.1f} us, reference "
        f"{row['reference_cold_median_us']:.1f} us"
    )
    return 0


def _unlocked(refused: str | None) -> str:
    return "" if refused is None else f" | memory not locked ({refused}): page faults included"


def _bench_bridge(args: argparse.Namespace) -> int:
    from bridge import bench, realtime

    # as deploy/service.yaml has it (realtime.cpu_latency_us: 0), unless told otherwise
    latency = None if args.allow_idle else 0
    with realtime.locked_memory() as refused, realtime.cpu_latency(latency):
        row = bench.run(cycles=args.cycles, busy_poll=args.busy_poll)
        row["cpu_latency_us"] = realtime.cpu_latency_in_force()
    row["memory_locked"] = refused is None
    if args.json:
        print(json.dumps(row))
    else:
        how = "busy-polling" if args.busy_poll else "blocking"
        print(
            f"bridge state-in to torque-out over UDP loopback ({how}), {row['cycles']} cycles: "
            f"median {row['median_us']:.1f} us, p99 {row['p99_us']:.1f} us, "
            f"faults {row['faults']} | reference (bare UDP round trip + "
            f"{row['reference_work_us']:.0f} us fixed work, interleaved) median "
            f"{row['reference_median_us']:.1f} us, p99 {row['reference_p99_us']:.1f} us"
            f"{_unlocked(refused)}"
            f"{'' if row['cpu_latency_us'] == 0 else ' | idle CPUs may halt'}"
        )
    return 0


def _bench_host(args: argparse.Namespace) -> int:
    from bridge import bench

    row = bench.host_gaps(args.seconds)
    if args.json:
        print(json.dumps(row))
    else:
        print(
            f"core lost for > 5 us {row['gaps_per_s']:.0f} times a second over "
            f"{row['seconds']:g} s: gap median {row['gap_median_us']:.1f} us, p90 "
            f"{row['gap_p90_us']:.1f} us, max {row['gap_max_us']:.0f} us, "
            f"{row['lost_share']:.1%} of the time"
        )
    return 0


def _bench_telemetry(args: argparse.Namespace) -> int:
    from bridge import bench

    row = bench.telemetry(args.seconds)
    if args.json:
        print(json.dumps(row))
        return 0
    print(f"telemetry writer, {row['seconds']:g} s of records at {row['rate_hz']:g} Hz:")
    for name in ("json_lines", "rerun"):
        r = row[name]
        print(
            f"  {name:10s} {r['cpu_share']:6.1%} of a core ({r['cpu_us_per_record']:.1f} us a "
            f"record), a read of {row['read_every']}: median {r['read_median_us']:.0f} us, "
            f"p99 {r['read_p99_us']:.0f} us"
        )
    return 0


def _bench_socketcan(args: argparse.Namespace) -> int:
    from bridge import bench

    row = bench.run_socketcan(args.channel, args.frames)
    if args.json:
        print(json.dumps(row))
    else:
        print(
            f"64-byte CAN FD frame send + recv on {args.channel}, {row['frames']} frames each, "
            f"interleaved: raw AF_CAN median {row['raw_median_us']:.1f} us, p99 "
            f"{row['raw_p99_us']:.1f} us | python-can median {row['python_can_median_us']:.1f} "
            f"us, p99 {row['python_can_p99_us']:.1f} us"
        )
    return 0


def _ctl(args: argparse.Namespace) -> int:
    from bridge import ctl

    msg: dict[str, Any] = {"cmd": args.cmd}
    usage = None
    if args.cmd == "mode":
        if len(args.args) != 1:
            usage = "mode needs one name"
        else:
            msg["name"] = args.args[0]
    elif args.cmd == "teleop":
        try:
            msg["v"] = [float(x) for x in args.args]
        except ValueError:
            msg["v"] = []
        if len(msg["v"]) != 2:
            usage = "teleop needs two velocities (m/s in s1, s2)"
    elif args.args:
        usage = f"{args.cmd} takes no arguments"
    if usage is not None:
        print(f"meshimp ctl: error: {usage}", file=sys.stderr)
        return 2
    try:
        answer = ctl.send(args.socket, msg)
    except OSError as exc:
        print(f"meshimp ctl: error: no service at {args.socket}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(answer))
    return 0 if answer.get("ok") else 1


def _run(args: argparse.Namespace) -> int:
    from bridge.config import load
    from bridge.run import run_service
    from bridge.viewer import is_live

    for dest in args.telemetry:
        if "://" in dest and not is_live(dest):
            print(
                f"meshimp run: error: --telemetry {dest}: not a Rerun viewer's address "
                "(rerun+http://HOST:PORT/proxy) nor a file",
                file=sys.stderr,
            )
            return 2
        if not is_live(dest):  # the writer fills it; a bad path stops us here
            try:
                open(dest, "w").close()
            except OSError as exc:
                print(f"meshimp run: error: --telemetry {dest}: {exc.strerror}", file=sys.stderr)
                return 2
    status = run_service(load(args.config), args.enable, args.duration, args.telemetry)
    print(json.dumps(status))
    return 0 if status["faults"] == 0 else 1


_FAULT_FLAGS = (
    "drop_rate",
    "gap_every",
    "gap_cycles",
    "delay_rate",
    "delay_s",
    "duplicate_rate",
    "corrupt_rate",
    "seed",
)


def _sim(args: argparse.Namespace) -> int:
    import dataclasses

    from bridge.config import load
    from hw_sim.run import run_emulator

    cfg = load(args.config)
    given = {k: getattr(args, k) for k in _FAULT_FLAGS if getattr(args, k) is not None}
    if given:  # the command line overrides the config's emulator.faults
        try:
            faults = dataclasses.replace(cfg.emulator.faults, **given)
        except ValueError as exc:
            raise ConfigError(f"meshimp sim: {exc}") from exc
        cfg = dataclasses.replace(cfg, emulator=dataclasses.replace(cfg.emulator, faults=faults))
    print(json.dumps(run_emulator(cfg, args.duration, args.truth)))
    return 0


def _fraction(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not in [0, 1]")
    return v


def _positive_int(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not > 0")
    return v


def _positive_float(text: str) -> float:
    v = float(text)
    if not v > 0.0:  # NaN too
        raise argparse.ArgumentTypeError(f"{text} is not > 0")
    return v


def _count(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text} is negative")
    return v


def _seconds(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} s is not in [0, 1]")
    return v


def _demo_seconds(text: str) -> float:
    from hw_sim.demo import SETTLE_S

    v = _positive_float(text)
    if v <= SETTLE_S:
        raise argparse.ArgumentTypeError(
            f"{text} s: the first {SETTLE_S:g} s are the landing, which is not scored"
        )
    return v


def _demo(args: argparse.Namespace) -> int:
    from hw_sim import demo

    print(
        f"meshimp demo: emulator + service over UDP loopback, Lissajous scan, {args.duration:g} s"
    )

    tty = sys.stdout.isatty()
    shown = -math.inf  # wall time of the last line written to a log

    def progress(done: float, wall: float) -> None:
        nonlocal shown
        if done > 0:
            what = f"scanning: {done:5.1f} / {args.duration:g} s of arm time"
        else:  # no state answered yet: the service is still warming up
            what = "starting (a first run compiles the kernels, about 45 s)"
        if tty:
            print(f"\r  {what} ({wall:4.0f} s wall)".ljust(72), end="", flush=True)
        elif wall - shown >= 10.0:  # a log: a line every 10 s, not a carriage return a second
            shown = wall
            print(f"  {what} ({wall:.0f} s wall)", flush=True)

    try:
        s = demo.run(args.out, args.duration, progress)
    except demo.DemoError as exc:
        end_line = "\n" if tty else ""  # (a progress line is open on a terminal)
        print(f"{end_line}meshimp demo: {exc}; logs in {args.out}", file=sys.stderr)
        return 1
    if tty:
        print()
    print(f"  s tracking RMSE  {s['rmse_s1_mm']:.2f} / {s['rmse_s2_mm']:.2f} mm (s1 / s2)")
    print(f"  distance RMSE    {s['rmse_d_mm']:.2f} mm (d against d_d; d < 0 is in the tissue)")
    print(
        f"  contact force    {s['force_mean_N']:.2f} +- {s['force_std_N']:.2f} N, "
        f"{s['contact_loss_events']} contact losses"
    )
    print(f"  cycles {s['cycles']}, deadline misses {s['deadline_misses']}, faults {s['faults']}")
    print(f"  wrote {args.out / 'summary.json'} and {', '.join(s['plots'])}")
    print(f"  the scan in Rerun: rerun {args.out / 'telemetry.rrd'}")
    return 0 if s["faults"] == 0 else 1


def _busload(args: argparse.Namespace) -> int:
    from bridge import busload
    from bridge.config import BusConfig, ControlConfig, load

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
    if min(args.rate, args.bitrate_nominal, args.bitrate_data) <= 0:
        print(
            "meshimp: error: --rate, --bitrate-nominal and --bitrate-data must be > 0",
            file=sys.stderr,
        )
        return 2
    row = busload.report(args.rate, args.bitrate_nominal, args.bitrate_data)
    over = float(row["load"]) > busload.MAX_LOAD  # type: ignore[arg-type]
    if args.json:
        print(json.dumps(row))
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshimp", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)

    mesh = sub.add_parser("mesh", help="surface meshes").add_subparsers(
        dest="action", required=True
    )
    inspect = mesh.add_parser("inspect", help="load, validate, preprocess and summarize a mesh")
    inspect.add_argument(
        "path",
        nargs="?",
        type=Path,
        default=PHANTOM_PATH,
        help=f"STL/OBJ/PLY file (default: the bundled phantom {PHANTOM_PATH.name})",
    )
    inspect.add_argument("--units", default="m", help="units of the file: m, cm or mm")
    inspect.add_argument(
        "--no-parametrize",
        action="store_true",
        help="skip the ARAP parametrization (meshes that are not disks)",
    )
    inspect.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    inspect.add_argument("--json", action="store_true", help="print one JSON object")
    inspect.set_defaults(run=_mesh_inspect)

    run = sub.add_parser("run", help="the service: controller and bridge loop")
    run.add_argument("--config", type=Path, required=True, help="service YAML (config/)")
    run.add_argument("--enable", action="store_true", help="enable the controller at start")
    run.add_argument(
        "--duration", type=_positive_float, default=None, help="stop after S s of arm time"
    )
    run.add_argument(
        "--telemetry",
        action="append",
        default=[],
        metavar="DEST",
        help="F.jsonl: JSON lines; F.rrd: a Rerun recording; "
        "rerun+http://HOST:PORT/proxy: a live Rerun viewer (repeat for several)",
    )
    run.set_defaults(run=_run)
    ctl = sub.add_parser("ctl", help="talk to a running service (its control_socket)")
    ctl.add_argument("--socket", type=Path, required=True, help="the service's control_socket")
    ctl.add_argument("cmd", choices=("status", "enable", "disable", "reset", "mode", "teleop"))
    ctl.add_argument("args", nargs="*", help="mode: NAME; teleop: V1 V2 (m/s in s)")
    ctl.set_defaults(run=_ctl)
    sim = sub.add_parser("sim", help="the MuJoCo arm emulator on the same protocol")
    sim.add_argument("--config", type=Path, required=True, help="service YAML (config/)")
    sim.add_argument(
        "--duration", type=_positive_float, default=None, help="stop after S s of sim time"
    )
    sim.add_argument("--truth", type=Path, default=None, help="write ground truth JSON here")
    inj = sim.add_argument_group("fault injection on the state frames (overrides emulator.faults)")
    inj.add_argument("--drop-rate", type=_fraction, help="fraction not sent")
    inj.add_argument("--gap-every", type=_count, help="every N cycles a burst gap...")
    inj.add_argument("--gap-cycles", type=_count, help="...of this many cycles")
    inj.add_argument("--delay-rate", type=_fraction, help="fraction sent late...")
    inj.add_argument("--delay-s", type=_seconds, help="...by this many seconds")
    inj.add_argument("--duplicate-rate", type=_fraction, help="fraction sent twice")
    inj.add_argument("--corrupt-rate", type=_fraction, help="fraction with one bit flipped")
    inj.add_argument("--seed", type=_count, help="random seed of the injection")
    sim.set_defaults(run=_sim)

    dm = sub.add_parser("demo", help="emulator + service: a Lissajous scan with summary and plots")
    dm.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    dm.add_argument("--duration", type=_demo_seconds, default=25.0, help="seconds of arm time")
    dm.set_defaults(run=_demo)

    bus = sub.add_parser("busload", help="worst-case CAN FD bus load of the protocol")
    bus.add_argument("--config", type=Path, default=None, help="rate and bit rates from here")
    bus.add_argument("--rate", type=float, default=None, help="control rate (Hz; 3000)")
    bus.add_argument("--bitrate-nominal", type=float, default=None, help="arbitration bit/s")
    bus.add_argument("--bitrate-data", type=float, default=None, help="data-phase bit/s")
    bus.add_argument("--json", action="store_true", help="print one JSON object")
    bus.set_defaults(run=_busload)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="target", required=True)
    geo = bench.add_parser("geometry", help="preprocessing and query time vs igl.AABB")
    geo.add_argument("--points", type=_positive_int, default=5000, help="query points per mesh")
    geo.add_argument(
        "--sizes",
        type=_positive_int,
        nargs="*",
        default=[26_000, 260_000, 1_000_000],
        help="face counts of generated meshes",
    )
    geo.add_argument("--json", action="store_true", help="print one JSON list of rows")
    geo.set_defaults(run=_bench_geometry)
    br = bench.add_parser("bridge", help="service loop latency over UDP between two processes")
    br.add_argument("--cycles", type=_positive_int, default=5000, help="timed cycles")
    br.add_argument("--busy-poll", action="store_true", help="both sides spin while waiting")
    br.add_argument(
        "--allow-idle",
        action="store_true",
        help="let idle CPUs halt (by default the run holds realtime.cpu_latency_us: 0)",
    )
    br.add_argument("--json", action="store_true", help="print one JSON object")
    br.set_defaults(run=_bench_bridge)
    sc = bench.add_parser("socketcan", help="raw AF_CAN vs python-can per frame (vcan)")
    sc.add_argument("--channel", default="vcan0", help="CAN FD interface")
    sc.add_argument("--frames", type=_positive_int, default=5000, help="frames per transport")
    sc.add_argument("--json", action="store_true", help="print one JSON object")
    sc.set_defaults(run=_bench_socketcan)
    tele = bench.add_parser("telemetry", help="the telemetry writer's cost, per sink")
    tele.add_argument(
        "--seconds", type=_positive_float, default=3.0, help="records of this much arm time"
    )
    tele.add_argument("--json", action="store_true", help="print one JSON object")
    tele.set_defaults(run=_bench_telemetry)
    host = bench.add_parser("host", help="how often this machine takes the core away")
    host.add_argument("--seconds", type=_positive_float, default=3.0, help="how long to watch")
    host.add_argument("--json", action="store_true", help="print one JSON object")
    host.set_defaults(run=_bench_host)
    ctl = bench.add_parser("controller", help="one full controller update on the phantom")
    ctl.add_argument(
        "--cycles", type=_positive_int, default=6000, help="closed-loop cycles to time"
    )
    ctl.add_argument("--json", action="store_true", help="print one JSON object")
    ctl.set_defaults(run=_bench_controller)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.run(args))
    except (MeshError, ConfigError, TransportError) as exc:
        print(f"meshimp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
