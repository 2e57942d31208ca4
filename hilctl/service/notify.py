"""systemd's service notification protocol (sd_notify(3)), for ``Type=notify`` units.

One datagram per message to the AF_UNIX socket in ``$NOTIFY_SOCKET`` (a leading ``@`` is
the abstract namespace). Without ``$NOTIFY_SOCKET`` (not under systemd) every call does
nothing. The watchdog interval is ``$WATCHDOG_USEC``, for this process only when
``$WATCHDOG_PID`` is unset or ours; :attr:`Notifier.watchdog_period_s` is half of it, as
sd_watchdog_enabled(3) recommends.

Written here rather than taken from a package: ``sdnotify`` (last release 2017) has no
watchdog handling, ``systemd-python``/``cysystemd`` need libsystemd to build, and the
protocol is one ``sendto``.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
        self._sock: socket.socket | None = None
        if self._addr:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.watchdog_period_s: float | None = (
            int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 and mine else None
        )
        self._last_ping = 0.0
        self.sent: list[str] = []  # what was sent (the daemon's status reply shows the last)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> None:
        """Send e.g. ``notify("READY=1", "STATUS=idle")``; errors are ignored (systemd's
        absence must never stop the service)."""
        msg = "\n".join(fields)
        self.sent.append(msg)
        del self.sent[:-20]
        if self._sock is None:
            return
        with contextlib.suppress(OSError):
            self._sock.sendto(msg.encode(), self._addr)

    def ready(self, status: str) -> None:
        self.notify("READY=1", f"STATUS={status}")

    def status(self, status: str) -> None:
        self.notify(f"STATUS={status}")

    def stopping(self, status: str = "stopping") -> None:
        self.notify("STOPPING=1", f"STATUS={status}")

    def watchdog(self, now: float | None = None) -> None:
        """WATCHDOG=1 if half the watchdog interval has passed since the last one."""
        if self.watchdog_period_s is None:
            return
        now = time.monotonic() if now is None else now
        if now - self._last_ping >= self.watchdog_period_s:
            self._last_ping = now
            self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
