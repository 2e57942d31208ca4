"""``hilctl drive identify``: the drive measured through the daemon, as a drive-identify
session (supervised like every run), and the ``[drive]`` override and gains it implies."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from hilctl.cli.common import print_json
from hilctl.cli.doctor import config_path
from hilctl.config import load_config, read_text
from hilctl.errors import RunFailed

#: The session the command submits: one drive-identify run against the end effector.
SESSION_TEXT = """\
[session]
name = "drive-identify"
kind = "drive-identify"
clock = "realtime"
"""
#: How long past the excitation's planned time the command waits for the session (s).
WAIT_MARGIN_S = 120.0
#: How often the daemon's status is asked while waiting (s).
POLL_S = 0.2


def cmd_drive_identify(args: argparse.Namespace) -> int:
    from hilctl.control.controllers import excitation  # lazy: loaded when the command runs
    from hilctl.control.drive_identification import KEY, override_toml  # lazy: when it runs
    from hilctl.experiments.session import Submission  # lazy: loaded when the command runs
    from hilctl.service.control_socket import request  # lazy: loaded when the command runs

    path = config_path(args.config)
    cfg = load_config(path)
    sock = args.socket or cfg.daemon.socket_path
    submission = Submission(
        str(path.parent / "drive-identify.toml"), SESSION_TEXT, str(path), read_text(path)
    )
    reply = request(sock, {"cmd": "submit", **submission.as_request()})
    if not reply.get("ok"):  # refused (busy, not ready, a latched fault): it was asked
        raise RunFailed(f"drive identify: refused: {reply.get('error', 'refused')}")
    root, number = Path(reply["dir"]), reply["number"]
    if not args.json:
        print(f"drive identify: running ({root})", file=sys.stderr)
    last = _wait(sock, number, excitation(cfg).planned_s + WAIT_MARGIN_S)
    ident = _result(root, KEY)
    if ident is None or not ident.get("ok"):
        why = (ident or {}).get("failure") or str(last.get("result", "no result"))
        raise RunFailed(f"drive identify: not identified: {why} (no config written)")
    if args.out:
        Path(args.out).write_text(override_toml(ident), encoding="utf-8")
    if args.json:
        print_json({k: v for k, v in ident.items() if k != "excitation"} | {"dir": str(root)})
    else:
        print(_text(ident, cfg.drive.model_dump(), override_toml(ident), args.out))
    return 0


def _wait(sock: str, number: int, timeout_s: float) -> dict[str, Any]:
    """The session numbered ``number``, once the daemon says it ended."""
    from hilctl.service.control_socket import request  # lazy: when it runs

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = request(sock, {"cmd": "status"}, timeout_s=2.0)
        last = status.get("last_session")
        if isinstance(last, dict) and last.get("number") == number:
            return last
        time.sleep(POLL_S)
    raise RunFailed(
        f"drive identify: the session did not end within {timeout_s:.0f} s "
        "(hilctl session status says where it is; no config written)"
    )


def _result(root: Path, key: str) -> dict[str, Any] | None:
    meta = root / "drive-identify" / "meta.json"
    try:
        result = json.loads(meta.read_text(encoding="utf-8")).get("result", {})
    except (OSError, ValueError):
        return None
    got = result.get(key)
    return got if isinstance(got, dict) else None


def _text(ident: dict[str, Any], drive: dict[str, Any], override: str, out: str | None) -> str:
    rows = [f"{'':28} {'identified':>18} {'config':>9}"]
    for key in ("time_constant_ms", "dead_time_ms", "contact_stiffness_n_per_mm",
                "load_cell_offset_n"):  # fmt: skip
        value = f"{ident[key]:.3f} ± {ident[key + '_sd']:.2g}"
        rows.append(f"{key:28} {value:>18} {drive.get(key, float('nan')):>9g}")
    rows.append(f"{'force_n_max':28} {ident['force_n_max']:>18.3f}")
    gains = ident["gains"]
    rows += ["", f"{'gains':28} {'current':>10} {'identified':>10}"]
    for who, label in (("pid", "PID (SIMC)"), ("rl_apid_initial", "RL-APID initial")):
        for k in ("k_p", "k_i"):
            a, b = gains["current"][who][k], gains["identified"][who][k]
            rows.append(f"{label + ' ' + k.upper():28} {a:>10.4g} {b:>10.4g}")
    where = f"written to {out}" if out else "to paste into the config"
    return "\n".join([*rows, "", f"[drive] override ({where}):", override.rstrip()])
