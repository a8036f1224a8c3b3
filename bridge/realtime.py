"""Optional real-time settings of the service process, each with a clear message when
the system does not permit it (no CAP_SYS_NICE, no memlock limit, no such CPU)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

from bridge.config import RealtimeConfig

log = logging.getLogger("meshimp.bridge")
MCL_CURRENT, MCL_FUTURE = 1, 2


def apply(cfg: RealtimeConfig) -> list[str]:
    """Apply what the config asks for; returns one line per setting that failed."""
    problems = []
    if cfg.cpus is not None:
        try:
            os.sched_setaffinity(0, set(cfg.cpus))
        except OSError as exc:
            here = sorted(os.sched_getaffinity(0))
            problems.append(f"realtime.cpus {list(cfg.cpus)}: {exc.strerror} (CPUs here: {here})")
    if cfg.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
        except PermissionError:
            problems.append(
                f"realtime.priority {cfg.priority}: SCHED_FIFO not permitted; run as a user with "
                f"CAP_SYS_NICE or an rtprio limit (deploy/README.md)"
            )
    if cfg.mlockall:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            problems.append(
                f"realtime.mlockall: {os.strerror(ctypes.get_errno())}; raise the memlock limit "
                f"(LimitMEMLOCK=infinity in the unit)"
            )
    for p in problems:
        log.warning("%s", p)
    return problems
