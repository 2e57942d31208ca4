"""The daemon's devices, watched by one selector: the CAN bus (with the heartbeat thread
that speaks on it), the demodulator (reconnected every ``[daemon] demodulator_retry_ms``
while it is away) and the signal pipe. While idle, the bus feeds the end effector's view;
during a realtime run both devices are lent to the run (:meth:`Devices.lent`), which reads
them itself.
"""

from __future__ import annotations

import contextlib
import selectors
import signal
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import can

from hilctl.config import HilctlConfig
from hilctl.errors import ConfigError, DeviceLostError
from hilctl.io.bus import make_bus
from hilctl.io.demodulators import Demodulator, make_demodulator
from hilctl.io.drive_link import DriveLink
from hilctl.io.protocol import Codec, HeartbeatState
from hilctl.service.end_effector import EndEffectorView
from hilctl.service.heartbeat import HeartbeatProducer
from hilctl.service.privileges import HEARTBEAT_ABOVE

#: The frames the idle view follows; everything else on the bus (our own frames looped
#: back, heartbeats, ...) is dropped.
_IDLE_VIEW = ("DriveStatus", "StageStatus", "EndEffectorIdentity")
#: While idle the end effector is asked who it is this often (s).
IDENTITY_ASK_S = 1.0


class Devices:
    def __init__(self, codec: Codec, log: Any) -> None:
        self.codec, self.log = codec, log
        self.sel = selectors.DefaultSelector()
        self.bus: can.BusABC | None = None
        self.demod: Demodulator | None = None
        self.heartbeat: HeartbeatProducer | None = None
        self.end_effector = EndEffectorView()
        self._next_demod_try = 0.0
        self._demod_fd = -1  # the number the demodulator is in the selector under
        self._signal_pipe = socket.socketpair()
        self._signals_installed = False
        self._asked_identity_at = -IDENTITY_ASK_S

    def install_signals(self, on_signal: Callable[[int], None]) -> None:
        """SIGTERM, SIGINT and SIGHUP to ``on_signal``, in the main thread; a self-pipe
        wakes the selector, so that a signal is acted on at once, not after a timeout."""
        r, w = self._signal_pipe
        r.setblocking(False)
        w.setblocking(False)
        signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
        for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            signal.signal(signum, lambda n, frame: on_signal(n))
        self.sel.register(r, selectors.EVENT_READ, "signal")
        self._signals_installed = True

    def open_bus(self, cfg: HilctlConfig, state: Callable[[], HeartbeatState]) -> None:
        """The bus, and the heartbeat on it (``state`` says what it reports)."""
        if cfg.can.interface == "virtual":
            raise ConfigError(
                'can.interface: the daemon talks to another process: "socketcan" (the lab PC, '
                'vcan) or "udp_multicast" (firmware_sim on this machine), not "virtual"'
            )
        self.bus = make_bus(cfg.can)
        self.sel.register(self.bus.fileno(), selectors.EVENT_READ, "bus")
        self.log.info("bus up", interface=cfg.can.interface, channel=cfg.can.channel)
        period_s = cfg.can.heartbeat_period_ms / 1000.0
        prio = cfg.daemon.realtime_priority
        above = prio + HEARTBEAT_ABOVE if prio > 0 else 0
        self.heartbeat = HeartbeatProducer(self.bus, self.codec, period_s, state, above)
        self.heartbeat.start()

    def connect_demodulator(self, cfg: HilctlConfig) -> str | None:
        """Try the demodulator if it is away and the retry period is over: None when
        nothing was tried, "" when it is up now, else why it is not."""
        if self.demod is not None or time.monotonic() < self._next_demod_try:
            return None
        self._next_demod_try = time.monotonic() + cfg.daemon.demodulator_retry_ms / 1000.0
        demod = make_demodulator(cfg)
        try:
            demod.open()
        except DeviceLostError as err:
            return str(err)
        self.demod = demod
        self._watch_demodulator()
        self.log.info("demodulator up", kind=cfg.demodulator.kind)
        return ""

    def drop_demodulator(self) -> None:
        demod, self.demod = self.demod, None
        self._unwatch_demodulator()
        if demod is not None:
            demod.close()

    def service(self, timeout: float) -> str:
        """Wait up to ``timeout`` s and read what is ready. Returns why the demodulator was
        lost ("" if it was not)."""
        lost = ""
        for key, _ in self.sel.select(timeout):
            if key.data == "signal":
                with contextlib.suppress(OSError):
                    key.fileobj.recv(64)  # type: ignore[union-attr]
            elif key.data == "bus":
                self._drain_bus()
            elif key.data == "demod" and self.demod is not None:
                try:
                    self.demod.read_available()
                except DeviceLostError as err:
                    lost = str(err)
        return lost

    def send_fault_reset(self) -> bool:
        """The operator's fault reset on the bus (DriveCommand Enable 0, FaultReset 1); the
        daemon's own latch of a reboot goes with it."""
        if self.bus is None:
            return False
        try:
            self.bus.send(self.codec.encode(*DriveLink().fault_reset()))
        except (can.CanError, OSError) as err:
            self.log.error("fault reset not sent", error=str(err))
            return False
        self.end_effector.fault_reset()
        return True

    def ask_identity(self) -> None:
        """An IdentityRequest, at most every :data:`IDENTITY_ASK_S` while idle. The end
        effector says who it is at boot, which the daemon may miss (the bus busy, the daemon
        writing a report): asked again, a reboot shows as a new boot number."""
        now = time.monotonic()
        if self.bus is None:
            return
        if now - self._asked_identity_at < IDENTITY_ASK_S:
            return
        self._asked_identity_at = now
        with contextlib.suppress(can.CanError, OSError):
            self.bus.send(self.codec.encode("IdentityRequest", {}))

    @contextlib.contextmanager
    def lent(self) -> Iterator[tuple[can.BusABC, Demodulator]]:
        """The bus and the demodulator for a run, out of the selector until it returns."""
        bus, demod = self.bus, self.demod
        if bus is None or demod is None:
            raise DeviceLostError("the bus or the demodulator is not up")
        with contextlib.suppress(KeyError, ValueError):
            self.sel.unregister(bus.fileno())
        self._unwatch_demodulator()
        try:
            yield bus, demod
        finally:
            self.sel.register(bus.fileno(), selectors.EVENT_READ, "bus")
            if self.demod is not None:
                self._watch_demodulator()

    def close(self) -> None:
        if self.heartbeat is not None:
            self.heartbeat.close()  # a last heartbeat STOPPED: a clean exit
            self.heartbeat = None
        if self.demod is not None:
            self.demod.close()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        self.sel.close()
        if self._signals_installed:  # no wake-up write to a closed (or reused) descriptor
            with contextlib.suppress(ValueError):
                signal.set_wakeup_fd(-1)
        for end in self._signal_pipe:
            end.close()

    def _watch_demodulator(self) -> None:
        if self.demod is not None and self.demod.fileno() >= 0:
            self._unwatch_demodulator()
            self._demod_fd = self.demod.fileno()
            self.sel.register(self._demod_fd, selectors.EVENT_READ, "demod")

    def _unwatch_demodulator(self) -> None:
        """The demodulator out of the selector, by the number it was put in under: one
        that lost its connection has closed its socket itself and says -1 by now, and an
        entry left behind refuses the next socket given that number (KeyError)."""
        fd, self._demod_fd = self._demod_fd, -1
        if fd >= 0:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(fd)

    def _drain_bus(self) -> None:
        assert self.bus is not None
        now = time.monotonic()
        try:
            while (frame := self.bus.recv(0.0)) is not None:
                if self.codec.name_of(frame.arbitration_id) not in _IDLE_VIEW:
                    continue
                decoded = self.codec.receive(frame)
                if decoded is not None:
                    ee = self.end_effector
                    before = ee.faults, ee.rebooted
                    ee.update(*decoded, now)
                    if ee.faults != before[0]:
                        self.log.warning("end effector faults", latched=ee.latched() or "none")
                    if ee.rebooted and not before[1]:
                        self.log.warning("end effector rebooted", detail=ee.rebooted)
        except (can.CanError, OSError) as err:
            self.log.error("bus error while idle", error=str(err))
