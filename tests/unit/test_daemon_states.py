"""The daemon's states (hilctl/service/states.py) as a table: each row an event, the state
before and the state after."""

from __future__ import annotations

import pytest

from hilctl.service.states import DaemonEvent, DaemonState, next_state

S, E = DaemonState, DaemonEvent


@pytest.mark.parametrize(
    ("before", "event", "after"),
    [
        (S.STARTING, E.BUS_UP, S.WAITING),
        (S.WAITING, E.DEMODULATOR_UP, S.IDLE),
        (S.IDLE, E.DEMODULATOR_LOST, S.WAITING),
        (S.IDLE, E.SESSION_STARTED, S.RUNNING),
        (S.WAITING, E.SESSION_STARTED, S.RUNNING),  # a lockstep session needs no rig
        (S.RUNNING, E.SESSION_ENDED, S.IDLE),
        (S.RUNNING, E.SESSION_ENDED_WAITING, S.WAITING),
        # A demodulator lost while a run has it lent is the run's to report: still running.
        (S.RUNNING, E.DEMODULATOR_LOST, S.RUNNING),
        (S.STARTING, E.SESSION_STARTED, S.STARTING),  # no session before the bus is up
        (S.RUNNING, E.STOP, S.STOPPING),
        (S.IDLE, E.STOP, S.STOPPING),
    ],
)
def test_each_event_moves_the_daemon_as_the_table_says(
    before: DaemonState, event: DaemonEvent, after: DaemonState
) -> None:
    assert next_state(before, event) == after


@pytest.mark.parametrize("event", list(DaemonEvent))
def test_stopping_is_latched(event: DaemonEvent) -> None:
    assert next_state(S.STOPPING, event) == S.STOPPING
