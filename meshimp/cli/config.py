"""``meshimp config``: check a service config (``check``), export its JSON Schema for
editors (``schema``), or write a UDP link's key file (``key``)."""

from __future__ import annotations

import argparse
import errno
import json
import socket
import sys
from pathlib import Path
from typing import Any

from meshimp.cli import args as args_

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def json_schema() -> dict[str, Any]:
    """The service config's JSON Schema (draft 2020-12), as editors read it."""
    from meshimp.schema import ServiceConfig

    schema = ServiceConfig.model_json_schema()
    for part in [schema, *schema.get("$defs", {}).values()]:
        if "description" in part:  # a class docstring: what it is, not what it raises
            part["description"] = part["description"].split("\n\nRaises:")[0]
    return {"$schema": JSON_SCHEMA_DIALECT, **schema, "title": "meshimp service config"}


def check(args: argparse.Namespace) -> int:
    """Validate the file, then build what only shows when the pieces meet (robot,
    surface, controller and its modes; the emulator's section with the rate, as
    ``meshimp sim`` does, if the file has one: a real arm's file need not) and look at
    what the machine has now (a live service on the control socket; the UDP hosts
    resolved, the local one this machine's). Every problem the schema finds is one
    line."""
    from meshimp.bridge.transport import TransportError, udp_addresses
    from meshimp.build import build_controller
    from meshimp.schema import ConfigError, load
    from meshimp.sim import emulator_config

    try:
        cfg = load(args.file)
        controller = build_controller(cfg)
        if "emulator" in cfg.model_fields_set:
            emulator_config(cfg)
        if cfg.bus.transport == "udp":
            try:  # as the service will open the link (a name's address: the network's now)
                udp_addresses(cfg.bus, "controller")
            except TransportError as exc:
                raise ConfigError(str(exc)) from None
        if cfg.control_socket is not None and _listening(cfg.control_socket):
            raise ConfigError(
                f"control_socket: another process is listening on {args_.shown(cfg.control_socket)}"
            )
    except ConfigError as exc:
        for line in exc.problems:
            print(f"meshimp: error: {line}", file=sys.stderr)
        return 2
    surface = controller.law.task.surface
    modes = ", ".join(
        f"{name} (initial)" if name == cfg.control.initial_mode else name
        for name in controller.modes
    )
    print(
        f"{args_.shown(args.file)}: OK: {cfg.control.rate_hz:g} Hz over "
        f"{cfg.bus.transport}; modes {modes}; surface {args_.shown(cfg.surface.mesh.name)}: "
        f"{len(surface.F)} faces, d_max {surface.d_max * 1e3:.3g} mm"
    )
    return 0


def _listening(path: Path) -> bool:
    """Whether a process accepts connections on the Unix socket at ``path``; a socket
    left by a previous run (nobody listening) is not in use: the service replaces it.

    Raises:
        ConfigError: a socket that cannot be tried (permissions).
    """
    from meshimp.schema import ConfigError

    if not path.is_socket():
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
        # non-blocking: a listener that does not accept (hung, its backlog full) would
        # hold a blocking connect for as long as it listens
        probe.setblocking(False)
        try:
            probe.connect(str(path))
        except BlockingIOError:  # its backlog full: listening
            return True
        except ConnectionRefusedError:
            return False
        except OSError as exc:
            raise ConfigError(
                f"control_socket: {args_.shown(path)}: cannot check: {exc.strerror}"
            ) from exc
    return True


def schema(args: argparse.Namespace) -> int:
    text = json.dumps(json_schema(), indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return 0
    from meshimp.geometry.io import create

    problem = args_.unwritable(args.out)
    if problem is None:
        try:
            with create(args.out) as fh:
                fh.write(text)
        except OSError as exc:
            problem = exc.strerror
    if problem is not None:
        print(
            f"meshimp config schema: error: --out {args_.shown(args.out)}: cannot write: {problem}",
            file=sys.stderr,
        )
        return 2
    print(f"wrote {args_.shown(args.out)}")
    return 0


def key(args: argparse.Namespace) -> int:
    """A new random key for the UDP link (``bus.key_file``), readable by its owner only,
    its directory made (owner only) if missing; an existing file is left as it is (a
    key in use)."""
    from meshimp.bridge.udp import write_key

    path = args.file.expanduser()
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        write_key(path)
    except OSError as exc:
        why = "exists (a key in use is not replaced)" if exc.errno == errno.EEXIST else exc.strerror
        print(f"meshimp config key: error: {args_.shown(path)}: {why}", file=sys.stderr)
        return 2
    print(f"wrote {args_.shown(path)} (mode 600)")
    return 0


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    config = sub.add_parser(
        "config", help="service configs: check one, export the schema, write a UDP key"
    )
    action = config.add_subparsers(dest="action", required=True)
    chk = action.add_parser(
        "check", help="validate a config and build its controller (exit 0 OK, 2 not)"
    )
    chk.add_argument("file", type=Path, help="service YAML (config/)")
    chk.set_defaults(run=check)
    sch = action.add_parser("schema", help="the JSON Schema of service configs, for editors")
    sch.add_argument("--out", type=Path, default=None, help="write here (default: stdout)")
    sch.set_defaults(run=schema)
    k = action.add_parser("key", help="write a new key file for the UDP link (bus.key_file)")
    k.add_argument("file", type=Path, help="where (e.g. ~/.config/meshimp/udp.key)")
    k.set_defaults(run=key)
