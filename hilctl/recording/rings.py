"""Shared-memory columns that a run writes and the recorder process reads: one file per run
in ``/dev/shm`` (the temporary directory where there is none), mapped by both processes.

The run side only copies bytes into preallocated columns and then publishes the new counts;
nothing is serialised, locked or sent on the cycle's path. The reader copies what lies below
the published counts (x86 and arm64 keep the stores of one thread in order for another
reader, which is all this needs). A column that fills up stops taking records and counts
what it refused; its capacity is the run's worst case, so that it does not happen.

Columns, each a plain array of one type (so that the run fills it with one copy of bytes
that comprehensions, ``bytes.join`` and ``struct`` made, not numpy's indexing):

- ``cycles``: the Recorder's rows (:data:`hilctl.control.recorder.COLUMNS`): the Recorder
  writes them here directly;
- ``marks``: one per cycle: its run time, and how many frames each of ``tx``, ``rx`` and
  ``fbg`` had been given by its end (the frames of a cycle lie between its mark and the
  one before; :meth:`Rings.read` gives each frame its cycle's time);
- ``tx``, ``rx``: every frame hilctl sent, and received: ID, payload (8 bytes,
  zero-padded), length;
- ``fbg``: every FBG frame the loop was given: sequence, stamp, wavelengths (NaN where the
  frame's were not the layout's doubles).
"""

from __future__ import annotations

import contextlib
import mmap
import operator
import os
import struct
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: header[i]: how many records column i holds (published after they are written); at
#: _REFUSED + i, how many it refused for lack of room.
CYCLES, MARKS, TX, RX, FBG = 0, 1, 2, 3, 4
_REFUSED = 8
#: header[MALFORMED]: the FBG frames kept without their wavelengths (not the layout's doubles).
MALFORMED = 15
_HEADER = 16
#: The records :meth:`Rings.read` gives.
CAN_DTYPE = np.dtype([("t", "<f8"), ("id", "<i8"), ("data", "S8"), ("len", "<i8"), ("tx", "<i8")])

_WAVELENGTHS, _SEQUENCE = operator.attrgetter("wavelengths_nm"), operator.attrgetter("sequence")
_STAMP = operator.attrgetter("timestamp_ns")
_FIRST, _SECOND, _THIRD = operator.itemgetter(0), operator.itemgetter(1), operator.itemgetter(2)
_FLOAT64 = np.dtype(np.float64)


class TakenFrames:
    """CAN frames as they pass, by column: their IDs, their payloads end to end and their
    lengths. The lockstep buses fill it inline in their ``send`` (three appends, no call),
    so that no python-can frame is held for a batch: a run that keeps ~600 frame objects
    alive for 128 cycles runs ~5 % slower than one that lets them go (the frames and their
    payloads no longer fit the caches). :meth:`take` does the same for a frame from
    anywhere else (a trace's: ``Recording.can``); the buses' copy of it is the one inlined
    on purpose (through a call, the taps cost what letting the frames go saved)."""

    __slots__ = ("data", "ids", "lens")

    def __init__(self) -> None:
        self.ids: list[int] = []
        self.data = bytearray()
        self.lens: list[int] = []

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, msg: Any) -> None:
        data = msg.data
        try:
            self.data += data
        except TypeError:
            data = self.add_odd(data)
        self.ids.append(msg.arbitration_id)
        self.lens.append(len(data))

    def add_odd(self, data: Any) -> bytes:
        """A payload that is no byte buffer (a list of ints, None: set by hand on a frame,
        never by python-can): its bytes if it has them, else none, so that a recording never
        raises into the run that sends the frame. Returns what was taken."""
        try:
            payload = bytes(data)
        except (TypeError, ValueError):
            payload = b""
        self.data += payload
        return payload

    def clear(self) -> None:
        self.ids.clear()
        self.lens.clear()
        del self.data[:]

    def payloads(self) -> list[bytes]:
        """Each frame's payload (the slow path: some frame is not 8 bytes)."""
        out, at = [], 0
        for n in self.lens:
            out.append(bytes(self.data[at : at + n]))
            at += n
        return out


@dataclass(frozen=True)
class Sizes:
    cycles: int
    columns: int
    can: int  # frames of each direction
    fbg: int
    fbg_values: int  # fibres × gratings

    @property
    def marks(self) -> int:
        return self.cycles + 2  # and the frames after the last cycle (Recording.close)

    def nbytes(self) -> int:
        return (
            8 * (_HEADER + self.cycles * self.columns + 4 * self.marks)
            + 2 * self.can * (8 + 8 + 1)
            + self.fbg * (8 + 8 + 8 * self.fbg_values)
        )


@dataclass
class Cursor:
    """What a reader has read of each column."""

    marks: int = 0
    tx: int = 0
    rx: int = 0
    fbg: int = 0
    cycles: int = 0


@dataclass
class _Column:
    """Where one frame column's arrays lie in the file (byte offsets) and their views."""

    at: dict[str, int] = field(default_factory=dict)
    view: dict[str, np.ndarray] = field(default_factory=dict)


class Rings:
    """The arrays of one run over one shared file (``path`` None: create a new one)."""

    def __init__(self, sizes: Sizes, path: str | None = None) -> None:
        self.sizes = sizes
        create = path is None
        if path is None:
            where = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
            fd, path = tempfile.mkstemp(prefix="hilctl-recording-", dir=where)
            os.ftruncate(fd, sizes.nbytes())
            # Its pages allocated now, and mapped below: the run does not take a page fault
            # in its cycle for each new 4 KiB of records (~1 300 in a lockstep insertion).
            with contextlib.suppress(OSError):
                os.posix_fallocate(fd, 0, sizes.nbytes())
        else:
            fd = os.open(path, os.O_RDWR)
        try:
            self._map = mmap.mmap(
                fd, sizes.nbytes(), flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
            )
        finally:
            os.close(fd)
        self.path = path
        s = sizes
        self._hdr = memoryview(self._map)[: 8 * _HEADER].cast("q")  # counts: one store each
        at = 8 * _HEADER
        self.cycles = np.ndarray((s.cycles, s.columns), np.float64, buffer=self._map, offset=at)
        at += 8 * s.cycles * s.columns
        self.marks = np.ndarray((s.marks, 4), np.float64, buffer=self._map, offset=at)
        at += 8 * 4 * s.marks
        self._columns: dict[int, _Column] = {}
        for column, parts in (
            (TX, (("id", "<i8", 8, ()), ("data", "S8", 8, ()), ("len", "u1", 1, ()))),
            (RX, (("id", "<i8", 8, ()), ("data", "S8", 8, ()), ("len", "u1", 1, ()))),
            (FBG, (("seq", "<i8", 8, ()), ("stamp", "<i8", 8, ()),
                   ("wl", "<f8", 8 * s.fbg_values, (s.fbg_values,)))),
        ):  # fmt: skip
            n = s.fbg if column == FBG else s.can
            col = self._columns[column] = _Column()
            for name, dtype, size, shape in parts:
                col.at[name] = at
                col.view[name] = np.ndarray((n, *shape), dtype, buffer=self._map, offset=at)
                at += n * size
        if create:
            self._map[: 8 * _HEADER] = bytes(8 * _HEADER)
        self._capacity = {MARKS: s.marks, TX: s.can, RX: s.can, FBG: s.fbg}
        self._n = [0] * _HEADER  # the run's side: what each column holds
        self._given = [0] * _HEADER  # ... and how many frames it was given (held or refused)

    # ------------------------------------------------------------------ the run's side
    def add_cycles(
        self,
        times: Sequence[float] | np.ndarray,
        marks: Sequence[int],
        sent: list[Any] | TakenFrames,
        received: list[Any] | TakenFrames,
        frames: list[Any],
        n: int,
    ) -> None:
        """A batch of cycles' records, then the counts (cycles last: ``n``).

        ``sent``, ``received``: the CAN frames sent and received since the last batch, as
        python-can messages or as :class:`TakenFrames`; ``frames``: the FBG frames given.
        ``times``, one per cycle: its run time; ``marks``, three per cycle (one flat list of
        ints): how many of each list had arrived by its end (any after the last mark belong
        to the last cycle). A record a column cannot hold (it is full) is refused and
        counted, an FBG frame whose wavelengths are not the layout's doubles (a bad frame,
        which the loop counts as such) kept without them and counted: never an exception
        in the loop's cycle.

        A column at a time, over the batch, with comprehensions, ``bytes.join`` and
        ``struct`` into the map (in the loop's cycle, with cold caches, every Python
        statement costs several times what it costs warm); the marks as one ``struct`` of
        their counts, put in place with three slice assignments."""
        k = min(len(times), len(marks) // 3)
        if k:
            base = self._given[TX], self._given[RX], self._given[FBG]
            self._add_can(TX, sent)
            self._add_can(RX, received)
            self._add_fbg(frames)
            i, room = self._room(MARKS, k)
            if room:
                counts = struct.pack(f"<{3 * room}q", *marks[: 3 * room])
                rows = self.marks[i : i + room]
                rows[:, 0] = times[:room]
                rows[:, 1:] = np.frombuffer(counts, np.int64).reshape(room, 3)
                rows[:, 1:] += base
                if room == k:  # the frames after the last mark are its cycle's
                    rows[-1, 1:] = self._given[TX], self._given[RX], self._given[FBG]
                self._n[MARKS] = self._hdr[MARKS] = i + room
        self._hdr[CYCLES] = n

    def _room(self, column: int, k: int) -> tuple[int, int]:
        """Where ``k`` new records of the column go, and how many of them it has room for
        (the rest refused and counted)."""
        i = self._n[column]
        room = max(0, min(k, self._capacity[column] - i))
        if room < k:
            self._hdr[_REFUSED + column] += k - room
        return i, room

    def _add_can(self, column: int, msgs: list[Any] | TakenFrames) -> None:
        self._given[column] += len(msgs)
        i, room = self._room(column, len(msgs))
        if not room:
            return
        frame_ids: list[int] | Any
        if isinstance(msgs, TakenFrames):  # taken as they passed: columns already
            frame_ids, lens = msgs.ids[:room], msgs.lens[:room]
            whole = len(msgs.data) == 8 * len(msgs) and lens.count(8) == room
            blob: bytes | bytearray = msgs.data[: 8 * room] if whole else b""
            datas: list[Any] = [] if whole else msgs.payloads()[:room]
        else:
            if room < len(msgs):
                msgs = msgs[:room]
            # Comprehensions, not map(attrgetter): python 3.11 specialises their attribute
            # loads (a can.Message has slots), at half the cost.
            frame_ids = [m.arbitration_id for m in msgs]
            datas = [m.data for m in msgs]
            blob = b"".join(datas)
            try:
                whole = len(blob) == 8 * room and bytes(map(len, datas)).count(8) == room
            except ValueError:  # a payload of over 255 bytes (not CAN's)
                whole = False
        if whole:
            lengths = bytes([8]) * room
        else:
            # zero-padded or cut to the record's 8 bytes (its length says how many count)
            blob = b"".join(bytes(d[:8]).ljust(8, b"\0") for d in datas)
            lengths = bytes(min(len(d), 255) for d in datas)
        at = self._columns[column].at
        ids = struct.pack(f"<{room}q", *frame_ids)
        self._map[at["id"] + 8 * i : at["id"] + 8 * (i + room)] = ids
        self._map[at["data"] + 8 * i : at["data"] + 8 * (i + room)] = blob
        self._map[at["len"] + i : at["len"] + i + room] = lengths
        self._n[column] = self._hdr[column] = i + room

    def _add_fbg(self, frames: list[Any]) -> None:
        self._given[FBG] += len(frames)
        i, room = self._room(FBG, len(frames))
        if not room:
            return
        if room < len(frames):
            frames = frames[:room]
        size = self.sizes.fbg_values
        try:  # WavelengthFrames (NamedTuples): their three columns by index, in C
            # (not ``zip(*frames)``: its iterator a frame, 512 objects the garbage collector
            # tracks, set off a collection every lockstep batch)
            seqs = tuple(map(_FIRST, frames))
            stamps = tuple(map(_SECOND, frames))
            wls = tuple(map(_THIRD, frames))
        except (TypeError, IndexError, KeyError):
            seqs = tuple(map(_SEQUENCE, frames))
            stamps = tuple(map(_STAMP, frames))
            wls = tuple(map(_WAVELENGTHS, frames))
        try:  # every frame the layout's doubles, in order in memory: one join
            good = {w.dtype for w in wls} == {_FLOAT64} and {w.size for w in wls} == {size}
            blob = b"".join(wls) if good else b""
        except (AttributeError, TypeError, BufferError):
            blob = b""
        if len(blob) != 8 * size * room:
            blob = b"".join(map(self._wavelength_bytes, wls))
        at = self._columns[FBG].at
        self._map[at["seq"] + 8 * i : at["seq"] + 8 * (i + room)] = struct.pack(f"<{room}q", *seqs)
        self._map[at["stamp"] + 8 * i : at["stamp"] + 8 * (i + room)] = struct.pack(
            f"<{room}q", *stamps
        )
        self._map[at["wl"] + 8 * size * i : at["wl"] + 8 * size * (i + room)] = blob
        self._n[FBG] = self._hdr[FBG] = i + room

    def _wavelength_bytes(self, wavelengths: Any) -> bytes:
        size = self.sizes.fbg_values
        # An array first: numpy reads ``dtype == None`` as float64 (a list of floats passed
        # the check, and its missing ``.size`` stopped the recording).
        if (
            isinstance(wavelengths, np.ndarray)
            and wavelengths.dtype == _FLOAT64
            and wavelengths.size == size
        ):
            return np.ascontiguousarray(wavelengths).tobytes()
        self._hdr[MALFORMED] += 1
        return np.full(size, np.nan).tobytes()

    # ------------------------------------------------------------------ the reader's side
    def read(self, cursor: Cursor, most: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The CAN and FBG records published since ``cursor`` (which moves on), each at its
        cycle's time: CAN (:data:`CAN_DTYPE`) in order, what hilctl sent in a cycle before
        what it received; FBG as ``(t, seq, stamp, wl)``. ``most`` > 0: the records of at
        most that many marks (cycles)."""
        m = self.count(MARKS)
        if most > 0:
            m = min(m, cursor.marks + most)
        marks = np.array(self.marks[cursor.marks : m])
        cursor.marks = m
        t = marks[:, 0]
        parts, keys = [], []
        for column, k, tx in ((TX, 1, 1), (RX, 2, 0)):
            first, ends = self._span(cursor, column, marks[:, k])
            last = int(ends[-1]) if len(ends) else first
            idx = np.arange(first, last)
            cycle = np.searchsorted(ends, idx, "right")
            view = self._columns[column].view
            part = np.empty(len(idx), CAN_DTYPE)
            part["t"] = t[cycle]
            part["id"] = view["id"][first:last]
            part["data"] = view["data"][first:last]
            part["len"] = view["len"][first:last]
            part["tx"] = tx
            parts.append(part)
            keys.append(2 * cycle + 1 - tx)
        can = np.concatenate(parts)
        can = can[np.argsort(np.concatenate(keys), kind="stable")]
        first, ends = self._span(cursor, FBG, marks[:, 3])
        last = int(ends[-1]) if len(ends) else first
        view = self._columns[FBG].view
        fbg_dtype = np.dtype(
            [("t", "<f8"), ("seq", "<i8"), ("stamp", "<i8"),
             ("wl", "<f8", (self.sizes.fbg_values,))]
        )  # fmt: skip
        fbg = np.empty(last - first, fbg_dtype)
        fbg["t"] = t[np.searchsorted(ends, np.arange(first, last), "right")]
        for name in ("seq", "stamp", "wl"):
            fbg[name] = view[name][first:last]
        return can, fbg

    def _span(self, cursor: Cursor, column: int, ends: np.ndarray) -> tuple[int, np.ndarray]:
        """The column's records to read: from the cursor to the last mark's end (no further
        than the column holds: a full one refused the rest); the marks' ends so clamped."""
        name = {TX: "tx", RX: "rx", FBG: "fbg"}[column]
        first = getattr(cursor, name)
        ends = np.minimum(ends.astype(np.int64), self.count(column))
        setattr(cursor, name, int(ends[-1]) if len(ends) else first)
        return first, ends

    # ------------------------------------------------------------------ either side
    def count(self, column: int) -> int:
        return int(self._hdr[column])

    def refused(self, column: int) -> int:
        return int(self._hdr[_REFUSED + column])

    def malformed(self) -> int:
        return int(self._hdr[MALFORMED])

    def close(self) -> None:
        """Unmap (the views over the map go first: a map with views cannot close)."""
        for col in self._columns.values():
            col.view.clear()
        for name in [k for k, v in vars(self).items() if isinstance(v, np.ndarray | memoryview)]:
            if isinstance(v := getattr(self, name), memoryview):
                v.release()
            setattr(self, name, None)
        self._map.close()

    def unlink(self) -> None:
        """Remove the file; a process that has it mapped keeps its data."""
        Path(self.path).unlink(missing_ok=True)
