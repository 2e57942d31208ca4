"""JSON as hilctl writes it, everywhere (``--json``, meta.json, summary.json, replies): strict
JSON by orjson, a figure that is not a number (NaN or infinite: a run that had no such
figure) as null, numpy's arrays and scalars as their values, anything else (a path) as its
text."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import orjson

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def dumps(obj: Any, indent: bool = False) -> str:
    """``obj`` as one JSON text (indented by two spaces with ``indent``)."""
    option = _OPTIONS | (orjson.OPT_INDENT_2 if indent else 0)
    return orjson.dumps(obj, option=option, default=str).decode()


def write_json(path: Path, obj: Any) -> None:
    """``obj`` to ``path``, indented, with a final newline."""
    path.write_text(dumps(obj, indent=True) + "\n", encoding="utf-8")
