"""The disk a session's runs need (``[output]``): a run starts only with ``min_free_mb`` free
where it writes, a running one stops safely when the free space falls under it (its
:class:`DiskWatch` observer), and the session holds ``reserve_mb`` back (a
:class:`Reserve` file in its directory), given up at such a stop so that the run's last
files (cycles.csv, meta.json, INCOMPLETE, the end of run.mcap) fit. A full disk never ends
in a traceback, a run that goes on writing nothing, or a file that says ``running``.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from hilctl.config.models import OutputConfig
from hilctl.control.observer import CycleObserver
from hilctl.errors import DiskFullError

#: How often (cycles) a running insertion asks how much room is left: a statvfs call, a few
#: microseconds; at 1 kHz a tenth of a second, less than a run writes of its margin.
WATCH_CYCLES = 100


def free_bytes(path: Path) -> int:
    """The space free to this process where ``path`` is (its nearest existing ancestor)."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def check_room(path: Path, output: OutputConfig) -> None:
    """DiskFullError (one line) unless ``[output] min_free_mb`` is free where ``path`` is."""
    free = free_bytes(path)
    if free < output.min_free_mb * 1e6:
        raise DiskFullError(
            f"disk full: {free / 1e6:.1f} MB free in {path}, under output.min_free_mb = "
            f"{output.min_free_mb:g} MB (make room, or lower [output] min_free_mb)"
        )


class Reserve:
    """``reserve_mb`` of space held back in ``root`` (a file of that size), until
    :meth:`release`. Idempotent; a reserve the disk has no room for is simply not made."""

    NAME = ".reserve"

    def __init__(self, root: Path, output: OutputConfig) -> None:
        self.path = root / self.NAME
        size = int(output.reserve_mb * 1e6)
        if size <= 0:
            return
        try:
            with self.path.open("wb") as f:
                os.posix_fallocate(f.fileno(), 0, size)
        except OSError:
            self.release()

    def release(self) -> None:
        with contextlib.suppress(OSError):
            self.path.unlink()


class DiskWatch(CycleObserver):
    """A run observer that stops the run safely (DiskFullError) once less than
    ``[output] min_free_mb`` is free where it writes."""

    def __init__(self, run_dir: Path, output: OutputConfig) -> None:
        self.run_dir, self.output = run_dir, output
        self._cycles = 0

    def on_cycle(self, row: tuple[float, ...]) -> None:
        self._cycles += 1
        if self._cycles % WATCH_CYCLES == 0:
            check_room(self.run_dir, self.output)
