"""The simulator's FBG demodulator on the wire (spec §3, §4).

The frames themselves come from :mod:`firmware_sim.fbg_emulator` (numerical, no I/O).
:class:`PtySerialServer` speaks the serial frame on a pseudo-terminal pair (the client opens
``port_name`` with pyserial) and :class:`HyperionServer` the Hyperion peak stream on loopback
TCP. Both send frames from a source callable at a fixed rate in a thread; ``close()`` makes
the device vanish for the client (EIO on the pty, connection closed on TCP).
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
import tty
from collections.abc import Callable

import numpy as np

from firmware_sim.fbg_emulator import EmulatorParams, FbgEmulator
from hilctl.core.frames import PeakMessage, WavelengthFrame, encode_hyperion, encode_serial

__all__ = ["EmulatorParams", "FbgEmulator", "HyperionServer", "PtySerialServer"]


FrameSource = Callable[[], list[WavelengthFrame]]


class _Streamer:
    def __init__(self, rate_hz: float) -> None:
        self.period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _loop(self, send: Callable[[], bool]) -> None:
        due = time.monotonic()
        while not self._stop.is_set():
            if not send():
                return
            due += self.period_s
            delay = due - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def _start(self, send: Callable[[], bool]) -> None:
        self._thread = threading.Thread(target=self._loop, args=(send,), daemon=True)
        self._thread.start()

    def _join(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


class PtySerialServer(_Streamer):
    """The serial demodulator on a pty pair; the client opens :attr:`port_name`."""

    def __init__(
        self,
        source: FrameSource,
        rate_hz: float = 1000.0,
        encode: Callable[[WavelengthFrame], bytes] = encode_serial,
    ) -> None:
        super().__init__(rate_hz)
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)  # no line discipline: bytes pass unchanged
        self.port_name = os.ttyname(self._slave_fd)
        self.source, self.encode = source, encode
        self._closed = False

    def start(self) -> PtySerialServer:
        self._start(self._send)
        return self

    def _send(self) -> bool:
        try:
            for frame in self.source():
                os.write(self.master_fd, self.encode(frame))
        except OSError:
            return False
        return True

    def write(self, data: bytes) -> None:
        os.write(self.master_fd, data)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._join()
        for fd in (self.master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


#: What a Hyperion client that does not read may have queued before frames are dropped:
#: about two seconds of frames at 1 kHz.
PUSH_QUEUE_BYTES = 1 << 20


class HyperionServer(_Streamer):
    """A Hyperion-compatible peak stream on 127.0.0.1 (``port`` 0 picks a free one)."""

    def __init__(
        self,
        source: FrameSource,
        rate_hz: float = 1000.0,
        port: int = 0,
        channels: int = 4,
        serial_number: int = 1234,
        blocking: bool = False,
    ) -> None:
        super().__init__(rate_hz)
        self.source, self.channels, self.serial_number = source, channels, serial_number
        #: push() waits for its client (lockstep: the controller reads every frame before
        #: the next Sync, and waits for this one).
        self.blocking = blocking
        self._listener = socket.create_server(("127.0.0.1", port))
        self.port = self._listener.getsockname()[1]
        self._client: socket.socket | None = None
        self._closed = False
        self._pending = bytearray()  # what push() could not send yet (whole messages)
        self.dropped = 0  # frames push() dropped because the client did not read

    def start(self) -> HyperionServer:
        self._start(self._send)
        return self

    def _send(self) -> bool:
        if self._client is None:
            self._listener.settimeout(self.period_s)
            try:
                self._client, _ = self._listener.accept()
            except TimeoutError:
                return True
            except OSError:
                return False
            self._client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            for frame in self.source():
                peaks = tuple(
                    frame.wavelengths_nm[ch] if ch < frame.channels else np.empty(0)
                    for ch in range(self.channels)
                )
                msg = PeakMessage(self.serial_number, frame.timestamp_ns, peaks)
                self._client.sendall(encode_hyperion(msg))
        except OSError:
            self._client.close()
            self._client = None
        return True

    def push(self, frame: WavelengthFrame) -> None:
        """Send one frame now, from the caller's thread (the node's tick); accepts a waiting
        client first. Never blocks the tick: a client that does not read has its frames
        queued up to :data:`PUSH_QUEUE_BYTES`, then dropped whole (``dropped``), as a real
        interrogator keeps sampling whoever listens. Frames pushed while no client is
        connected are dropped too."""
        if self._closed:
            return  # closed (unplugged): frames go nowhere
        if self._client is None:
            self._listener.setblocking(False)
            try:
                self._client, _ = self._listener.accept()
            except (BlockingIOError, OSError):
                return
            self._client.setblocking(self.blocking)
            self._client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._pending.clear()
        peaks = tuple(
            frame.wavelengths_nm[ch] if ch < frame.channels else np.empty(0)
            for ch in range(self.channels)
        )
        message = encode_hyperion(PeakMessage(self.serial_number, frame.timestamp_ns, peaks))
        if len(self._pending) + len(message) > PUSH_QUEUE_BYTES:
            self.dropped += 1
        else:
            self._pending += message
        try:
            if self.blocking:
                self._client.sendall(self._pending)
                sent = len(self._pending)
            else:
                sent = self._client.send(self._pending)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._client.close()
            self._client = None
            return
        del self._pending[:sent]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._join()
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.shutdown(socket.SHUT_RDWR)
            self._client.close()
        self._listener.close()
