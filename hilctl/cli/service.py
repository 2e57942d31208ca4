"""``hilctl daemon``, ``session submit|status|abort`` and ``fault-reset``: the service and
its clients."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from rich.console import Console
from rich.live import Live
from rich.panel import Panel
from rich.table import Table

from hilctl.cli.common import print_json, socket_path
from hilctl.errors import HilctlError


def cmd_session_client(args: argparse.Namespace) -> int:
    """``session submit|status|abort``: one request to the daemon's socket. ``status``
    prints a short summary at a terminal and the daemon's JSON with ``--json`` or when
    its output is not a terminal (a pipe, a file), as git and systemctl do."""
    from hilctl.service.control_socket import request, submit  # lazy: loaded when it runs

    if args.session_command == "status" and getattr(args, "follow", False):
        return follow(socket_path(args))
    if args.session_command == "submit":
        # The files are read here, with the user's rights, and their texts sent: a mistake
        # in one is a line and exit status 2, before the daemon is asked anything.
        reply = submit(socket_path(args), args.session, args.out)
    else:
        reply = request(socket_path(args), {"cmd": args.session_command})
    if args.json or (args.session_command == "status" and not sys.stdout.isatty()):
        print_json(reply)
    elif args.session_command == "status" and reply.get("ok"):
        print(status_summary(reply))
    elif reply.get("ok"):
        print(f"{args.session_command}: ok" + (f", {reply['dir']}" if "dir" in reply else ""))
    if not reply.get("ok"):
        print(f"hilctl: error: {reply.get('error', 'refused')}", file=sys.stderr)
        return 1
    return 0


def status_summary(status: dict[str, object]) -> str:
    """``session status`` for a person: the daemon's state, the end effector, the session
    running or waiting, the last one, the live view."""

    def get(d: object, key: str) -> object:
        return d.get(key) if isinstance(d, dict) else None

    state = f"{status.get('state')}" + (f" ({status['detail']})" if status.get("detail") else "")
    ee = status.get("end_effector")
    if get(ee, "seen"):
        latched = get(ee, "latched_faults") or []
        faults = ", ".join(str(f) for f in latched) if isinstance(latched, list) else ""
        end_effector = f"drive {get(ee, 'drive_state')}, latched faults: {faults or 'none'}"
        if faults:
            end_effector += " (hilctl fault-reset once the rig is checked)"
    else:
        end_effector = "not heard on the bus"
    lines = [f"hilctl daemon (pid {status.get('pid')}): {state}", f"  end effector: {end_effector}"]
    if status.get("session_dir"):
        run = get(status.get("run_now"), "depth_mm")
        depth = f", depth {run:.1f} mm" if isinstance(run, int | float) else ""
        lines.append(f"  running: {status['session_dir']} {status.get('run') or ''}{depth}")
    if status.get("pending"):
        lines.append(f"  waiting to run: {status['pending']}")
    last = status.get("last_session")
    if isinstance(last, dict):
        lines.append(f"  last session: {last.get('dir')}: {last.get('result')}")
    url = get(status.get("live"), "url")
    lines.append(f"  live view: {url or 'off'}")
    return "\n".join(lines)


#: The follow panel's refresh rate (Hz): one status request each time.
FOLLOW_HZ = 10.0


def follow(sock: str) -> int:
    """``session status --follow``: the daemon's status as a live panel, refreshed at
    :data:`FOLLOW_HZ` through the control socket (the daemon answers from its socket thread,
    reading what the loop last recorded: the loop itself is asked nothing). Ctrl-C ends it
    (status 0); a daemon that goes away ends it with one line (status 1).

    Ctrl-C sets a flag that the loop reads between refreshes; it never raises
    KeyboardInterrupt into rich's Live. Raised at any instruction, inside Live's lock
    among them, it can leave the panel's exit waiting for good on its own refresh
    thread."""

    from hilctl.service.control_socket import request  # lazy: loaded when the command runs

    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    console = Console()
    try:
        with Live(console=console, refresh_per_second=FOLLOW_HZ, transient=False) as live:
            while not stop.is_set():
                try:
                    status = request(sock, {"cmd": "status"}, timeout_s=2.0)
                except (HilctlError, OSError) as err:
                    if stop.is_set():  # Ctrl-C cut the request short
                        break
                    live.stop()
                    print(f"hilctl: error: {sock}: {err}", file=sys.stderr)
                    return 1
                live.update(status_panel(status))
                stop.wait(1.0 / FOLLOW_HZ)
    finally:
        signal.signal(signal.SIGINT, previous)
    return 0


def status_panel(status: dict[str, object]) -> Panel:
    """The panel of one status reply."""

    def num(v: object, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, int | float) else "–"

    run = status.get("run_now") or {}
    assert isinstance(run, dict)
    live = status.get("live") or {}
    assert isinstance(live, dict)
    table = Table.grid(padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    rows = [
        ("state", f"{status.get('state')} {status.get('detail') or ''}".strip()),
        ("run", str(status.get("run") or "–")),
        ("loop", str(run.get("state", "–"))),
        ("depth", f"{num(run.get('depth_mm'), '.2f')} mm"),
        ("tip estimate", f"{num(run.get('tip_estimate_mm'), '+.3f')} mm"),
        ("F*", f"{num(run.get('force_reference_n'), '+.3f')} N"),
        ("measured force", f"{num(run.get('force_measured_n'), '+.3f')} N"),
        ("cycles", num(run.get("cycles"), "d")),
        ("late frames", num(run.get("late_frames"), "d")),
        ("overruns", num(run.get("overruns"), "d")),
        ("last fault", str(run.get("last_fault") or "none")),
        ("live view", str(live.get("url") or "off")),
    ]
    for k, v in rows:
        table.add_row(k, v)

    return Panel(table, title="hilctl", subtitle="Ctrl-C to leave")


def cmd_fault_reset(args: argparse.Namespace) -> int:
    """``fault-reset``: ask the daemon to clear the end effector's latched faults, then wait
    (up to 3 s) until the end effector reports none."""

    from hilctl.service.control_socket import request  # lazy: loaded when the command runs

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
    from hilctl.service import logs  # lazy: loaded when the command runs
    from hilctl.service.daemon import Daemon  # lazy: loaded when the command runs

    logs.configure()
    return Daemon(args.config).serve()
