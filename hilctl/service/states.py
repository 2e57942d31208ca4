"""The daemon's states as data (style.md §5): a table of transitions and a pure
``next_state(state, event)``, apart from the daemon that sees the events (its devices, its
sessions) and acts on the new state (sd_notify's STATUS, the log, the heartbeat).

::

    starting ─bus up─▶ waiting ─demodulator up─▶ idle ─session started─▶ running
                         ▲  ◀──demodulator lost──┘  ◀──session ended──────┘
                         └──────────── session ended (no demodulator) ◀──┘
    any state ─stop─▶ stopping (latched)

A lockstep session needs no end effector: it starts from ``waiting`` too. An event the
table has no row for leaves the state as it is (a demodulator lost while a run has it lent
is the run's to report).
"""

from __future__ import annotations

import enum


class DaemonState(enum.StrEnum):
    STARTING = "starting"
    WAITING = "waiting"  # the bus is up, the demodulator not (yet)
    IDLE = "idle"
    RUNNING = "running"
    STOPPING = "stopping"


class DaemonEvent(enum.StrEnum):
    BUS_UP = "bus up"
    DEMODULATOR_UP = "demodulator up"
    DEMODULATOR_LOST = "demodulator lost"
    SESSION_STARTED = "session started"
    SESSION_ENDED = "session ended"  # the demodulator still up
    SESSION_ENDED_WAITING = "session ended, no demodulator"
    STOP = "stop"


S, E = DaemonState, DaemonEvent
TRANSITIONS: dict[tuple[DaemonState, DaemonEvent], DaemonState] = {
    (S.STARTING, E.BUS_UP): S.WAITING,
    (S.WAITING, E.DEMODULATOR_UP): S.IDLE,
    (S.WAITING, E.DEMODULATOR_LOST): S.WAITING,  # a new reason to wait
    (S.IDLE, E.DEMODULATOR_LOST): S.WAITING,
    (S.IDLE, E.SESSION_STARTED): S.RUNNING,
    (S.WAITING, E.SESSION_STARTED): S.RUNNING,  # a lockstep session
    (S.RUNNING, E.SESSION_ENDED): S.IDLE,
    (S.RUNNING, E.SESSION_ENDED_WAITING): S.WAITING,
    **{(state, E.STOP): S.STOPPING for state in S},
}
#: The states a session of each clock may start in: a lockstep session needs no end
#: effector, a realtime one the whole rig.
STATES_TO_START = {"lockstep": (S.IDLE, S.WAITING), "realtime": (S.IDLE,)}


def next_state(state: DaemonState, event: DaemonEvent) -> DaemonState:
    """The state after ``event`` (the same one where the table has no row for it)."""
    return TRANSITIONS.get((state, event), state)
