"""The recorder process: it reads each recorded run's shared columns (:mod:`.rings`) and
writes them into the run's ``run.mcap`` through foxglove-sdk, and, when the daemon has a
``[live]`` section enabled, to the Foxglove WebSocket server it hosts, decimated.

It runs apart from the control loop (its own process, so its JSON encoding never holds the
loop's GIL) and takes its orders on a pipe: ``("start", RunStart)``, ``("event", run, t_s,
name, fields)``, ``("end", run)``, ``("sync",)`` (answered ``("synced",)`` once every order
before it is carried out: every run ended before it has its file finished), ``("stop",)``.
When the pipe closes (its owner is gone, even by SIGKILL) it writes what the columns still
hold, closes every file and exits. MCAP chunks are flushed at least every :data:`FLUSH_S`,
so that a recorder killed outright loses at most that last chunk and leaves a file that a
streaming reader opens.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from hilctl.control.recorder import COLUMNS
from hilctl.recording import topics
from hilctl.recording.rings import CYCLES, FBG, RX, TX, Cursor, Rings, Sizes

#: How often the columns are read (s).
POLL_S = 0.02
#: The longest a written message waits in the MCAP writer's open chunk (s).
FLUSH_S = 0.5
#: The live view's queue of messages per channel waiting for the server's thread.
LIVE_QUEUE = 512


@dataclass(frozen=True)
class RunStart:
    run: str  # the run's label (its directory's name)
    path: str  # where run.mcap goes
    rings_path: str
    sizes: Sizes
    fbg_shape: tuple[int, int]
    guide_to_tissue_mm: float
    t0_ns: int  # wall-clock time of the run's t = 0 (the messages' log times)
    attachments: dict[str, tuple[str, bytes]]  # name → (media type, data)
    metadata: dict[str, dict[str, str]]


@dataclass
class _Run:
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


class Live:
    """The WebSocket server's side: the same topics at ``rate_hz`` per topic, handed over
    through a bounded queue that drops when full to the thread that logs them, so that a
    slow or vanished viewer only ever costs this process a dropped message."""

    def __init__(self, host: str, port: int, rate_hz: float) -> None:
        import threading

        import foxglove

        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name="hilctl", host=host, port=port, context=self.context
        )
        self.port = self.server.port
        self.period_s = 1.0 / rate_hz
        self.channels = topics.channels(self.context)
        self._last: dict[str, float] = {}
        self.queue: deque[tuple[str, Any, int]] = deque()
        self.dropped = 0
        self._wake = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    def offer(self, topic: str, t_s: float, payload: Any, log_time: int) -> None:
        """Pass a message on if ``topic`` has had none for a period (wall clock: a lockstep
        run goes faster than real time, a viewer does not). Events always pass."""
        now = time.monotonic()
        if now - self._last.get(topic, -math.inf) < self.period_s and topic != topics.EVENTS:
            return
        self._last[topic] = now
        if len(self.queue) >= LIVE_QUEUE:
            self.dropped += 1
            return
        self.queue.append((topic, payload, log_time))
        self._wake.set()

    def new_run(self) -> None:
        self._last.clear()

    def _run(self) -> None:
        while not self._stop:
            self._wake.wait(0.1)
            self._wake.clear()
            while self.queue:
                topic, payload, log_time = self.queue.popleft()
                self.channels[topic].log(payload, log_time=log_time)

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=2.0)
        self.server.stop()


def serve(conn: Connection, live: dict[str, Any] | None) -> None:
    """The process's main loop (see the module doc)."""
    view = Live(**live) if live else None
    if view is not None:
        conn.send(("live", view.port))
    runs: dict[str, _Run] = {}
    try:
        while True:
            closed = False
            try:
                while conn.poll(POLL_S if not runs else 0):
                    message = conn.recv()
                    if message[0] == "stop":
                        closed = True
                        break
                    if message[0] == "sync":
                        conn.send(("synced",))
                        continue
                    _handle(message, runs, view)
            except (EOFError, OSError):
                closed = True  # the owner is gone: finish what there is
            for name, run in list(runs.items()):
                try:
                    _drain(run, view)
                except Exception as err:  # a bug here must not take the other runs along
                    print(f"hilctl recorder: {run.start.path}: {err!r}", file=sys.stderr)
                    _finish(runs.pop(name), view)
            if closed:
                break
            if runs:
                time.sleep(POLL_S)
    finally:
        for name in list(runs):
            _finish(runs.pop(name), view)
        if view is not None:
            view.close()


def _handle(message: tuple[Any, ...], runs: dict[str, _Run], view: Live | None) -> None:
    kind = message[0]
    if kind == "start":
        start: RunStart = message[1]
        runs[start.run] = _open(start)
        if view is not None:
            view.new_run()
    elif kind == "event" and message[1] in runs:
        _, name, t_s, event, fields = message
        run = runs[name]
        payload = orjson.dumps({"t_s": t_s, "event": event, **fields}, default=str)
        _log(run, view, topics.EVENTS, t_s, payload)
    elif kind == "end" and message[1] in runs:
        run = runs.pop(message[1])
        _drain(run, view)
        _finish(run, view)


def _open(start: RunStart) -> _Run:
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    context = foxglove.Context()
    writer = foxglove.open_mcap(
        start.path,
        allow_overwrite=True,
        context=context,
        # LZ4: 40 % less of this process's time than zstd, for files ~1.6× the size.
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
    run = _Run(start, rings, writer, topics.channels(context), _codec(), context)
    run.flushed_at = time.monotonic()
    return run


@functools.cache
def _codec() -> Any:
    """The shipped DBC's codec, built once per process (~22 ms: cantools parses the DBC,
    each message's layout is compiled); the recorder only reads its layouts."""
    from hilctl.io.protocol import Codec

    return Codec.load(strict=False)


def _log(run: _Run, view: Live | None, topic: str, t_s: float, payload: Any) -> None:
    """One message (JSON bytes; a SceneUpdate on the shape's topic) to the file and the
    live view."""
    log_time = run.start.t0_ns + int(t_s * 1e9)
    run.channels[topic].log(payload, log_time=log_time)
    if view is not None:
        view.offer(topic, t_s, payload, log_time)


def _logger(run: _Run, topic: str) -> Callable[[bytes, int, None], None]:
    """The channel's own log, ``log(json_bytes, log_time, None)``: foxglove-sdk's
    ``Channel.log`` less its wrapper, which asks the channel's encoding and the message's
    type at every call (~0.3 of a 0.7 µs call, ~100 000 calls an 80 mm run)."""
    log: Callable[[bytes, int, None], None] = run.channels[topic].base.log
    return log


def _drain(run: _Run, view: Live | None) -> None:
    """Everything published since the last call, each column in order. (orjson writes a
    NaN as null, which is what the topics' JSON says of a value the run does not have.)"""
    rings, done = run.rings, run.done
    t0_ns, dumps = run.start.t0_ns, orjson.dumps
    n = rings.count(CYCLES)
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
                _log(run, view, topics.SHAPE, t_s, _shape(run, t_s))  # every 50 ms: as is
            if t_s - run.path_at_s >= topics.PATH_PERIOD_S:
                run.path_at_s = t_s
                _log_path(run, view, t_s)
    if n > done.cycles:
        run.last_t_s = float(rings.cycles[n - 1, 0])
    done.cycles = n

    can, block = rings.read(done)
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


def _decoder(run: _Run, frame_id: int) -> tuple[str, int, int, Any]:
    """A CAN ID's DBC name ("" if none), its length, the mask of its bytes in the payload
    word and its compiled unpack of them (cantools' values; None if the DBC has no such
    frame), looked up once. A frame shorter than its length has no signals."""
    entry = run.codec._by_id.get(frame_id)
    known: tuple[str, int, int, Any] = (
        ("", 0, 0, None)
        if entry is None
        else (entry.message.name, entry.length, (1 << 8 * entry.length) - 1, entry.packer.unpack)
    )
    run.decoders[frame_id] = known
    return known


#: Where a cycle's row holds what the path takes.
_DEPTH, _TIP, _TRUE, _PLANNED = (
    COLUMNS.index(name) for name in ("depth_mm", "tip_estimate_mm", "tip_true_mm", "tip_planned_mm")
)


def _grow_path(run: _Run, row: list[float]) -> None:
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


def _log_path(run: _Run, view: Live | None, t_s: float) -> None:
    """/needle/path: the path so far (orjson writes a NaN, a truth a real run lacks, as
    null)."""
    payload = orjson.dumps(
        {"t_s": t_s, "depth_mm": run.path_depth, "tip_estimate_mm": run.path_u,
         "tip_planned_mm": run.path_planned, "tip_true_mm": run.path_true}
    )  # fmt: skip
    _log(run, view, topics.PATH, t_s, payload)
    run.path_logged = len(run.path_depth)


def _shape(run: _Run, t_s: float) -> Any:
    """The estimated needle: from the guide (z = 0) straight to the tissue, then along the
    measured cut path to the tip, as a SceneUpdate line strip (x: along the insertion, y:
    the deflection, mm drawn as mm)."""
    l0 = run.start.guide_to_tissue_mm
    points = [(0.0, 0.0), (l0, 0.0), *zip(run.path_z, run.path_u, strict=True)]
    return topics.scene_update(points, run.start.t0_ns + int(t_s * 1e9))


def _finish(run: _Run, view: Live | None) -> None:
    if len(run.path_depth) > run.path_logged:  # the path's last points, at the last cycle
        _log_path(run, view, run.last_t_s)
    t_s = run.last_t_s  # the recorder's own notes, at the run's end
    for column, name in ((TX, "can tx"), (RX, "can rx"), (FBG, "fbg")):
        refused = run.rings.refused(column)
        if refused:
            full = {"t_s": t_s, "event": "recording_full", "column": name, "refused": refused}
            _log(run, view, topics.EVENTS, t_s, orjson.dumps(full))
    if malformed := run.rings.malformed():
        said = {"t_s": t_s, "event": "fbg_frames_without_wavelengths", "count": malformed}
        _log(run, view, topics.EVENTS, t_s, orjson.dumps(said))
    run.writer.close()
    run.rings.close()
    Path(run.start.path).touch()  # its mtime: when it was complete


def main(argv: list[str] | None = None) -> int:
    """``python -m hilctl.recording FD [LIVE_JSON]``: serve the connection on FD."""
    import json
    import signal

    args = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the owner stops it, through the pipe
    # Never a real-time process, whatever its owner is (a SCHED_FIFO parent's child
    # inherits it, and would starve the loop and the end effector while it encodes), and
    # below every other: SCHED_IDLE runs only on a core no one else wants (nice 10 still
    # took ~10 % of a core it shared with the run). Its columns hold the whole run, so a
    # recorder that waits loses nothing; the live view waits with it.
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    np.seterr(all="ignore")
    conn = Connection(int(args[0]))
    live = json.loads(args[1]) if len(args) > 1 else None
    try:
        serve(conn, live)
    except (OSError, RuntimeError) as err:  # the live view's port taken (foxglove raises
        # RuntimeError for that), say: one line, and the owner is told
        print(f"hilctl recorder: {err}", file=sys.stderr)
        with contextlib.suppress(OSError):
            conn.send(("error", str(err)))
        return 1
    return 0
