"""FBG demodulator adapters (spec §4): ``serial``, ``hyperion``, ``replay``.

Each is the same small interface: :meth:`open`, a blocking :meth:`read_frame` with a timeout,
:meth:`close`, and ``counters``. ``read_frame`` returns a :class:`WavelengthFrame` (possibly
with NaN where a grating's peak was missing; validating it is the caller's job), raises
:class:`~hilctl.errors.LinkTimeoutError` when nothing arrives within the timeout and
:class:`~hilctl.errors.DeviceLostError` when the device is gone. Nothing reconnects by
itself: call :meth:`close` then :meth:`open`. ``close`` is idempotent.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from collections import deque
from pathlib import Path
from typing import Protocol

import numpy as np
import serial

from hilctl.config import HilctlConfig
from hilctl.core.frames import (
    HyperionStreamDecoder,
    SerialStreamDecoder,
    StreamCounters,
    WavelengthFrame,
    assign_peaks,
)
from hilctl.errors import ConfigError, DeviceLostError, LinkTimeoutError, ProtocolError

_CHUNK = 65536


class Demodulator(Protocol):
    """An FBG interrogator adapter: what the daemon, the real-time loop and ``fbg record``
    use of it. ``read_frame`` waits (LinkTimeoutError on silence); ``read_available``
    never does; both raise DeviceLostError when the device is gone; ``fileno`` is the
    descriptor to wait on in an event loop (-1: none, poll it)."""

    counters: StreamCounters

    def open(self) -> None: ...

    def read_frame(self, timeout_s: float | None = None) -> WavelengthFrame: ...

    def read_available(self) -> list[WavelengthFrame]: ...

    def fileno(self) -> int: ...

    @property
    def is_open(self) -> bool: ...

    def close(self) -> None: ...


class _StreamDemodulator:
    """The read loop shared by the byte-stream adapters; subclasses read raw chunks."""

    name = "stream"

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._frames: deque[WavelengthFrame] = deque()
        self.counters = StreamCounters()
        self._open = False

    def __enter__(self) -> _StreamDemodulator:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def _read_chunk(self, timeout_s: float) -> bytes:
        """Bytes that arrived within ``timeout_s`` (b"" if none); DeviceLostError if gone."""
        raise NotImplementedError

    def _decode(self, data: bytes) -> list[WavelengthFrame]:
        raise NotImplementedError

    def fileno(self) -> int:
        """The descriptor to wait on in an event loop (-1 when there is none)."""
        return -1

    @property
    def is_open(self) -> bool:
        """False before open(), after close(), and once the device is found gone."""
        return self._open

    def _read_now(self) -> bytes:
        """The bytes already waiting, without blocking (b"" if none)."""
        return self._read_chunk(0.0)

    def read_available(self) -> list[WavelengthFrame]:
        """Every frame that can be had now without waiting (the real-time loop's read);
        DeviceLostError if the device is gone."""
        if not self._open:
            raise DeviceLostError(f"{self.name}: not open")
        data = self._read_now()
        if data:
            self._frames.extend(self._decode(data))
        out = list(self._frames)
        self._frames.clear()
        return out

    def read_frame(self, timeout_s: float | None = None) -> WavelengthFrame:
        if not self._open:
            raise DeviceLostError(f"{self.name}: not open")
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while not self._frames:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise LinkTimeoutError(f"{self.name}: no frame within {timeout * 1e3:.0f} ms")
            data = self._read_chunk(remaining)
            if data:
                self._frames.extend(self._decode(data))
        return self._frames.popleft()


class SerialDemodulator(_StreamDemodulator):
    """The project's serial frame over a UART (or pty), through pyserial."""

    name = "serial"

    def __init__(self, port: str, baud: int, timeout_s: float) -> None:
        super().__init__(timeout_s)
        self.port, self.baud = port, baud
        self._decoder = SerialStreamDecoder()
        self.counters = self._decoder.counters
        self._serial: object | None = None

    def open(self) -> None:
        try:
            self._serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0)
        except (serial.SerialException, OSError, ValueError) as err:
            raise DeviceLostError(f"serial: cannot open {self.port}: {err}") from err
        self._open = True

    def close(self) -> None:
        self._open = False
        ser, self._serial = self._serial, None
        if ser is not None:
            with contextlib.suppress(OSError):
                ser.close()  # type: ignore[attr-defined]

    def _read_chunk(self, timeout_s: float) -> bytes:
        ser = self._serial
        assert ser is not None
        try:
            ser.timeout = timeout_s  # type: ignore[attr-defined]
            first = ser.read(1)  # type: ignore[attr-defined]
            if not first:
                return b""
            rest = ser.read(ser.in_waiting) if ser.in_waiting else b""  # type: ignore[attr-defined]
        except (serial.SerialException, OSError) as err:
            self.close()
            raise DeviceLostError(f"serial: {self.port} vanished: {err}") from err
        return bytes(first + rest)

    def fileno(self) -> int:
        ser = self._serial
        return int(ser.fileno()) if ser is not None and hasattr(ser, "fileno") else -1

    def _read_now(self) -> bytes:
        ser = self._serial
        assert ser is not None
        try:
            waiting = ser.in_waiting  # type: ignore[attr-defined]
            return bytes(ser.read(waiting)) if waiting else b""  # type: ignore[attr-defined]
        except (serial.SerialException, OSError) as err:
            self.close()
            raise DeviceLostError(f"serial: {self.port} vanished: {err}") from err

    def _decode(self, data: bytes) -> list[WavelengthFrame]:
        return self._decoder.feed(data)


class HyperionDemodulator(_StreamDemodulator):
    """The Hyperion peak stream over TCP; peaks are assigned to gratings by nearest λ₀."""

    name = "hyperion"

    def __init__(
        self,
        host: str,
        port: int,
        channels: int,
        center_nm: np.ndarray,
        band_nm: float,
        timeout_s: float,
    ) -> None:
        super().__init__(timeout_s)
        self.host, self.port, self.channels = host, port, channels
        self.center_nm, self.band_nm = center_nm, band_nm
        self._sock: socket.socket | None = None
        self._decoder = HyperionStreamDecoder(channels)
        self.counters = self._decoder.counters
        self._sequence = 0

    def open(self) -> None:
        # The peak assignment's kernel once, now: compiling it (or loading it from numba's
        # cache) on the first frame of a run is a silence of tens to hundreds of ms in real
        # time, past the drive's watchdog, on the first run after an install.
        assign_peaks((self.center_nm[0],), self.center_nm, self.band_nm)
        self._decoder = HyperionStreamDecoder(self.channels)
        self.counters = self._decoder.counters
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as err:
            raise DeviceLostError(
                f"hyperion: cannot connect to {self.host}:{self.port}: {err}"
            ) from err
        self._open = True

    def close(self) -> None:
        self._open = False
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _recv(self, timeout_s: float) -> bytes | None:
        """One recv of what arrives within ``timeout_s`` (0: nothing is waited for); None
        when nothing did. A lost or closed connection closes this and raises
        DeviceLostError."""
        sock = self._sock
        assert sock is not None
        try:
            # 0.0 makes it non-blocking for real: a socket with a timeout waits in Python's
            # own poll() before recv, whatever the flags (MSG_DONTWAIT included).
            sock.settimeout(timeout_s)
            data = sock.recv(_CHUNK)
        except (TimeoutError, BlockingIOError, InterruptedError):
            return None
        except OSError as err:
            self.close()
            raise DeviceLostError(f"hyperion: connection lost: {err}") from err
        if not data:
            self.close()
            raise DeviceLostError(f"hyperion: {self.host}:{self.port} closed the connection")
        return data

    def _read_chunk(self, timeout_s: float) -> bytes:
        return self._recv(max(timeout_s, 1e-4)) or b""

    def fileno(self) -> int:
        return self._sock.fileno() if self._sock is not None else -1

    def _read_now(self) -> bytes:
        chunks = []
        while (data := self._recv(0.0)) is not None:
            chunks.append(data)
            if len(data) < _CHUNK:
                break
        return b"".join(chunks)

    def _decode(self, data: bytes) -> list[WavelengthFrame]:
        try:
            messages = self._decoder.feed(data)
        except ProtocolError as err:
            self.close()
            raise DeviceLostError(f"hyperion: stream lost: {err}") from err
        out = []
        for m in messages:
            self._sequence += 1
            wl = assign_peaks(m.peaks_nm, self.center_nm, self.band_nm)
            out.append(WavelengthFrame(self._sequence, m.timestamp_ns, wl))
        return out


class ReplayDemodulator(_StreamDemodulator):
    """Frames from a recorded file (serial frames back to back), at the recorded timestamps
    (``rate_hz`` = 0) or at a fixed rate. The end of the file is DeviceLostError."""

    name = "replay"

    def __init__(self, path: str | Path, rate_hz: float, timeout_s: float) -> None:
        super().__init__(timeout_s)
        self.path, self.rate_hz = Path(path), rate_hz
        self._all: deque[WavelengthFrame] = deque()
        self._t0: float | None = None
        self._ts0 = 0
        self._n = 0
        self.counters = StreamCounters()

    def open(self) -> None:
        try:
            data = self.path.read_bytes()
        except OSError as err:
            raise DeviceLostError(f"replay: cannot read {self.path}: {err}") from err
        decoder = SerialStreamDecoder()
        self._all = deque(decoder.feed(data))
        self.counters = decoder.counters
        self._t0, self._n = None, 0
        self._open = True

    def close(self) -> None:
        self._open = False

    def read_available(self) -> list[WavelengthFrame]:
        """The recorded frames due by now, without waiting; DeviceLostError once the
        recording has ended and nothing is left to return."""
        out: list[WavelengthFrame] = []
        while not out or self._all:
            try:
                out.append(self.read_frame(0.0))
            except LinkTimeoutError:
                break
        return out

    def read_frame(self, timeout_s: float | None = None) -> WavelengthFrame:
        if not self._open:
            raise DeviceLostError("replay: not open")
        if not self._all:
            raise DeviceLostError(f"replay: end of recording {self.path}")
        frame = self._all[0]
        now = time.monotonic()
        if self._t0 is None:
            self._t0, self._ts0 = now, frame.timestamp_ns
        if self.rate_hz > 0:
            due = self._t0 + self._n / self.rate_hz
        else:
            due = self._t0 + (frame.timestamp_ns - self._ts0) / 1e9
        timeout = self.timeout_s if timeout_s is None else timeout_s
        if due - now > timeout:
            time.sleep(timeout)
            raise LinkTimeoutError(f"replay: next frame is due in {due - now:.3f} s")
        if due > now:
            time.sleep(due - now)
        self._n += 1
        return self._all.popleft()


def make_demodulator(cfg: HilctlConfig) -> Demodulator:
    """The adapter named by ``[demodulator] kind`` (not yet opened)."""
    d = cfg.demodulator
    timeout = d.timeout_ms / 1000.0
    if d.kind == "serial":
        return SerialDemodulator(d.port, d.baud, timeout)
    if d.kind == "hyperion":
        centers = np.asarray(cfg.fbg.center_wavelengths_nm, dtype=np.float64)
        return HyperionDemodulator(
            d.host, d.tcp_port, d.hyperion_channels, centers, cfg.fbg.band_nm, timeout
        )
    if d.kind == "replay":
        return ReplayDemodulator(os.path.expanduser(d.replay_path), d.replay_rate_hz, timeout)
    raise ConfigError(f"unknown demodulator kind '{d.kind}'")
