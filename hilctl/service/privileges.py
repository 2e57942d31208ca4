"""The real-time privileges of the daemon: SCHED_FIFO at ``[daemon] realtime_priority`` for
the main thread while it runs a real-time insertion, and only then; a priority above it for
the heartbeat's thread for good; the memory locked (``lock_memory``); the garbage
collector's start-up objects frozen. Each is taken where permitted; what was refused is said
once, in the log and in ``status``.

Why only during an insertion: the main thread also runs lockstep sessions and writes
reports, for seconds of CPU at a time. At real-time priority that starves every other thread
of its core, the heartbeat's among them, and the end effector then latches HEARTBEAT_LOST
though nothing is wrong. The heartbeat says "this process is alive": it runs above the loop,
and needs a few microseconds every 100 ms.

The memory is locked on fault (``MCL_ONFAULT``): a page is locked once it is touched, so
what is resident is what the daemon uses (the loop's pages are touched by its warm-up before
a run), not every page of every library it maps.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import gc
import os
from collections.abc import Iterator
from typing import Any

from hilctl.config import DaemonConfig

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
#: The heartbeat's thread runs this much above the loop's priority.
HEARTBEAT_ABOVE = 1


def acquire(daemon: DaemonConfig, log: Any) -> dict[str, str]:
    """What was obtained, by kind ("sched", "memory", "gc"), in words. SCHED_FIFO is tried
    and given back at once: the main thread takes it for each real-time insertion
    (:func:`realtime`)."""
    out: dict[str, str] = {}
    prio = daemon.realtime_priority
    ordinary()
    if prio > 0:
        try:
            with realtime(prio):
                pass
            out["sched"] = f"SCHED_FIFO {prio} during real-time insertions"
        except OSError as err:
            out["sched"] = f"SCHED_OTHER (SCHED_FIFO refused: {err.strerror or err})"
    else:
        out["sched"] = "SCHED_OTHER (realtime_priority = 0)"
    if daemon.lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
            out["memory"] = "locked (mlockall, on fault)"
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


def ordinary() -> None:
    """The calling thread at SCHED_OTHER if it was started real-time (a unit's
    ``CPUSchedulingPolicy=fifo``, ``chrt``): between insertions the main thread is ordinary."""
    if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@contextlib.contextmanager
def realtime(priority: int) -> Iterator[None]:
    """The calling thread at SCHED_FIFO ``priority`` for the block (OSError if refused),
    its policy before given back after it. Linux sets a policy per thread."""
    if priority <= 0:
        yield
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, before[0], before[1])


def raise_this_thread(priority: int) -> str:
    """The calling thread at SCHED_FIFO ``priority`` for good (the heartbeat's); what it got."""
    if priority <= 0:
        return "SCHED_OTHER"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
        return f"SCHED_FIFO {min(priority, 99)}"
    except OSError as err:
        return f"SCHED_OTHER (SCHED_FIFO refused: {err.strerror or err})"
