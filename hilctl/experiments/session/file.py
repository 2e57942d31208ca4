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

``kind = "drive-identify"`` is the drive's identification instead (``hilctl drive
identify``): one run of the excitation with the stage still, no groups, no repetitions.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from firmware_sim.config import load_scenario, scenario_from_text
from hilctl.config import (
    ControllerName,
    HilctlConfig,
    describe_error,
    first_error,
    parse_toml,
    read_text,
    read_toml,
)
from hilctl.config.models import OutputConfig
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
    #: insertions: the groups × repetitions; drive-identify: one run of the drive's
    #: identification (hilctl.control.drive_identification).
    kind: Literal["insertions", "drive-identify"] = "insertions"


class GroupSection(_Section):
    name: str = Field(min_length=1)
    controller: ControllerName


class SessionFile(_Section):
    session: SessionSection
    groups: list[GroupSection] = Field(default_factory=list)


def parse_session(data: dict[str, Any], source: str) -> SessionFile:
    """A decoded session file, validated; ConfigError (one line, naming ``source``)."""
    try:
        session = SessionFile.model_validate(data)
    except ValidationError as err:
        key, msg = describe_error(first_error(err.errors()), SessionFile)
        raise ConfigError(f"{source}: {key}: {msg}") from None
    identify = session.session.kind == "drive-identify"
    if identify and session.groups:
        raise ConfigError(f"{source}: groups: a drive-identify session has none")
    if not identify and not session.groups:
        raise ConfigError(f"{source}: groups: at least one [[groups]] is needed")
    names = [g.name for g in session.groups]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: groups: group names must be unique")
    return session


def scenario_path(path: Path, session: SessionFile) -> Path:
    """The scenario file a session file names (relative to the session file)."""
    return (path.parent / session.session.config).resolve()


def load_session(path: str | Path) -> tuple[SessionFile, HilctlConfig]:
    """The session and its scenario config; ConfigError (one line) on any problem."""
    p = Path(path)
    session = parse_session(read_toml(p), str(p))
    cfg, _ = load_scenario(scenario_path(p, session))
    return session, cfg


@dataclass(frozen=True)
class Submission:
    """A session as a client sends it to the daemon: the session file's and its scenario's
    names and texts, read by the client. The daemon opens no path a client names."""

    session_file: str
    session_text: str
    scenario_file: str
    scenario_text: str

    @classmethod
    def read(cls, path: str | Path) -> Submission:
        """Read and validate the session file and its scenario (ConfigError, one line)."""
        p = Path(path).resolve()  # the names the daemon's errors and records give
        session_text = read_text(p)
        session = parse_session(parse_toml(session_text, str(p)), str(p))
        scenario = scenario_path(p, session)
        scenario_text = read_text(scenario)
        scenario_from_text(scenario_text, str(scenario))
        return cls(str(p), session_text, str(scenario), scenario_text)

    def as_request(self) -> dict[str, Any]:
        return {
            "session": {"file": self.session_file, "text": self.session_text},
            "scenario": {"file": self.scenario_file, "text": self.scenario_text},
        }

    @classmethod
    def from_request(cls, req: dict[str, Any]) -> Submission:
        """The submission in a request (ValueError, one line, if it is not one)."""
        parts = []
        for key in ("session", "scenario"):
            part = req.get(key)
            if not (isinstance(part, dict) and isinstance(part.get("file"), str)
                    and isinstance(part.get("text"), str)):  # fmt: skip
                raise ValueError(f'submit needs "{key}": {{"file": name, "text": its TOML}}')
            parts += [part["file"], part["text"]]
        return cls(*parts)

    def parse(self) -> tuple[SessionFile, HilctlConfig]:
        """Both validated, as ``load_session`` would (ConfigError naming the client's file)."""
        session = parse_session(parse_toml(self.session_text, self.session_file), self.session_file)
        cfg, _ = scenario_from_text(self.scenario_text, self.scenario_file)
        return session, cfg


def slug(text: str, default: str = "group") -> str:
    """A name as a directory's: letters, digits and dashes."""
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower() or default


#: A drive-identify session's one "group": the excitation in the controller's place
#: (hilctl.control.controllers.EXCITATION), a name no session's groups may give, and so
#: not one their validated type admits.
IDENTIFY_GROUP = GroupSection.model_construct(
    name="drive-identify",
    controller="drive-excitation",  # type: ignore[arg-type]
)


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
    """A validated session with its directory made: what runs. ``submitted_by``: the peer
    that submitted it to the daemon (uid, pid), recorded with each run."""

    session: SessionFile
    cfg: HilctlConfig
    root: Path
    submitted_by: dict[str, int] | None = None

    def runs(self) -> list[RunSpec]:
        """Every group × repetition, in order, or the drive identification's one run (the
        directories are not made here)."""
        s = self.session.session
        if s.kind == "drive-identify":
            return [RunSpec(IDENTIFY_GROUP, 0, s.seed, self.root / IDENTIFY_GROUP.name)]
        return [
            RunSpec(g, rep, s.seed + rep, self.root / f"{slug(g.name)}-{rep + 1:02d}")
            for g in self.session.groups
            for rep in range(s.repetitions)
        ]


def create_session_dir(path: str | Path, out_dir: str | Path) -> PreparedSession:
    """Validate the session (ConfigError naming the bad key) and make its directory,
    ``OUT/<name>-<UTC time>/``, with the session file copied into it."""
    session, cfg = load_session(path)
    return _make_dir(session, cfg, read_text(Path(path)), out_dir)


def prepare_submission(
    submission: Submission,
    out_dir: str | Path,
    by: dict[str, int] | None = None,
    output: OutputConfig | None = None,
) -> PreparedSession:
    """A submitted session validated and its directory made under ``out_dir`` (the session
    file's text copied into it): the daemon's ``create_session_dir``; ``by``, who sent it;
    ``output``, the daemon's own ``[output]`` (its disk), in place of the scenario's."""
    session, cfg = submission.parse()
    if output is not None:
        cfg = cfg.model_copy(update={"output": output})
    prepared = _make_dir(session, cfg, submission.session_text, out_dir)
    return PreparedSession(prepared.session, prepared.cfg, prepared.root, by)


def _make_dir(
    session: SessionFile, cfg: HilctlConfig, session_text: str, out_dir: str | Path
) -> PreparedSession:
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    root = Path(out_dir) / f"{slug(session.session.name)}-{stamp}"
    n = 1
    while root.exists():  # two sessions within a second
        n += 1
        root = Path(out_dir) / f"{slug(session.session.name)}-{stamp}-{n}"
    try:
        root.mkdir(parents=True, exist_ok=False)
        (root / "session.toml").write_text(session_text, encoding="utf-8")
    except OSError as err:
        raise HilctlError(
            f"{root}: cannot create the session directory: {err.strerror or err}"
        ) from None
    return PreparedSession(session, cfg, root)
