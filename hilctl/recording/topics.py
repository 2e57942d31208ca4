"""The recording's topics, the same in ``run.mcap`` and on the live view.

======================  =============  ===================================================
topic                   encoding       one message per
======================  =============  ===================================================
``/hilctl/cycle``       JSON           control cycle: the columns of ``cycles.csv``
``/can/frames``         JSON           CAN frame on the bus: id, data, direction, the
                                       message's name and its decoded signals
``/fbg/frames``         JSON           FBG frame: sequence, stamp, wavelengths (nm), fibre
                                       by fibre in one array
``/hilctl/events``      JSON           state change, fault, stop reason, overrun warning
``/needle/shape``       protobuf       ~20 Hz: the estimated needle (foxglove.SceneUpdate,
                                       a line strip in the frame ``needle``, mm)
``/needle/path``        JSON           5 Hz, and at the end: the tip's path so far, every
                                       0.25 mm of depth: depth, FBG estimate, plan, truth
======================  =============  ===================================================

Times: each message's log time is the run's start (wall clock) plus its run time, so that
the six topics line up on one time axis.

``/needle/path`` is the paper's Fig 14 as one message: a plot of its arrays against its
``depth_mm`` (Lichtblick's and Foxglove's "path (current)" x axis) draws the tip against
depth up to that moment, from a file as on the live view. (Lichtblick 1.28 draws no
custom x axis taken from a series of messages when it plays a file.)

The JSON schemas are of the kind Lichtblick and Foxglove read (their ``parseJsonSchema``):
one type per field, arrays of numbers, integers, strings or objects, never of arrays. A
value the run does not have (a NaN) is written as null in a "number" field, which both
draw as a gap.
"""

from __future__ import annotations

import functools
from typing import Any

import cantools
import foxglove
from foxglove.channels import SceneUpdateChannel
from foxglove.messages import (
    Color,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    SceneEntity,
    SceneUpdate,
    Timestamp,
)

from hilctl.control.recorder import COLUMNS
from hilctl.dbc import dbc_text

CYCLE = "/hilctl/cycle"
CAN_FRAMES = "/can/frames"
FBG_FRAMES = "/fbg/frames"
EVENTS = "/hilctl/events"
SHAPE = "/needle/shape"
PATH = "/needle/path"
#: The path's resolution in depth (mm), and how often it is written: each message holds
#: the whole path so far (~20 KB at 80 mm), so at 5 Hz rather than the shape's 20 Hz
#: (~0.3 MB in an 80 mm run's file, not ~1.1 MB).
PATH_STEP_MM = 0.25
PATH_PERIOD_S = 0.2
#: MCAP chunk size: what a writer killed outright can lose at most (uncompressed bytes).
CHUNK_BYTES = 256 * 1024
SHAPE_PERIOD_S = 0.05  # 20 Hz
SHAPE_FRAME = "needle"

_NUMBER = {"type": "number"}

#: The events (``/hilctl/events``): the loop's (hilctl.control.loop, .events, .realtime),
#: the recorder's own two notes at a file's end, the daemon's record of who asked for the
#: run and who stopped it (the control socket's peer credentials), and who the end effector
#: said it was (EndEffectorIdentity, at the run's end).
EVENT_NAMES = (
    "activated",
    "done",
    "safe_stop",
    "overrun",
    "can_fault",
    "fbg_fault",
    "internal_error",
    "recording_full",
    "fbg_frames_without_wavelengths",
    "operator_request",
    "end_effector_identity",
)
#: Every field an event carries besides ``t_s`` and ``event``, with its one JSON type (as
#: Lichtblick's schema reader wants: one type per field, whichever event carries it).
EVENT_FIELDS: dict[str, str] = {
    "depth_mm": "number",  # done, safe_stop: the depth reached
    "reason": "string",  # safe_stop: why (spec §6's stops)
    "overruns": "integer",  # overrun: the counts so far, the new ones since the last warning
    "late_frames": "integer",
    "new_overruns": "integer",
    "new_late_frames": "integer",
    "longest_ms": "number",  # overrun: the longest lateness of a wake-up so far
    "kind": "string",  # can_fault: what the codec refused (crc, counter, range, ...); fbg_fault
    "detail": "string",
    "part": "string",  # internal_error: the loop's part and the error (the traceback goes
    "error": "string",  # to the daemon's log, not into the file)
    "column": "string",  # recording_full: the recording's column that filled ...
    "refused": "integer",  # ... and the frames it refused
    "count": "integer",  # fbg_frames_without_wavelengths
    "request": "string",  # operator_request: submit or abort, from the process ...
    "uid": "integer",  # ... of this user
    "pid": "integer",
    "protocol_version": "integer",  # end_effector_identity: what it speaks ...
    "dbc_crc32": "string",  # ... the CRC-32 of its DBC, in hex
    "boot_id": "integer",  # ... the number drawn at its boot
    "matches": "boolean",  # ... and whether that is hilctl's protocol
}


@functools.cache
def signal_names() -> tuple[str, ...]:
    """Every signal of the shipped DBC, the properties of a CAN frame's ``signals``."""

    db = cantools.database.load_string(dbc_text(), database_format="dbc")
    assert isinstance(db, cantools.database.can.Database)
    return tuple(sorted({s.name for m in db.messages for s in m.signals}))


SCHEMAS: dict[str, dict[str, Any]] = {
    CYCLE: {
        "title": "hilctl.Cycle",
        "type": "object",
        "properties": {name: _NUMBER for name in COLUMNS},
    },
    CAN_FRAMES: {
        "title": "hilctl.CanFrame",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "id": {"type": "integer"},
            "data": {"type": "array", "items": {"type": "integer"}},
            "direction": {"type": "string", "enum": ["tx", "rx"]},
            "name": {"type": "string"},
            # The message's signals ({} for a frame the DBC does not decode)
            "signals": {"type": "object", "properties": {n: _NUMBER for n in signal_names()}},
        },
    },
    FBG_FRAMES: {
        "title": "hilctl.FbgFrame",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "sequence": {"type": "integer"},
            "timestamp_ns": {"type": "integer"},
            "fibres": {"type": "integer", "minimum": 0},
            "gratings": {"type": "integer", "minimum": 0},
            # fibre 0's gratings from the tip, then fibre 1's, … (fibres × gratings values)
            "wavelengths_nm": {"type": "array", "items": _NUMBER},
        },
    },
    PATH: {
        "title": "hilctl.NeedlePath",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            # one value per 0.25 mm of depth reached, the same length in each array
            "depth_mm": {"type": "array", "items": _NUMBER},
            "tip_estimate_mm": {"type": "array", "items": _NUMBER},
            "tip_planned_mm": {"type": "array", "items": _NUMBER},
            "tip_true_mm": {"type": "array", "items": _NUMBER},  # null in a real run
        },
    },
    EVENTS: {
        "title": "hilctl.Event",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "event": {"type": "string", "enum": list(EVENT_NAMES)},
            **{name: {"type": kind} for name, kind in EVENT_FIELDS.items()},
        },
    },
}


def channels(context: Any) -> dict[str, Any]:
    """The six channels on a foxglove-sdk context."""

    out: dict[str, Any] = {
        topic: foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)
        for topic, schema in SCHEMAS.items()
    }
    out[SHAPE] = SceneUpdateChannel(SHAPE, context=context)
    return out


def scene_update(points: list[tuple[float, float]], log_time_ns: int) -> Any:
    """The needle as a line strip through ``points`` (z along the insertion, u lateral)."""

    line = LinePrimitive(
        type=LinePrimitiveLineType.LineStrip,
        thickness=1.27,  # the needle's outer diameter (mm), drawn in scene units
        points=[Point3(x=z, y=u, z=0.0) for z, u in points],
        color=Color(r=0.85, g=0.85, b=0.9, a=1.0),
    )
    stamp = Timestamp(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000)
    entity = SceneEntity(timestamp=stamp, frame_id=SHAPE_FRAME, id="needle", lines=[line])
    return SceneUpdate(entities=[entity])
