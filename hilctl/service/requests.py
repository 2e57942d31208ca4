"""The control socket's protocol: one JSON object per line in, one JSON reply per line out
(docs/control-socket.md). Parsing and the checks of a request's fields are here; what a
request does is the daemon's.

    {"cmd": "submit", "session": {"file": NAME, "text": TOML},
                      "scenario": {"file": NAME, "text": TOML}, "out": "/abs/dir"}
    {"cmd": "status"}
    {"cmd": "abort"}
    {"cmd": "fault_reset"}

A submit carries the files' texts, read by the client (``Submission.read``): the daemon
opens no path a client names, and writes only under its ``[daemon] out_dir`` (``out``, if
given, must lie there).

A malformed request gets ``{"ok": false, "error": "..."}``, never an exception.
"""

from __future__ import annotations

import json
import os
from typing import Any

from hilctl.experiments.session import Submission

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


def submission(req: dict[str, Any], out_dir: str) -> tuple[Submission, str] | Reply:
    """A submit's session and the directory its runs go to, or the reply that refuses
    them: ``out`` must lie within ``out_dir`` (the one tree the daemon writes)."""
    try:
        sub = Submission.from_request(req)
    except ValueError as err:
        return refused(str(err))
    out = req.get("out") or out_dir
    if not isinstance(out, str) or not os.path.isabs(out):
        return refused(f'"out" must be an absolute directory path (got {out!r})')
    root, wanted = os.path.realpath(out_dir), os.path.realpath(out)
    if os.path.commonpath([root, wanted]) != root:
        return refused(f"out {out!r} is outside the daemon's out_dir ({out_dir})")
    return sub, wanted
