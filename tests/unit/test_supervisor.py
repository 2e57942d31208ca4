"""The supervisor's stop rules (hilctl/core/supervisor.py) as a table: each row an event's
inputs, the state before, and the state and reason after."""

from __future__ import annotations

import pytest

from hilctl.core.supervisor import RULES, Inputs, Limits, Supervision, next_state

LIM = Limits(
    status_timeout_ms=20.0,
    status_timeout_ticks=20.0,
    fbg_silence_cycles=10,
    bad_frames_to_stop=2,
    depth_limit_mm=81.0,
    force_limit_n=5.0,
)
RUN, STOP = Supervision.RUNNING, Supervision.STOPPED

TABLE = [
    # (inputs, state before, state after, reason)
    (Inputs("tick", 20, 10), RUN, RUN, ""),  # at the limits: not beyond them
    (Inputs("tick", 21, 0), RUN, STOP, "no drive status for 20 ms"),
    (Inputs("tick", 0, 11), RUN, STOP, "no FBG frame for 10 cycles"),
    (Inputs("tick", 0, 0, "<DriveFault.ESTOP: 8>"), RUN, STOP, "drive fault <DriveFault.ESTOP: 8>"),
    # Both silences at once: the drive status is the first rule.
    (Inputs("tick", 50, 50), RUN, STOP, "no drive status for 20 ms"),
    # A tick does not look at the frame's rules, nor a frame at the tick's.
    (Inputs("tick", 0, 0, depth_mm=200.0, force_n=50.0), RUN, RUN, ""),
    (Inputs("frame", 99, 99, "fault"), RUN, RUN, ""),
    (Inputs("frame", frame_fault="non-finite wavelength", bad_frames_in_row=1), RUN, RUN, ""),
    (
        Inputs("frame", frame_fault="non-finite wavelength", frame_sequence=7, bad_frames_in_row=2),
        RUN,
        STOP,
        "FBG frame 7: non-finite wavelength",
    ),
    (Inputs("frame", depth_mm=81.0, force_n=-5.0), RUN, RUN, ""),
    (Inputs("frame", depth_mm=81.01), RUN, STOP, "depth 81.01 mm beyond the limit"),
    (Inputs("frame", force_n=-5.5), RUN, STOP, "measured force -5.50 N beyond the limit"),
    (Inputs("frame", depth_mm=90.0, force_n=9.0), RUN, STOP, "depth 90.00 mm beyond the limit"),
    # A bad frame's depth and force are not measurements: only its own rule applies.
    (Inputs("frame", frame_fault="x", bad_frames_in_row=1, depth_mm=90.0), RUN, RUN, ""),
    # Latched: nothing leaves STOPPED, nothing is reported again.
    (Inputs("tick", 21, 0), STOP, STOP, ""),
    (Inputs("frame"), STOP, STOP, ""),
]


@pytest.mark.parametrize(("inputs", "before", "after", "reason"), TABLE)
def test_next_state(inputs: Inputs, before: Supervision, after: Supervision, reason: str) -> None:
    assert next_state(before, inputs, LIM) == (after, reason)


def test_every_rule_has_a_row_that_trips_it() -> None:
    tripped = set()
    for inputs, before, after, _reason in TABLE:
        if before == RUN and after == STOP:
            rule = next(r for r in RULES if r.event == inputs.event and r.trips(inputs, LIM))
            tripped.add(rule.name)
    assert tripped == {r.name for r in RULES}
