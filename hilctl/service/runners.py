"""How the daemon runs one insertion of a session, by the session's clock.

- lockstep: the simulated end effector in this process
  (:func:`hilctl.experiments.session.lockstep_runner`), on a virtual bus, whatever ``[can]``
  says; the daemon's poll runs every 20 ticks.
- realtime: the real (or firmware_sim) end effector on the daemon's bus and demodulator,
  lent to the run (:func:`hilctl.control.realtime.run_insertion`); the loop's events go to
  the daemon's log, CAN faults rate-limited.

Both stop safely when ``stop()`` gives a reason, and say in their result that they were
interrupted.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hilctl.config import HilctlConfig
from hilctl.control.observer import RunObserver
from hilctl.control.realtime import run_insertion
from hilctl.control.run import RunResult
from hilctl.core.planner import Plan
from hilctl.service import logs
from hilctl.service.devices import Devices


def realtime(
    cfg: HilctlConfig,
    controller: str,
    plan: Plan,
    observer: RunObserver | None,
    *,
    devices: Devices,
    log: Any,
    poll: Callable[[], None],
    stop: Callable[[], str],
) -> RunResult:
    """One realtime insertion; afterwards the end effector's view holds what the run's last
    DriveStatus said (a safe stop latched it)."""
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

    codec = devices.codec
    try:
        with devices.lent() as (bus, demod):
            result = run_insertion(
                cfg,
                bus,
                demod,
                controller,
                plan,
                stop=stop,
                poll=poll,
                observer=observer,
                on_event=on_event,
                codec=codec,
            )
    finally:
        codec.on_fault = None  # the run's loop reported its CAN faults; it is over
    if result.loop is not None:
        status, view = result.loop.status, devices.end_effector
        view.drive_state = int(status.drive_state)
        view.faults = int(status.drive_faults)
        if status.identity is not None:  # a reboot the run saw is latched as one seen idle
            view.identify(status.identity)
    return result
