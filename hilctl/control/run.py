"""One insertion as its callers see it: what runs it (a :class:`Runner`, by clock) and what
it gives back (a :class:`RunResult`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from hilctl.config import HilctlConfig
from hilctl.control.loop import ControlLoop
from hilctl.control.observer import RunObserver
from hilctl.core.planner import Plan


@dataclass(frozen=True)
class RunResult:
    """An insertion, over.

    ``figures``: what ``simulate --json`` prints and meta.json holds (units in the key
    names); ``loop``: the loop as the run left it (its cycle table, seeds and counters; None
    if the run failed before it had one); ``interrupted``: the run was stopped on request
    (a signal, the operator), its reason in ``figures["stop_reason"]``."""

    figures: dict[str, Any]
    loop: ControlLoop | None = None
    interrupted: bool = False


class Runner(Protocol):
    """How a session runs one insertion: in lockstep against firmware_sim in this process,
    or in real time against the end effector (the daemon's)."""

    def __call__(
        self,
        cfg: HilctlConfig,
        controller: str,
        seed: int,
        plan: Plan,
        observer: RunObserver | None,
    ) -> RunResult: ...
