"""Reading a config file: the one place that reads TOML (or the resolved JSON hilctl hands a
process it starts), validates it (:mod:`.models`, :mod:`.checks`) and turns every problem into
a :class:`~hilctl.errors.ConfigError` whose message is one line,
``FILE: section.key: what is wrong``."""

from __future__ import annotations

import difflib
import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from hilctl.config.checks import cross_checks
from hilctl.config.models import HilctlConfig
from hilctl.errors import ConfigError


def first_error(errors: list[Any]) -> Any:
    """The error to report: an unknown key first (a typo also makes the intended key
    "missing", and the unknown key with its suggestion is what the user needs to see)."""
    return next((e for e in errors if e.get("type") == "extra_forbidden"), errors[0])


def describe_error(err: Mapping[str, Any], model: type[BaseModel]) -> tuple[str, str]:
    loc = err.get("loc", ())
    path = ""
    for part in loc:
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
    msg = str(err.get("msg", "invalid"))
    if err.get("type") == "extra_forbidden":
        known = _known_keys(model, [p for p in loc[:-1] if isinstance(p, str)])
        close = difflib.get_close_matches(str(loc[-1]), known, n=1)
        msg = "unknown key" + (f" (did you mean '{close[0]}'?)" if close else "")
        if known:
            msg += f"; known here: {', '.join(sorted(known))}"
    elif "input" in err and err.get("type") not in ("missing",):
        msg += f" (got {err['input']!r})"
    return path or "(top level)", msg


def _known_keys(model: type[BaseModel], path: list[str]) -> list[str]:
    current: Any = model
    for name in path:
        field = current.model_fields.get(name) if hasattr(current, "model_fields") else None
        if field is None:
            return []
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        current = next((a for a in (ann, *args) if hasattr(a, "model_fields")), None)
        if current is None:
            return []
    return list(current.model_fields) if hasattr(current, "model_fields") else []


_M = TypeVar("_M", bound=BaseModel)


def validated(model: type[_M], data: Any, source: str) -> _M:
    """``data`` as ``model``, or :class:`ConfigError` with one line,
    ``SOURCE: section.key: what is wrong (and N more problems)``."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        path, msg = describe_error(first_error(err.errors()), model)
        more = len(err.errors()) - 1
        extra = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
        raise ConfigError(f"{source}: {path}: {msg}{extra}") from None


def read_text(path: Path) -> str:
    """A config, session or study file's text; ConfigError (one line) if it cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read: {err}") from None


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file, decoded; ConfigError (one line) on a read or syntax error."""
    return parse_toml(read_text(path), str(path))


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """TOML text (a file's, or what a client sent), decoded; ConfigError (one line) naming
    ``source`` on a syntax error."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: TOML syntax: {err}") from None


def parse_config(data: dict[str, Any], source: str = "<config>") -> HilctlConfig:
    """Validate a decoded TOML document; raises :class:`ConfigError` (one line)."""
    cfg = validated(HilctlConfig, data, source)
    problems = cross_checks(cfg)
    if problems:
        path, msg = problems[0]
        raise ConfigError(f"{source}: {path}: {msg}")
    return cfg


#: Keys that name a file or directory: relative to the config file that names them.
PATH_KEYS = (
    ("demodulator", "replay_path"),
    ("daemon", "socket_path"),
    ("daemon", "out_dir"),
    ("end_effector", "dbc"),
)


def _resolve_paths(data: dict[str, Any], base: Path) -> dict[str, Any]:
    """A relative path in ``data`` made absolute against ``base`` (the file's directory), so
    that a config means the same from any working directory."""
    out = dict(data)
    for section, key in PATH_KEYS:
        sec = out.get(section)
        value = sec.get(key) if isinstance(sec, dict) else None
        if isinstance(value, str) and value and not Path(value).is_absolute():
            out[section] = {**sec, key: str((base / value).resolve())}  # type: ignore[dict-item]
    return out


def load_config(path: str | Path) -> HilctlConfig:
    """Read and validate a TOML config file; raises :class:`ConfigError` (one line)."""
    p = Path(path)
    return config_from_text(read_text(p), str(p.resolve()))


def config_from_text(text: str, source: str) -> HilctlConfig:
    """A config's text, as read from ``source`` (a path, maybe on a client's machine: it is
    not opened): JSON if it ends in .json (what hilctl hands a process it starts, the
    resolved config), else TOML whose relative paths are made absolute against its folder."""
    if source.endswith(".json"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ConfigError(f"{source}: JSON syntax: {err}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: a config is a JSON object")
        return parse_config(data, source)
    return parse_config(_resolve_paths(parse_toml(text, source), Path(source).parent), source)
