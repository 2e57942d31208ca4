"""A session file, and the directory a session's runs go to.

A session file (TOML, validated like every config; keys in :class:`SessionFile`)::

    [session]
    name = "paper-2025"
    config = "../scenarios/nominal.toml"   # the scenario, relative to this file
    repetitions = 5
    seed = 1                               # repetition r runs with seed + r
    clock = "lockstep"                     # or "realtime": the daemon, on the end effector

    [[groups]]
    name = "RL-APID"
    controller = "rl-apid"
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from firmware_sim.config import load_scenario
from hilctl.config import ControllerName, HilctlConfig, describe_error, first_error, read_toml
from hilctl.errors import ConfigError, HilctlError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SessionSection(_Section):
    name: str = Field(min_length=1)
    config: str = "../scenarios/nominal.toml"
    repetitions: int = Field(5, ge=1, le=1000)
    seed: int = 1
    #: lockstep: in-process simulation (``session run`` and the daemon); realtime: against
    #: the end effector on the bus (the daemon only: the rig, or firmware_sim in real time).
    clock: Literal["lockstep", "realtime"] = "lockstep"


class GroupSection(_Section):
    name: str = Field(min_length=1)
    controller: ControllerName


class SessionFile(_Section):
    session: SessionSection
    groups: list[GroupSection] = Field(min_length=1)


def load_session(path: str | Path) -> tuple[SessionFile, HilctlConfig]:
    """The session and its scenario config; ConfigError (one line) on any problem."""
    p = Path(path)
    data = read_toml(p)
    try:
        session = SessionFile.model_validate(data)
    except ValidationError as err:
        key, msg = describe_error(first_error(err.errors()), SessionFile)
        raise ConfigError(f"{p}: {key}: {msg}") from None
    names = [g.name for g in session.groups]
    if len(set(names)) != len(names):
        raise ConfigError(f"{p}: groups: group names must be unique")
    cfg, _ = load_scenario((p.parent / session.session.config).resolve())
    return session, cfg


def slug(text: str, default: str = "group") -> str:
    """A name as a directory's: letters, digits and dashes."""
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower() or default


@dataclass(frozen=True)
class RunSpec:
    """One run of a session: its group, repetition (from 0), seed and directory."""

    group: GroupSection
    rep: int
    seed: int
    run_dir: Path

    @property
    def label(self) -> str:
        return f"{self.group.name} {self.rep + 1}"


@dataclass(frozen=True)
class PreparedSession:
    """A validated session with its directory made: what runs."""

    session: SessionFile
    cfg: HilctlConfig
    root: Path

    def runs(self) -> list[RunSpec]:
        """Every group × repetition, in order (the directories are not made here)."""
        s = self.session.session
        return [
            RunSpec(g, rep, s.seed + rep, self.root / f"{slug(g.name)}-{rep + 1:02d}")
            for g in self.session.groups
            for rep in range(s.repetitions)
        ]


def create_session_dir(path: str | Path, out_dir: str | Path) -> PreparedSession:
    """Validate the session (ConfigError naming the bad key) and make its directory,
    ``OUT/<name>-<UTC time>/``, with the session file copied into it."""
    session, cfg = load_session(path)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    root = Path(out_dir) / f"{slug(session.session.name)}-{stamp}"
    n = 1
    while root.exists():  # two sessions within a second
        n += 1
        root = Path(out_dir) / f"{slug(session.session.name)}-{stamp}-{n}"
    try:
        root.mkdir(parents=True, exist_ok=False)
        (root / "session.toml").write_text(Path(path).read_text(encoding="utf-8"), encoding="utf-8")
    except OSError as err:
        raise HilctlError(
            f"{root}: cannot create the session directory: {err.strerror or err}"
        ) from None
    return PreparedSession(session, cfg, root)
