"""The run's side of a recording: a :class:`~hilctl.control.observer.RunObserver` that puts
what the loop hands it into the run's shared columns (:mod:`.rings`) and tells the recorder
process (:mod:`.process`) of each batch. A recorder that is gone, or that stopped writing
the file (a full disk), raises :class:`RecordingLost` at the next batch: the loop stops the
run safely. The file is complete only once the recorder has closed it and said so.

It does as little as it can inside the cycle: a row is copied into the shared file, a CAN
frame's ID, payload and length are taken (no frame object held), an FBG frame is kept for
the batch; every batch (about :data:`BATCH_S` of cycles) the counts are published and the
recorder reads what lies below them. Nothing is serialised on the run's side.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.config import resolved_dump
from hilctl.config import HilctlConfig
from hilctl.control.recorder import COLUMNS
from hilctl.core.frames import WavelengthFrame
from hilctl.core.planner import Plan
from hilctl.dbc import dbc_text
from hilctl.errors import DiskFullError, HilctlError
from hilctl.recording.process import FINAL_ROOM_BYTES, RecorderProcess, RunStart
from hilctl.recording.rings import Rings, Sizes, TakenFrames

#: The run hands its frames over in batches of at most this many cycles, and of no more
#: than about this much wall time (s): the batch's size follows the cycles' rate (~20 at
#: 1 kHz, the live view's period). What a crash of the run's own process loses, besides the
#: recorder's last chunk.
BATCH_CYCLES = 128
BATCH_S = 0.02
#: A lockstep run (both nodes in this process, faster than real time) whose recorder serves
#: no live view hands them over every this many cycles instead: fewer, larger batches, still
#: well inside the recorder's chunk (``writer.FLUSH_S``), which bounds what a crash loses
#: anyway. A live view keeps the 20 ms batches: its viewer sees a batch's cycles at once.
LOCKSTEP_BATCH_CYCLES = 512
#: How long a run's end waits for the recorder to finish its file (s): a lockstep run goes
#: faster than the recorder writes, so it has the run's tail left to write.
CLOSE_TIMEOUT_S = 120.0
#: The recorder holds its writes while the free space under the file is below this share
#: of ``[output] min_free_mb`` (and never below what its last chunk and summary need).
STOP_BELOW_SHARE = 0.5


class RecordingLost(HilctlError):
    """The recording cannot go on: the recorder is gone, or stopped writing the file."""


def run_cycles(cfg: HilctlConfig) -> int:
    """The most cycles a run of ``cfg`` can have: its planned time and a half, and 1 s."""
    return int(cfg.insertion.depth_mm / cfg.insertion.speed_mm_s * cfg.drive.tick_hz * 1.5) + 1000


class Recording:
    """One run's recording (``run.mcap``), watching the run as its observer."""

    def __init__(
        self, process: RecorderProcess, rings: Rings, run: str, path: Path, lockstep: bool
    ) -> None:
        self.process, self.rings, self.run, self.path = process, rings, run, path
        self.sent = TakenFrames()  # the frames since the last batch, by direction
        self.received = TakenFrames()
        self._frames: list[WavelengthFrame] = []  # the FBG frames since the last batch
        # The cycles since the last batch: how many frames of each list had come by each,
        # three ints a cycle in one flat list (no object a cycle for the collector to track).
        self._marks: list[int] = []
        self._n = 0  # rows written
        self._flush_at = 1  # the row count that ends this batch
        self._lockstep = lockstep and process.live_port is None
        self._batch_started = time.monotonic()
        self._t_s = 0.0  # the run time of the newest thing seen
        self._closed = False
        self.dropped_events = 0  # events the recorder was too far behind to take
        self.note = ""  # why the recording is not whole ("" if it is)

    @classmethod
    def start(
        cls,
        process: RecorderProcess,
        run_dir: Path,
        cfg: HilctlConfig,
        plan: Plan,
        metadata: dict[str, str],
        *,
        lockstep: bool,
    ) -> Recording:
        """Columns for the run's worst case, and the recorder told of them. ``lockstep``:
        the run goes faster than real time (its batches are then larger)."""
        cycles = run_cycles(cfg)
        fibres, gratings = cfg.fbg.layout().shape
        sizes = Sizes(cycles, len(COLUMNS), cycles * 4, cycles * 2, fibres * gratings)
        rings = Rings(sizes)
        path = run_dir / "run.mcap"
        stop_below = max(FINAL_ROOM_BYTES, int(cfg.output.min_free_mb * 1e6 * STOP_BELOW_SHARE))
        start = RunStart(
            run_dir.name, str(path), rings.path, sizes, (fibres, gratings),
            cfg.geometry.guide_to_tissue_mm, time.time_ns(), _attachments(cfg, plan),
            {"hilctl": metadata}, stop_below,
        )  # fmt: skip
        out = cls(process, rings, run_dir.name, path, lockstep)
        if not process.send(("start", start)):
            out.note = process.error
        return out

    # ------------------------------------------------------------------ the observer
    def on_cycle(self, row: tuple[float, ...]) -> None:
        n = self._n
        if n < self.rings.cycles.shape[0]:
            self.rings.cycles[n] = row
        self._n = n = n + 1
        self._t_s = row[0]
        self._marks += (len(self.sent.ids), len(self.received.ids), len(self._frames))
        if n >= self._flush_at:
            self._publish(n)

    def on_can(self, t_s: float, msg: Any) -> None:
        self._t_s = t_s
        (self.received if msg.is_rx else self.sent).take(msg)

    def on_fbg(self, t_s: float, frame: WavelengthFrame) -> None:
        self._frames.append(frame)

    @property
    def t_s(self) -> float:
        """The run time of the newest thing recorded."""
        return self._t_s

    def on_event(self, t_s: float, name: str, fields: Mapping[str, object]) -> None:
        self._t_s = t_s
        if name == "internal_error":  # the traceback is the log's
            fields = {k: v for k, v in fields.items() if k != "traceback"}
        if not self.process.send(("event", self.run, t_s, name, dict(fields))):
            if not self.process.alive:
                raise RecordingLost("the recorder process is gone")
            self.dropped_events += 1  # a recorder that does not read: it may catch up

    # ------------------------------------------------------------------ batches
    def _publish(self, n: int, t_end: float | None = None) -> None:
        """The batch to the shared file: each mark at its row's time (``t_end``: a last
        mark for the frames after the last row, at that time)."""
        marks, k = self._marks, len(self._marks) // 3 - (t_end is not None)
        n = min(n, len(self.rings.cycles))  # beyond: rows the columns have no room for
        failed: Exception | None = RecordingLost(self.note) if self.note else None
        if not self.note:
            try:
                times = self.rings.cycles[max(n - k, 0) : n, 0]
                if t_end is not None:
                    times = np.append(times, t_end)
                self.rings.add_cycles(times, marks, self.sent, self.received, self._frames, n)
            except Exception as err:  # the recording stops, and says so
                self.note = f"the recording stopped at cycle {n}: {type(err).__name__}: {err}"
                failed = err
            why = self.process.failure(self.run)
            if why and not self.note:
                self.note = why
                failed = DiskFullError(why) if why.startswith("disk full") else RecordingLost(why)
        self.sent.clear()
        self.received.clear()
        self._frames.clear()
        marks.clear()
        now = time.monotonic()
        if self._lockstep:
            self._flush_at = n + LOCKSTEP_BATCH_CYCLES
        else:  # BATCH_S of cycles at the rate this batch came, at most BATCH_CYCLES
            rate = k / max(now - self._batch_started, 1e-6)
            self._flush_at = n + max(1, min(BATCH_CYCLES, int(rate * BATCH_S)))
        self._batch_started = now
        if failed is not None:
            raise failed

    # ------------------------------------------------------------------ end
    def close(self) -> dict[str, Any]:
        """The run is over: the last batch (and the frames after the last cycle) handed
        over, the recorder told to finish the file. Returns what meta.json says of it.
        Idempotent."""
        if not self._closed:
            self._closed = True
            self._marks += (len(self.sent.ids), len(self.received.ids), len(self._frames))
            try:
                self._publish(self._n, t_end=self._t_s)
            except Exception as err:  # the note says it; the file is closed all the same
                self.note = self.note or f"{type(err).__name__}: {err}"
            if self.process.send(("end", self.run)):
                whole, said = self.process.wait_closed(self.run, CLOSE_TIMEOUT_S)
                if not whole and not self.note:
                    self.note = said or "the recorder did not finish the file"
            elif not self.note:
                self.note = self.process.error
            if not self.process.alive and not self.note:
                self.note = "the recorder process ended before it had finished this run's file"
            self.rings.close()
            if not self.process.alive:
                self.rings.unlink()  # else the recorder removes it once it has it mapped
        out: dict[str, Any] = {"file": self.path.name, "complete": not self.note}
        out["note"] = self.note
        if self.dropped_events:
            out["dropped_events"] = self.dropped_events
        return out


def _attachments(cfg: HilctlConfig, plan: Plan) -> dict[str, tuple[str, bytes]]:
    """What a run's file carries beside its messages: the DBC, the resolved config, the
    plan and the FBG calibration."""
    calibration = {
        "center_wavelengths_nm": cfg.fbg.center_wavelengths_nm,
        "calibration_per_mm": cfg.fbg.calibration_per_mm,
        "band_nm": cfg.fbg.band_nm,
    }
    return {
        "hilctl.dbc": ("text/plain", dbc_text().encode()),
        "config.json": ("application/json", json.dumps(resolved_dump(cfg)).encode()),
        "plan.json": ("application/json", json.dumps(plan.as_dict()).encode()),
        "fbg_calibration.json": ("application/json", json.dumps(calibration).encode()),
    }
