"""One check of the rig: its name, whether it passed, what was found and what to do."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    fix: str = ""  # what to do about it ("" when it passed)
    required: bool = True  # False: a warning, where a lab could still run

    def line(self) -> str:
        """The check on one line: ✓ or ✗ (a warning says so), and what to do."""
        mark = "✓" if self.ok else "✗"
        warn = "" if self.ok or self.required else " (warning)"
        fix = f" → {self.fix}" if self.fix and not self.ok else ""
        return f"{mark} {self.name}{warn}: {self.detail}{fix}"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def passed(checks: Sequence[Check]) -> bool:
    """Whether every required check passed."""
    return all(c.ok for c in checks if c.required)
