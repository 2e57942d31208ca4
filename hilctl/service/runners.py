"""How the daemon runs one insertion of a session, by the session's clock.

- lockstep: the simulated end effector in this process (``hilctl.experiments.simulate``),
  on a virtual bus, whatever ``[can]`` says; the daemon's poll runs every 20 ticks.
- realtime: the real (or firmware_sim) end effector on the daemon's bus and demodulator,
  lent to the run (:func:`hilctl.control.realtime.run_insertion`); the loop's events go to
  the daemon's log, CAN faults rate-limited.

Both raise :class:`~hilctl.errors.SessionInterrupted` when ``stop()`` gives a reason.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import can

from hilctl.config import HilctlConfig
from hilctl.errors import SessionInterrupted
from hilctl.service import logs
from hilctl.service.devices import Devices


def lockstep(
    cfg: HilctlConfig,
    controller: str,
    seed: int,
    plan: Any,
    trace: Any,
    keep: Any,
    *,
    poll: Callable[[], None],
    stop: Callable[[], str],
) -> dict[str, Any]:
    from hilctl.experiments.simulate import simulate

    def poll_or_stop() -> None:
        poll()
        if stop():
            raise SessionInterrupted(stop())

    virtual = cfg.can.model_copy(update={"interface": "virtual"})
    lock = cfg.model_copy(update={"can": virtual})
    return simulate(lock, controller, seed, plan, can_trace=trace, keep=keep, poll=poll_or_stop)


def realtime(
    cfg: HilctlConfig,
    controller: str,
    plan: Any,
    trace: Any,
    keep: Any,
    *,
    devices: Devices,
    log: Any,
    poll: Callable[[], None],
    stop: Callable[[], str],
) -> dict[str, Any]:
    """One realtime insertion; afterwards the end effector's view holds what the run's last
    DriveStatus said (a safe stop latched it)."""
    from hilctl.control.realtime import run_insertion

    limited = logs.RateLimited(log)

    def on_event(name: str, fields: dict[str, object]) -> None:
        if name == "can_fault":
            limited.warning(str(fields.get("kind")), "can fault", **fields)
        elif name == "internal_error":
            log.error(name, **fields)
        elif name == "overrun":  # at most once a second (realtime.Overruns)
            log.warning(name, **fields)
        else:
            log.info(name, **fields)

    def stamp(msg: can.Message) -> None:
        if not msg.timestamp:
            msg.timestamp = time.time()
        trace.on_message_received(msg)

    codec = devices.codec
    try:
        with devices.lent() as (bus, demod):
            out = run_insertion(
                cfg,
                bus,
                demod,
                controller,
                plan,
                stop=stop,
                poll=poll,
                trace=stamp,
                keep=keep,
                on_event=on_event,
                codec=codec,
            )
    finally:
        codec.on_fault = None  # the run's loop reported its CAN faults; it is over
    loop = keep.get("loop")
    if loop is not None:
        devices.end_effector.drive_state = int(loop.status.drive_state)
        devices.end_effector.faults = int(loop.status.drive_faults)
    return out
