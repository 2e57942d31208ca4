"""The values the DBC's state and fault signals carry, as Python enums (their value tables
are in the DBC; the codec refuses a value a table does not list)."""

from __future__ import annotations

import enum


class EstopReason(enum.IntEnum):
    """EmergencyStop.Reason."""

    OPERATOR = 1
    SUPERVISOR = 2
    DRIVE_FAULT = 3
    COMM_TIMEOUT = 4


class DriveState(enum.IntEnum):
    """DriveStatus.State."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2
    RAMPING = 3


class DriveFault(enum.IntFlag):
    """DriveStatus.Faults: latched until a FaultReset."""

    COMM_TIMEOUT = 1  # no valid DriveCommand for the command timeout (CiA 402 abort)
    TRAVEL_LIMIT = 2
    OVER_FORCE = 4
    ESTOP = 8
    INVALID_COMMAND = 16
    HEARTBEAT_LOST = 32  # hilctl's heartbeat silent for the heartbeat timeout (CiA 301)


class HeartbeatState(enum.IntEnum):
    """HeartbeatHilctl.State: what the controller is doing (STOPPED: a clean exit)."""

    STARTING = 0
    IDLE = 1
    RUNNING = 2
    STOPPED = 3


class IdentityReason(enum.IntEnum):
    """EndEffectorIdentity.Reason: why it was sent."""

    BOOT = 0
    REQUEST = 1
