"""``hilctl daemon``, ``session submit|status|abort`` and ``fault-reset``: the service and
its clients."""

from __future__ import annotations

import argparse
import sys

from hilctl.cli.common import print_json, socket_path


def cmd_session_client(args: argparse.Namespace) -> int:
    """``session submit|status|abort``: one request to the daemon's socket."""
    import os

    from hilctl.service.control_socket import request

    if args.session_command == "submit":
        req = {"cmd": "submit", "session": os.path.abspath(args.session)}
        if args.out:
            req["out"] = os.path.abspath(args.out)
    else:
        req = {"cmd": args.session_command}
    reply = request(socket_path(args), req)
    if args.json or args.session_command == "status":
        print_json(reply)
    elif reply.get("ok"):
        print(f"{args.session_command}: ok" + (f", {reply['dir']}" if "dir" in reply else ""))
    if not reply.get("ok"):
        print(f"hilctl: error: {reply.get('error', 'refused')}", file=sys.stderr)
        return 1
    return 0


def cmd_fault_reset(args: argparse.Namespace) -> int:
    """``fault-reset``: ask the daemon to clear the end effector's latched faults, then wait
    (up to 3 s) until the end effector reports none."""
    import time

    from hilctl.service.control_socket import request

    sock = socket_path(args)
    reply = request(sock, {"cmd": "fault_reset"})
    if not reply.get("ok"):
        print(f"hilctl: error: {reply.get('error', 'refused')}", file=sys.stderr)
        return 1
    was = reply.get("latched_faults") or []
    end = time.monotonic() + 3.0
    latched: list[str] = list(was)
    while time.monotonic() < end:
        ee = request(sock, {"cmd": "status"}).get("end_effector") or {}
        latched = list(ee.get("latched_faults") or [])
        if ee.get("seen") and not latched:
            break
        time.sleep(0.1)
    out = {"ok": not latched, "cleared": was, "latched_faults": latched}
    if args.json:
        print_json(out)
    elif latched:
        print(
            f"hilctl: error: still latched after the reset: {', '.join(latched)}", file=sys.stderr
        )
    else:
        print(
            "fault reset: the end effector reports no latched faults"
            + (f" (cleared {', '.join(was)})" if was else "")
        )
    return 0 if not latched else 1


def cmd_daemon(args: argparse.Namespace) -> int:
    from hilctl.service import logs
    from hilctl.service.daemon import Daemon

    logs.configure()
    return Daemon(args.config).serve()
