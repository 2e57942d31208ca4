"""Shared-memory columns that a run writes and the recorder process reads: one file per run
in ``/dev/shm`` (the temporary directory where there is none), mapped by both processes.

The run side only stores numbers into preallocated arrays and then publishes the new count;
nothing is serialised, locked or sent on the cycle's path. The reader copies what lies below
the published counts (x86 and arm64 keep the stores of one thread in order for another
reader, which is all this needs). A column that fills up stops taking records and counts
what it refused; its capacity is the run's worst case, so that it does not happen.

Columns:

- ``cycles``: the Recorder's rows (:data:`hilctl.control.recorder.COLUMNS`): the Recorder
  writes them here directly;
- ``can``: every frame on the bus: run time, ID, payload (as an integer), length, direction;
- ``fbg``: every FBG frame the loop was given: run time, sequence, stamp, wavelengths.
"""

from __future__ import annotations

import contextlib
import mmap
import operator
import os
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: header[i]: how many records column i holds (published after they are written), then how
#: many each refused for lack of room.
CYCLES, CAN, FBG = 0, 1, 2
_HEADER = 8


#: One CAN record: run time (s), ID, payload (8 bytes, zero-padded), length, Tx (1) / Rx.
CAN_RECORD = struct.Struct("<dq8sqq")
CAN_DTYPE = np.dtype([("t", "<f8"), ("id", "<i8"), ("data", "S8"), ("len", "<i8"), ("tx", "<i8")])
#: One FBG record's head: run time (s), sequence, the frame's own stamp (ns); the
#: wavelengths follow (fibres × gratings doubles).
FBG_HEAD = struct.Struct("<dqq")

_DATA, _ID = operator.attrgetter("data"), operator.attrgetter("arbitration_id")
_WAVELENGTHS, _SEQUENCE = operator.attrgetter("wavelengths_nm"), operator.attrgetter("sequence")
_STAMP = operator.attrgetter("timestamp_ns")


@dataclass(frozen=True)
class Sizes:
    cycles: int
    columns: int
    can: int
    fbg: int
    fbg_values: int  # fibres × gratings

    def nbytes(self) -> int:
        return (
            8 * (_HEADER + self.cycles * self.columns)
            + self.can * CAN_RECORD.size
            + self.fbg * (FBG_HEAD.size + 8 * self.fbg_values)
        )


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
        self.header = np.ndarray((_HEADER,), np.int64, buffer=self._map)
        at = 8 * _HEADER
        self.cycles = np.ndarray((s.cycles, s.columns), np.float64, buffer=self._map, offset=at)
        at += 8 * s.cycles * s.columns
        self._can_at = at
        self.can = np.ndarray((s.can,), CAN_DTYPE, buffer=self._map, offset=at)
        at += s.can * CAN_RECORD.size
        self._fbg_at = at
        self._fbg_values = s.fbg_values
        self._fbg_size = FBG_HEAD.size + 8 * s.fbg_values
        fbg_dtype = np.dtype(
            [("t", "<f8"), ("seq", "<i8"), ("stamp", "<i8"), ("wl", "<f8", (s.fbg_values,))]
        )
        self.fbg = np.ndarray((s.fbg,), fbg_dtype, buffer=self._map, offset=at)
        if create:
            self.header[:] = 0
        self._n_can = self._n_fbg = 0

    # ------------------------------------------------------------------ the run's side
    def add_cycles(
        self,
        marks: list[tuple[float, int, int, int]],
        sent: list[Any],
        received: list[Any],
        frames: list[Any],
        n: int,
    ) -> None:
        """A batch of cycles' records, then the counts (cycles last: ``n``).

        ``sent``, ``received``: the python-can messages sent and received since the last
        batch; ``frames``: the FBG frames given. ``marks``, one per cycle: its run time and
        how many of each list had arrived by its end (any after the last mark belong to the
        last cycle). A frame is stored at the time of the cycle it arrived in (lockstep's
        frames of a tick share it), in order, sent before received within a cycle. A record
        a column cannot hold (full, or an FBG frame that is not the layout's shape or not
        doubles: a bad frame, which the loop counts as such) is refused and counted, never
        an exception in the loop's cycle.

        A column at a time, over the batch (C-level ``map`` and numpy), not a struct per
        record: in the loop's cycle every Python statement costs 2–3× what it costs warm,
        and a record per statement was ~10 % of a lockstep cycle."""
        if marks:
            mark = np.array(marks, dtype=np.float64).reshape(-1, 4)
            ends = mark[:, 1:].astype(np.int64)
            ends[-1] = len(sent), len(received), len(frames)
            per_cycle = np.diff(ends, axis=0, prepend=np.zeros((1, 3), np.int64))
            if sent or received:
                self._add_can(mark[:, 0], per_cycle, sent, received)
            if frames:
                self._add_fbg(np.repeat(mark[:, 0], per_cycle[:, 2]), frames)
        self._hdr[CYCLES] = n

    def _add_can(
        self, t: np.ndarray, per_cycle: np.ndarray, sent: list[Any], received: list[Any]
    ) -> None:
        msgs = sent + received
        n = len(msgs)
        datas = list(map(_DATA, msgs))
        lengths = np.fromiter(map(len, datas), np.int64, n)
        if (lengths == 8).all():
            data = np.frombuffer(b"".join(datas), "S8")
        else:  # zero-padded or cut to the record's 8 bytes (its length says how many count)
            data = np.array([bytes(d).ljust(8, b"\0")[:8] for d in datas], "S8")
        # Each frame's cycle (twice, +1 for received): the records' order, sent first.
        cycle = np.arange(len(t))
        key = np.concatenate(
            [np.repeat(2 * cycle, per_cycle[:, 0]), np.repeat(2 * cycle + 1, per_cycle[:, 1])]
        )
        order = np.argsort(key, kind="stable")
        i = self._n_can
        room = min(n, self.sizes.can - i)
        if room < n:
            self._hdr[_HEADER // 2 + CAN] += n - room
            order = order[:room]
        view = self.can[i : i + room]
        view["t"] = t[key[order] // 2]
        view["id"] = np.fromiter(map(_ID, msgs), np.int64, n)[order]
        view["data"] = data[order]
        view["len"] = lengths[order]
        view["tx"] = order < len(sent)
        self._n_can = self._hdr[CAN] = i + room

    def _add_fbg(self, t: np.ndarray, frames: list[Any]) -> None:
        wls = list(map(_WAVELENGTHS, frames))
        size = self._fbg_values
        good = [k for k, w in enumerate(wls) if w.dtype == np.float64 and w.size == size]
        i = self._n_fbg
        room = min(len(good), self.sizes.fbg - i)
        if len(frames) - room:
            self._hdr[_HEADER // 2 + FBG] += len(frames) - room
        if room == 0:
            return
        if room < len(frames):
            good = good[:room]
            frames, wls, t = [frames[k] for k in good], [wls[k] for k in good], t[good]
        view = self.fbg[i : i + room]
        view["t"] = t
        view["seq"] = np.fromiter(map(_SEQUENCE, frames), np.int64, room)
        view["stamp"] = np.fromiter(map(_STAMP, frames), np.int64, room)
        view["wl"] = np.stack(wls).reshape(room, size)
        self._n_fbg = self._hdr[FBG] = i + room

    # ------------------------------------------------------------------ either side
    def count(self, column: int) -> int:
        return int(self._hdr[column])

    def refused(self, column: int) -> int:
        return int(self._hdr[_HEADER // 2 + column])

    def close(self) -> None:
        """Unmap (the views over the map go first: a map with views cannot close)."""
        for name in [k for k, v in vars(self).items() if isinstance(v, np.ndarray | memoryview)]:
            if isinstance(v := getattr(self, name), memoryview):
                v.release()
            setattr(self, name, None)
        self._map.close()

    def unlink(self) -> None:
        """Remove the file; a process that has it mapped keeps its data."""
        Path(self.path).unlink(missing_ok=True)
