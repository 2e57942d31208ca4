"""One small error hierarchy (style.md §6).

Every error a user can cause derives from :class:`HilctlError`; the CLI turns it into one
line on stderr and exit status 2. Foreign errors are wrapped with ``raise ... from err``.
"""

from __future__ import annotations


class HilctlError(Exception):
    """Root of every error hilctl raises on purpose."""


class ConfigError(HilctlError):
    """A configuration file is missing, unreadable or invalid.

    The message is one line: ``FILE: key.path: what is wrong``.
    """


class ProtocolError(HilctlError):
    """A frame or message violates its format. ``code`` names the kind of violation."""

    def __init__(self, message: str, code: str = "protocol") -> None:
        super().__init__(message)
        self.code = code


class LinkTimeoutError(HilctlError, TimeoutError):
    """A device or bus peer said nothing within its configured timeout."""


class SafetyStop(HilctlError):
    """The supervisor stopped the insertion; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class SessionInterrupted(HilctlError):
    """A session or run was asked to stop (SIGTERM, SIGINT, the operator's abort): raised
    where the run can stop safely, and caught by the session, which records the run as
    interrupted. The CLI exits 130 on it."""


class DeviceLostError(HilctlError):
    """A device vanished (port closed, peer gone, end of a recording). Reconnect explicitly."""


class DiskFullError(HilctlError):
    """Too little free space where a run writes: refused before it starts, or stopped
    safely while it runs (``[output] min_free_mb``). The CLI exits 1 on it: nothing is wrong
    with what was asked."""


class RunFailed(HilctlError):
    """The command ran and a run of it ended on a fault (its files say why). The CLI exits
    1 on it, not 2: nothing was wrong with what was asked."""
