"""The shipped DBC (``hilctl/data/hilctl.dbc``, package data; ``config/can/hilctl.dbc`` links
to it), parsed by cantools: the one source of truth for every CAN frame (spec §5).

Pure: it reads package data and parses it, it opens no bus. Both the config's checks (every
value that ends up in a signal, against that signal's range) and the codec
(:mod:`hilctl.io.protocol`) read the protocol from here, so that neither has to import the
other.
"""

from __future__ import annotations

import functools
import importlib.resources
import math
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Database

from hilctl.errors import ConfigError

#: The DBC inside the installed package (a wheel has no config/ directory).
DBC_RESOURCE = ("hilctl", "data/hilctl.dbc")


def dbc_text() -> str:
    """The DBC shipped inside the package."""
    package, name = DBC_RESOURCE
    return importlib.resources.files(package).joinpath(name).read_text(encoding="utf-8")


@functools.cache
def shipped_database() -> Database:
    """The shipped DBC, parsed once."""
    return load_database(None)


def load_database(path: str | Path | None) -> Database:
    """The DBC at ``path``, or the shipped one (None); ConfigError (one line) if it cannot
    be read or parsed."""
    try:
        db = (
            cantools.database.load_file(str(path), database_format="dbc")
            if path is not None
            else cantools.database.load_string(dbc_text(), database_format="dbc")
        )
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as err:
        raise ConfigError(f"{path or 'the shipped DBC'}: cannot load the DBC: {err}") from None
    if not isinstance(db, Database):
        raise ConfigError(f"{path or 'the shipped DBC'}: not a CAN database")
    return db


def signal_limits(message: str, signal: str) -> tuple[float, float]:
    """The (minimum, maximum) the shipped DBC gives a signal (±inf where it gives none)."""
    sig = shipped_database().get_message_by_name(message).get_signal_by_name(signal)
    lo = -math.inf if sig.minimum is None else float(sig.minimum)
    hi = math.inf if sig.maximum is None else float(sig.maximum)
    return lo, hi


@dataclass(frozen=True)
class ProtocolIdentity:
    """Which protocol a DBC is: the number of its ``VERSION "hilctl N"`` line and the CRC-32
    (zlib) of its text. Two ends speak the same protocol when both are equal: what the end
    effector's EndEffectorIdentity frame says of the DBC it was built with."""

    version: int
    crc32: int

    @classmethod
    def of(cls, text: str) -> ProtocolIdentity:
        m = re.search(r'^VERSION\s+"[^"]*?(\d+)"', text, re.MULTILINE)
        return cls(int(m.group(1)) if m else 0, zlib.crc32(text.encode("utf-8")))

    def __str__(self) -> str:
        return f"protocol {self.version} (DBC CRC-32 {self.crc32:08x})"


@functools.cache
def shipped_identity() -> ProtocolIdentity:
    """The protocol of the DBC shipped with this hilctl."""
    return ProtocolIdentity.of(dbc_text())
