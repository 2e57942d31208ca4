"""The supervisor's stop rules as data (spec §6, style.md §5): a table of rules and a pure
``next_state(state, inputs, limits) -> (state, reason)``, apart from the loop that gathers
the inputs (:mod:`hilctl.control.loop`) and carries the stop out (zero force, drive disabled, stage
stopped, e-stop raised).

Two events are supervised: ``"tick"`` (time has advanced: the silences and the drive's own
fault) and ``"frame"`` (an FBG frame is about to become a cycle: the frame itself, then the
depth and the measured force). The first rule of the event's table that trips gives the
reason. STOPPED is latched: no input leaves it. The other stops (a bus error, an error
frame, an e-stop from the end effector, a lost demodulator, an internal error) are events
that the loop turns into a stop directly; they need no rule.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple


class Supervision(enum.StrEnum):
    RUNNING = "running"
    STOPPED = "stopped"


@dataclass(frozen=True)
class Limits:
    """The thresholds, from config (``[can] status_timeout_ms``, ``[loop]``, ``[plan]``)."""

    status_timeout_ms: float
    status_timeout_ticks: float  # status_timeout_ms at the tick rate
    fbg_silence_cycles: int
    bad_frames_to_stop: int
    depth_limit_mm: float  # insertion.depth_mm + loop.depth_margin_mm
    force_limit_n: float  # plan.max_force_n + loop.force_margin_n


class Inputs(NamedTuple):
    """What the loop measured at this event. ``drive_fault``: the drive's fault bits as
    text when the drive reports the fault state, else ""; ``frame_fault``: why the frame is
    not usable, else ""."""

    event: Literal["tick", "frame"]
    ticks_since_status: int = 0
    ticks_since_frame: int = 0
    drive_fault: str = ""
    frame_fault: str = ""
    frame_sequence: int = 0
    bad_frames_in_row: int = 0
    depth_mm: float = 0.0
    force_n: float = 0.0

    @classmethod
    def tick(cls, ticks_since_status: int, ticks_since_frame: int, drive_fault: str) -> Inputs:
        return cls("tick", ticks_since_status, ticks_since_frame, drive_fault)

    @classmethod
    def frame(
        cls, frame_fault: str, sequence: int, bad_in_row: int, depth_mm: float, force_n: float
    ) -> Inputs:
        return cls("frame", 0, 0, "", frame_fault, sequence, bad_in_row, depth_mm, force_n)


@dataclass(frozen=True)
class Rule:
    event: Literal["tick", "frame"]
    name: str
    trips: Callable[[Inputs, Limits], bool]
    reason: Callable[[Inputs, Limits], str]


#: In order: the first rule of an event that trips is the reason.
RULES: tuple[Rule, ...] = (
    Rule(
        "tick",
        "drive status silent",
        lambda i, lim: i.ticks_since_status > lim.status_timeout_ticks,
        lambda i, lim: f"no drive status for {lim.status_timeout_ms:g} ms",
    ),
    Rule(
        "tick",
        "FBG silent",
        lambda i, lim: i.ticks_since_frame > lim.fbg_silence_cycles,
        lambda i, lim: f"no FBG frame for {lim.fbg_silence_cycles} cycles",
    ),
    Rule(
        "tick",
        "drive fault",
        lambda i, lim: bool(i.drive_fault),
        lambda i, lim: f"drive fault {i.drive_fault}",
    ),
    Rule(
        "frame",
        "bad FBG frames",
        lambda i, lim: bool(i.frame_fault) and i.bad_frames_in_row >= lim.bad_frames_to_stop,
        lambda i, lim: f"FBG frame {i.frame_sequence}: {i.frame_fault}",
    ),
    Rule(
        "frame",
        "over depth",
        lambda i, lim: not i.frame_fault and i.depth_mm > lim.depth_limit_mm,
        lambda i, lim: f"depth {i.depth_mm:.2f} mm beyond the limit",
    ),
    Rule(
        "frame",
        "over force",
        lambda i, lim: not i.frame_fault and abs(i.force_n) > lim.force_limit_n,
        lambda i, lim: f"measured force {i.force_n:+.2f} N beyond the limit",
    ),
)
_BY_EVENT = {e: tuple(r for r in RULES if r.event == e) for e in ("tick", "frame")}


def next_state(state: Supervision, inputs: Inputs, limits: Limits) -> tuple[Supervision, str]:
    """The state after ``inputs``, and the reason when it is a stop ("" otherwise)."""
    if state == Supervision.STOPPED:
        return state, ""
    for rule in _BY_EVENT[inputs.event]:
        if rule.trips(inputs, limits):
            return Supervision.STOPPED, rule.reason(inputs, limits)
    return state, ""
