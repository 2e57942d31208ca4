"""How one run's columns become its ``run.mcap``: the file opened with its attachments and
metadata, each column drained into its topic's messages (:mod:`.topics`), the needle's path
and shape grown as the cycles come, the recorder's own notes at the end.

Runs in the recorder process (:mod:`.writer`); each message also goes to the live view
(:mod:`.live`) when there is one. orjson writes a NaN as null, which is what the topics'
JSON says of a value the run does not have.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from hilctl.control.recorder import COLUMNS
from hilctl.io.protocol import Codec
from hilctl.recording import topics
from hilctl.recording.live import Live
from hilctl.recording.process import RunStart
from hilctl.recording.rings import CYCLES, FBG, MARKS, RX, TX, Cursor, Rings

#: The longest a written message waits in the MCAP writer's open chunk (s).
FLUSH_S = 0.5
#: The most cycles (and their frames) one step of a drain writes: a few hundred kB of
#: messages, well within what :func:`room_left` keeps free.
DRAIN_CYCLES = 500


@dataclass
class RunFile:
    """A run's open file, and what its encoding keeps between two drains."""

    start: RunStart
    rings: Rings
    writer: Any
    channels: dict[str, Any]
    codec: Any
    context: Any  # the foxglove context: its channels close when it goes
    done: Cursor = field(default_factory=Cursor)
    shape_at_s: float = -math.inf
    flushed_at: float = 0.0
    # The tip's path, every PATH_STEP_MM of depth: the shape's points (z from the guide, u)
    # and /needle/path's arrays.
    path_z: list[float] = field(default_factory=list)
    path_u: list[float] = field(default_factory=list)
    path_depth: list[float] = field(default_factory=list)
    path_planned: list[float] = field(default_factory=list)
    path_true: list[float] = field(default_factory=list)
    path_at_s: float = -math.inf  # when /needle/path was last logged
    path_logged: int = 0  # ... with how many points
    last_t_s: float = 0.0  # the run time of the last cycle drained
    #: Per CAN ID: its DBC name, length, byte mask and compiled unpack (:func:`_decoder`).
    decoders: dict[int, tuple[str, int, int, Any]] = field(default_factory=dict)


def open_run(start: RunStart) -> RunFile:
    context = foxglove.Context()
    writer = foxglove.open_mcap(
        start.path,
        allow_overwrite=True,
        context=context,
        # LZ4 rather than zstd: less of this process's time, for somewhat larger files.
        writer_options=MCAPWriteOptions(
            chunk_size=topics.CHUNK_BYTES, compression=MCAPCompression.Lz4
        ),
    )
    for name, (media, data) in start.attachments.items():
        writer.attach(
            log_time=start.t0_ns, create_time=start.t0_ns, name=name, media_type=media, data=data
        )
    for name, values in start.metadata.items():
        writer.write_metadata(name, values)
    rings = Rings(start.sizes, path=start.rings_path)
    rings.unlink()  # mapped now: the file can go (the run has its own mapping)
    run = RunFile(start, rings, writer, topics.channels(context), _codec(), context)
    run.flushed_at = time.monotonic()
    return run


@functools.cache
def _codec() -> Any:
    """The shipped DBC's codec, built once per process (cantools parses the DBC and each
    message's layout is compiled); the recorder only reads its layouts."""
    return Codec.load(strict=False)


def log_message(run: RunFile, view: Live | None, topic: str, t_s: float, payload: Any) -> None:
    """One message (JSON bytes; a SceneUpdate on the shape's topic) to the file and the
    live view."""
    log_time = run.start.t0_ns + int(t_s * 1e9)
    run.channels[topic].log(payload, log_time=log_time)
    if view is not None:
        view.offer(topic, t_s, payload, log_time)


def _logger(run: RunFile, topic: str) -> Callable[[bytes, int, None], None]:
    """The channel's own log, ``log(json_bytes, log_time, None)``: foxglove-sdk's
    ``Channel.log`` less its wrapper, which asks the channel's encoding and the message's
    type at every call, a large part of a call made for every message of a run."""
    log: Callable[[bytes, int, None], None] = run.channels[topic].base.log
    return log


def drain(run: RunFile, view: Live | None) -> bool:
    """What was published since the last call, each column in order, at most
    :data:`DRAIN_CYCLES` cycles of it (so that the free space can be looked at between two
    steps: :func:`room_left`); whether more is left. (orjson writes a NaN as null, which
    is what the topics' JSON says of a value the run does not have.)"""
    rings, done = run.rings, run.done
    t0_ns, dumps = run.start.t0_ns, orjson.dumps
    published = rings.count(CYCLES)
    n = min(published, done.cycles + DRAIN_CYCLES)
    log = _logger(run, topics.CYCLE)
    for row in rings.cycles[done.cycles : n].tolist():
        t_s = row[0]
        payload = dumps(dict(zip(COLUMNS, row, strict=True)))
        log(payload, t0_ns + int(t_s * 1e9), None)
        if view is not None:
            view.offer(topics.CYCLE, t_s, payload, t0_ns + int(t_s * 1e9))
        if row[2] == row[2]:  # a tip estimate (not NaN): the cut path grows, the shape is drawn
            _grow_path(run, row)
            if t_s - run.shape_at_s >= topics.SHAPE_PERIOD_S:
                run.shape_at_s = t_s
                log_message(run, view, topics.SHAPE, t_s, _shape(run, t_s))  # every 50 ms: as is
            if t_s - run.path_at_s >= topics.PATH_PERIOD_S:
                run.path_at_s = t_s
                _log_path(run, view, t_s)
    if n > done.cycles:
        run.last_t_s = float(rings.cycles[n - 1, 0])
    done.cycles = n

    marks_before = done.marks
    can, block = rings.read(done, DRAIN_CYCLES)
    log = _logger(run, topics.CAN_FRAMES)
    # The payloads as 8 bytes each (numpy's S8 drops trailing zero bytes: read as bytes they
    # are padded again) and as the little-endian word the DBC's layout unpacks.
    payload8 = np.ascontiguousarray(can["data"]).view(np.uint8).reshape(-1, 8)
    words = payload8.view("<u8").ravel().tolist()
    decoders = run.decoders
    for t_s, frame_id, data, word, length, tx in zip(
        can["t"].tolist(), can["id"].tolist(), payload8.tolist(), words,
        can["len"].tolist(), can["tx"].tolist(), strict=True,
    ):  # fmt: skip
        known = decoders.get(frame_id) or _decoder(run, frame_id)
        name, need, mask, unpack = known
        signals = unpack(word & mask) if unpack is not None and length >= need else {}
        payload = dumps(
            {"t_s": t_s, "id": frame_id, "data": data[:length], "direction": "tx" if tx else "rx",
             "name": name, "signals": signals}
        )  # fmt: skip
        log(payload, t0_ns + int(t_s * 1e9), None)
        if view is not None:
            view.offer(topics.CAN_FRAMES, t_s, payload, t0_ns + int(t_s * 1e9))

    log = _logger(run, topics.FBG_FRAMES)
    fibres, gratings = run.start.fbg_shape
    wavelengths = block["wl"].reshape(len(block), fibres * gratings)
    for (t_s, seq, stamp), wl in zip(
        block[["t", "seq", "stamp"]].tolist(), wavelengths, strict=True
    ):
        payload = dumps(
            {"t_s": t_s, "sequence": seq, "timestamp_ns": stamp, "fibres": fibres,
             "gratings": gratings, "wavelengths_nm": wl},
            option=orjson.OPT_SERIALIZE_NUMPY,
        )  # fmt: skip
        log(payload, t0_ns + int(t_s * 1e9), None)
        if view is not None:
            view.offer(topics.FBG_FRAMES, t_s, payload, t0_ns + int(t_s * 1e9))
    now = time.monotonic()
    if now - run.flushed_at >= FLUSH_S:
        run.writer.flush()
        run.flushed_at = now
    return n < published or rings.count(MARKS) > marks_before + DRAIN_CYCLES


def _decoder(run: RunFile, frame_id: int) -> tuple[str, int, int, Any]:
    """A CAN ID's DBC name ("" if none), its length, the mask of its bytes in the payload
    word and its compiled unpack of them (cantools' values; None if the DBC has no such
    frame), looked up once. A frame shorter than its length has no signals."""
    spec = run.codec.spec_of(frame_id)
    length = spec.message.length if spec is not None else 0
    known: tuple[str, int, int, Any] = (
        ("", 0, 0, None)
        if spec is None
        else (spec.message.name, length, (1 << 8 * length) - 1, spec.packer.unpack)
    )
    run.decoders[frame_id] = known
    return known


#: Where a cycle's row holds what the path takes.
_DEPTH, _TIP, _TRUE, _PLANNED = (
    COLUMNS.index(name) for name in ("depth_mm", "tip_estimate_mm", "tip_true_mm", "tip_planned_mm")
)


def _grow_path(run: RunFile, row: list[float]) -> None:
    """The measured cut path (the tip where it passed each depth), every PATH_STEP_MM,
    with the plan's and the truth's tip there."""
    depth_mm = row[_DEPTH]
    z = run.start.guide_to_tissue_mm + depth_mm
    if not run.path_z or z >= run.path_z[-1] + topics.PATH_STEP_MM:
        run.path_z.append(z)
        run.path_u.append(row[_TIP])
        run.path_depth.append(depth_mm)
        run.path_planned.append(row[_PLANNED])
        run.path_true.append(row[_TRUE])


def _log_path(run: RunFile, view: Live | None, t_s: float) -> None:
    """/needle/path: the path so far (orjson writes a NaN, a truth a real run lacks, as
    null)."""
    payload = orjson.dumps(
        {"t_s": t_s, "depth_mm": run.path_depth, "tip_estimate_mm": run.path_u,
         "tip_planned_mm": run.path_planned, "tip_true_mm": run.path_true}
    )  # fmt: skip
    log_message(run, view, topics.PATH, t_s, payload)
    run.path_logged = len(run.path_depth)


def _shape(run: RunFile, t_s: float) -> Any:
    """The estimated needle: from the guide (z = 0) straight to the tissue, then along the
    measured cut path to the tip, as a SceneUpdate line strip (x: along the insertion, y:
    the deflection, mm drawn as mm)."""
    l0 = run.start.guide_to_tissue_mm
    points = [(0.0, 0.0), (l0, 0.0), *zip(run.path_z, run.path_u, strict=True)]
    return topics.scene_update(points, run.start.t0_ns + int(t_s * 1e9))


def finish(run: RunFile, view: Live | None) -> tuple[bool, str]:
    """The file's last messages (the path's last points, the recorder's own notes) and its
    close (the summary and footer written): (whole, and why not)."""
    note = ""
    try:
        if len(run.path_depth) > run.path_logged:  # the path's last points, at the last cycle
            _log_path(run, view, run.last_t_s)
        t_s = run.last_t_s  # the recorder's own notes, at the run's end
        for column, name in ((TX, "can tx"), (RX, "can rx"), (FBG, "fbg")):
            refused = run.rings.refused(column)
            if refused:
                full = {"t_s": t_s, "event": "recording_full", "column": name, "refused": refused}
                log_message(run, view, topics.EVENTS, t_s, orjson.dumps(full))
        if malformed := run.rings.malformed():
            said = {"t_s": t_s, "event": "fbg_frames_without_wavelengths", "count": malformed}
            log_message(run, view, topics.EVENTS, t_s, orjson.dumps(said))
        run.writer.close()
        Path(run.start.path).touch()  # its mtime: when it was complete
    except Exception as err:  # a write that failed: the file has no summary
        note = f"the file could not be closed whole: {err}"
    finally:
        run.rings.close()
    return not note, note


def room_left(run: RunFile, below_bytes: int | None = None) -> str:
    """Why nothing more can be written for lack of room ("" while there is room): the free
    space where the file is below ``below_bytes`` (the run's ``stop_below_bytes``)."""
    below = run.start.stop_below_bytes if below_bytes is None else below_bytes
    if run.start.stop_below_bytes <= 0:
        return ""
    where = Path(run.start.path).parent
    try:
        st = os.statvfs(where)
    except OSError:
        return ""
    free = st.f_bavail * st.f_frsize
    if free >= below:
        return ""
    return (
        f"disk full: {free / 1e6:.1f} MB free in {where}; the recording was closed at "
        f"{run.last_t_s:.2f} s of the run"
    )
