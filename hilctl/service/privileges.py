"""The real-time privileges the daemon asks for at start: SCHED_FIFO at ``[daemon]
realtime_priority``, mlockall when ``lock_memory``, and the garbage collector's start-up
objects frozen. Each is taken where permitted; what was refused is said once, in the log
and in ``status``."""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
from typing import Any

from hilctl.config import DaemonConfig

_MCL_CURRENT, _MCL_FUTURE = 1, 2


def acquire(daemon: DaemonConfig, log: Any) -> dict[str, str]:
    """What was obtained, by kind ("sched", "memory", "gc"), in words."""
    out: dict[str, str] = {}
    prio = daemon.realtime_priority
    if prio > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            out["sched"] = f"SCHED_FIFO {prio}"
        except (PermissionError, OSError) as err:
            out["sched"] = f"SCHED_OTHER (SCHED_FIFO refused: {err.strerror or err})"
    else:
        out["sched"] = "SCHED_OTHER (realtime_priority = 0)"
    if daemon.lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            out["memory"] = "locked (mlockall)"
        else:
            e = ctypes.get_errno()
            out["memory"] = f"not locked (mlockall: {errno.errorcode.get(e, e)})"
    gc.collect()
    gc.freeze()
    out["gc"] = "frozen after start-up"
    degraded = [v for v in out.values() if "refused" in v or "not locked" in v]
    if degraded:
        log.warning("running without real-time privileges", **out)
    else:
        log.info("real-time privileges", **out)
    return out
