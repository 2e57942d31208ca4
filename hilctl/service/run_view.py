"""The daemon's view of the running (or last) insertion: what ``session status`` shows and
``--follow`` draws. A run observer (:mod:`hilctl.control.observer`) that keeps only the newest
row, the loop's state and the lateness it was told of: the status, from the control
socket's thread, reads these and asks the loop nothing."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import can

from hilctl.control.recorder import COLUMNS
from hilctl.core.frames import WavelengthFrame

#: The loop's state after each of its events (the loop's LoopState values).
_STATE_AFTER = {"activated": "active", "done": "done", "safe_stop": "safe_stop"}


class RunView:
    def __init__(self) -> None:
        self.row: tuple[float, ...] | None = None
        self.cycles = 0
        self.state = "inactive"
        self.last_fault = ""
        self.overruns: int | None = None
        self.late_frames: int | None = None

    def on_cycle(self, row: tuple[float, ...]) -> None:
        self.row = row  # one reference: a reader in another thread sees a whole row
        self.cycles += 1

    def on_can(self, t_s: float, msg: can.Message) -> None:
        pass

    def on_fbg(self, t_s: float, frame: WavelengthFrame) -> None:
        pass

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        self.state = _STATE_AFTER.get(name, self.state)
        if name == "safe_stop":
            self.last_fault = str(fields.get("reason", ""))
        elif name == "overrun":
            self.overruns = _int(fields.get("overruns"))
            self.late_frames = _int(fields.get("late_frames"))

    def as_dict(self) -> dict[str, Any]:
        row = self.row if self.row is not None else (math.nan,) * len(COLUMNS)
        values = dict(zip(COLUMNS, (v if math.isfinite(v) else None for v in row), strict=True))
        return {
            "state": self.state,
            "cycles": self.cycles,
            "depth_mm": values["depth_mm"],
            "tip_estimate_mm": values["tip_estimate_mm"],
            "f_star_n": values["f_star_n"],
            "force_reference_n": values["force_reference_n"],
            "force_measured_n": values["force_measured_n"],
            "late_frames": self.late_frames,
            "overruns": self.overruns,
            "last_fault": self.last_fault,
        }


def _int(v: object) -> int | None:
    return int(v) if isinstance(v, int | float) else None
