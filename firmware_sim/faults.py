"""Fault injection at the end effector (``[faults]``, issue 7): what firmware_sim does wrong
on purpose, from the moment the stage passes ``at_depth_mm`` with the drive enabled.

=====================  ===============================================================
kind                   from the injection on
=====================  ===============================================================
can_loss               each status frame (DriveStatus, StageStatus) dropped with ``rate``
can_delay              status frames sent ``delay_ms`` late
bad_crc                status frames with a corrupt E2E CRC
repeated_counter       status frames repeat the previous frame's alive counter
drive_silent           no DriveStatus (StageStatus goes on)
demod_vanish           the demodulator stream closes (the interrogator is unplugged)
fbg_nan                one wavelength of every frame is NaN
fbg_out_of_band        one wavelength of every frame is 3 nm off its grating
temperature_step       a ``temperature_step_k`` step of the needle's temperature
error_frame            one CAN error frame (bus-off class) on the bus
error_passive          one CAN error frame (controller class: error passive) on the bus
fbg_sequence_wrap      the frames' u32 sequence runs from just below 2³² through its wrap
fbg_clock_back         the frames' timestamps jump back by ``delay_ms`` once, then go on
=====================  ===============================================================

SIGKILL of firmware_sim and a vcan bus going down are done from outside (the tests).
The injection time and the first drive disable after it (CLOCK_MONOTONIC, system-wide) are
in firmware_sim's exit report, so the time to zero force is measured here, at the drive.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import can
import numpy as np

from firmware_sim.config import FaultsConfig
from hilctl.core.frames import WavelengthFrame
from hilctl.io.can_errors import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_TX_PASSIVE,
)

_STATUS = frozenset({"DriveStatus", "StageStatus"})
#: fbg_sequence_wrap: the first sequence after the injection (the wrap comes 8 frames on).
WRAP_START = (1 << 32) - 8


class FaultInjector:
    def __init__(self, cfg: FaultsConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed + 7)
        self.active = False
        self.injected_at_monotonic: float | None = None
        self.dropped = 0
        self._delayed: deque[tuple[float, can.Message]] = deque()
        self._last: dict[str, can.Message] = {}
        self._error_sent = False
        self._frames_since = 0  # FBG frames since the injection
        #: Called once at injection for demod_vanish (firmware_sim closes its stream).
        self.on_vanish: Callable[[], None] | None = None

    def update(self, depth_mm: float, drive_enabled: bool) -> None:
        """Arm the fault once the stage is past ``at_depth_mm`` with the drive enabled."""
        if self.active or self.cfg.kind == "none" or not drive_enabled:
            return
        if depth_mm >= self.cfg.at_depth_mm:
            self.active = True
            self.injected_at_monotonic = time.monotonic()
            if self.cfg.kind == "demod_vanish" and self.on_vanish is not None:
                self.on_vanish()

    # ------------------------------------------------------------------ CAN
    def outgoing(self, name: str, msg: can.Message) -> list[can.Message]:
        """The frames to put on the bus instead of ``msg`` (and any delayed ones now due)."""
        out = self._due()
        if not self.active or name not in _STATUS:
            self._last[name] = msg
            return [*out, msg]
        kind = self.cfg.kind
        if kind == "can_loss" and self.rng.random() < self.cfg.rate:
            self.dropped += 1
            return out
        if kind == "drive_silent" and name == "DriveStatus":
            self.dropped += 1
            return out
        if kind == "can_delay":
            self._delayed.append((time.monotonic() + self.cfg.delay_ms / 1000.0, msg))
            return out
        if kind == "bad_crc":
            data = bytearray(msg.data)
            data[0] ^= 0x5A
            msg = can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)
        elif kind == "repeated_counter" and name in self._last:
            msg = self._last[name]  # the same frame again: same counter, same CRC
            return [*out, msg]
        self._last[name] = msg
        return [*out, msg]

    def extra_frames(self) -> list[can.Message]:
        """Once, at injection: the error frame (bus-off, or the controller error passive)."""
        kind = self.cfg.kind
        if self.active and kind in ("error_frame", "error_passive") and not self._error_sent:
            self._error_sent = True
            if kind == "error_frame":
                return [
                    can.Message(
                        arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8), dlc=8
                    )
                ]
            data = bytes([0, CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0])
            return [can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=data, dlc=8)]
        return []

    def _due(self) -> list[can.Message]:
        now = time.monotonic()
        out = []
        while self._delayed and self._delayed[0][0] <= now:
            out.append(self._delayed.popleft()[1])
        return out

    # ------------------------------------------------------------------ FBG
    def temperature_offset_k(self) -> float:
        return (
            self.cfg.temperature_step_k
            if self.active and self.cfg.kind == "temperature_step"
            else 0.0
        )

    def frame(self, frame: WavelengthFrame) -> WavelengthFrame:
        kind = self.cfg.kind
        if not self.active:
            return frame
        if kind == "fbg_sequence_wrap":
            self._frames_since += 1
            seq = (WRAP_START + self._frames_since) % (1 << 32)
            return WavelengthFrame(seq, frame.timestamp_ns, frame.wavelengths_nm)
        if kind == "fbg_clock_back":
            back_ns = int(self.cfg.delay_ms * 1e6)
            return WavelengthFrame(
                frame.sequence, frame.timestamp_ns - back_ns, frame.wavelengths_nm
            )
        if kind not in ("fbg_nan", "fbg_out_of_band"):
            return frame
        wl = np.array(frame.wavelengths_nm, dtype=np.float64)
        wl[0, 0] = np.nan if self.cfg.kind == "fbg_nan" else wl[0, 0] + 3.0
        return WavelengthFrame(frame.sequence, frame.timestamp_ns, wl)

    def report(self) -> dict[str, object]:
        return {
            "kind": self.cfg.kind,
            "injected_at_monotonic": self.injected_at_monotonic,
            "dropped_frames": self.dropped,
        }
