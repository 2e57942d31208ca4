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
    def add_cycle(
        self, t_s: float, sent: list[Any], received: list[Any], frames: list[Any], n: int
    ) -> None:
        """One cycle's records (the run's path, every cycle): the python-can messages sent
        and received and the FBG frames given since the last cycle, all at ``t_s`` (one
        tick: lockstep's frames of a tick share it), sent before received, then the counts,
        cycles last (``n``). A record a column cannot hold (full, or an FBG frame that is
        not the layout's shape or not doubles: a bad frame, which the loop counts as such)
        is refused and counted, never an exception in the loop's cycle."""
        hdr, buf = self._hdr, self._map
        if sent or received:
            pack, at, size = CAN_RECORD.pack_into, self._can_at, CAN_RECORD.size
            i, room = self._n_can, self.sizes.can
            for msgs, tx in ((sent, True), (received, False)):
                for m in msgs:
                    if i >= room:
                        hdr[_HEADER // 2 + CAN] += 1
                        continue
                    data = m.data
                    pack(buf, at + i * size, t_s, m.arbitration_id, data, len(data), tx)
                    i += 1
            self._n_can = hdr[CAN] = i
        if frames:
            i, size = self._n_fbg, self._fbg_size
            for f in frames:
                wl = f.wavelengths_nm
                if i >= self.sizes.fbg or wl.dtype != np.float64 or wl.size != self._fbg_values:
                    hdr[_HEADER // 2 + FBG] += 1
                    continue
                at = self._fbg_at + i * size
                FBG_HEAD.pack_into(buf, at, t_s, f.sequence, f.timestamp_ns)
                buf[at + FBG_HEAD.size : at + size] = wl.tobytes()
                i += 1
            self._n_fbg = hdr[FBG] = i
        hdr[CYCLES] = n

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
