"""The measured documents in docs/: each tool owns a marked section of a file and replaces
only that, so that two tools can write one document (docs/results.md)."""

from __future__ import annotations

from pathlib import Path


def replace_section(path: Path, name: str, text: str, title: str = "") -> None:
    """``text`` between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` in ``path``
    (appended with its markers if absent; the file made with ``title`` if missing)."""
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    old = path.read_text(encoding="utf-8") if path.exists() else (f"{title}\n\n" if title else "")
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        _, tail = rest.split(end, 1)
        new = head + block + tail.lstrip("\n")
    else:
        new = old.rstrip("\n") + ("\n\n" if old.strip() else "") + block
    path.write_text(new, encoding="utf-8")
