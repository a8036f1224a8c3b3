"""The service config the two-process tests (``meshimp run`` + ``meshimp sim`` over UDP
on loopback) start from: tests/test_hil.py, tests/test_redteam_s17_bus.py."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from meshimp.bridge.udp import write_key

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A UDP port on loopback nobody holds now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hil_config(
    tmp_path: Path, bus: dict[str, Any] | None = None, name: str = "hil.yaml", force: float = 3.0
) -> Path:
    """A config file in ``tmp_path``: hands-on at ``force`` on the bundled phantom, 3 kHz
    lockstep over UDP on two free loopback ports with a fresh key (or ``bus``)."""
    key = tmp_path / "udp.key"
    if not key.exists():
        write_key(key)
    cfg = {
        "robot": {"model": str(ROOT / "config/robots/miro.xml")},
        "surface": {"mesh": str(ROOT / "config/phantoms/torso.obj"), "position": [0.55, 0.0, 0.0]},
        "control": {
            "rate_hz": 3000,
            "stiffness": [0, 0, 1000, 50, 50],
            "initial_mode": "hands_on",
            "modes": {"hands_on": {"force_n": force, "k_object": 3000}},
        },
        "bus": bus
        or {
            "transport": "udp",
            "local": ["127.0.0.1", free_port()],
            "peer": ["127.0.0.1", free_port()],
            "key_file": str(key),
        },
        # lockstep runs slower than real time: wait up to 100 ms per cycle before a miss
        "watchdog": {"missed_cycles": 3, "wait_factor": 300, "overrun_budget": 0.01},
        "emulator": {"timing": "lockstep", "wait_s": 0.05, "t_wd": 0.003, "k_object": 3000},
    }
    path = tmp_path / name
    path.write_text(yaml.safe_dump(cfg))
    return path


def meshimp(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """``python -m meshimp *args`` from the checkout, its output piped (text), with
    ``env`` added to this process's environment."""
    return subprocess.Popen(
        [sys.executable, "-m", "meshimp", *args],
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=None if env is None else {**os.environ, **env},
    )


@contextlib.contextmanager
def reaped(*procs: subprocess.Popen[str]) -> Iterator[None]:
    """However the block ends, what still runs is killed (a failed wait left a pair
    running for good) and every process reaped."""
    try:
        yield
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=60)
