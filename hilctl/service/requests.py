"""The control socket's protocol: one JSON object per line in, one JSON reply per line out
(docs/control-socket.md). Parsing and the checks of a request's fields are here; what a
request does is the daemon's.

    {"cmd": "submit", "session": "/abs/path.toml", "out": "/abs/dir"}  (out optional)
    {"cmd": "status"}
    {"cmd": "abort"}
    {"cmd": "fault_reset"}

A malformed request gets ``{"ok": false, "error": "..."}``, never an exception.
"""

from __future__ import annotations

import json
import os
from typing import Any

COMMANDS = ("submit", "status", "abort", "fault_reset")
Reply = dict[str, Any]


def refused(error: str) -> Reply:
    return {"ok": False, "error": error}


def parse(line: bytes) -> tuple[str, dict[str, Any]] | Reply:
    """A request line → (cmd, request), or the reply that refuses it."""
    try:
        req = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        return refused(f"malformed request: not JSON ({err})")
    if not isinstance(req, dict):
        return refused("malformed request: expected a JSON object")
    cmd = req.get("cmd")
    if cmd not in COMMANDS:
        return refused(f"unknown cmd {cmd!r}: expected one of {', '.join(COMMANDS)}")
    return str(cmd), req


def submit_paths(req: dict[str, Any], default_out: str) -> tuple[str, str] | Reply:
    """A submit's session file and output directory, or the reply that refuses them."""
    path, out = req.get("session"), req.get("out") or default_out
    if not isinstance(path, str) or not path:
        return refused('submit needs "session": the session file\'s path')
    if not isinstance(out, str):
        return refused('"out" must be a directory path')
    if not os.path.isabs(path):
        return refused(f"session path {path!r} must be absolute")
    return path, out
