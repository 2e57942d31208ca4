#!/usr/bin/env python3
"""Does a misbehaving control-socket client change a real-time run's latency? (issue 12)

In one invocation, realtime sessions through ``hilctl daemon`` against ``python -m
firmware_sim --clock realtime`` (separate processes, udp_multicast on the ff11 group),
alternately quiet and abused, each with a fresh firmware_sim so that its latency figures
(FBG frame sent → the DriveCommand answering it received, both stamped at firmware_sim)
are the run's own. The abuse, connected for the whole run: a client that sent requests and
never reads its replies; one that sends a line with no end (10 MB, dropped, and again);
one that sends half a line and stops (dropped after 2 s, and again); a crowd of 40 idle
connections (evicting each other down to the limit of 16); and a status poller at 20 Hz,
as a live view would be.

Writes docs/control-socket.md (and prints it).

Usage: python tools/control_socket_load.py [--pairs 3] [--seconds 8] [--json] [--out FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from hilctl.devtools.docs import generated_by

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hilctl.config import HilctlConfig  # noqa: E402
from hilctl.devtools.faultbench import fault_config  # noqa: E402
from hilctl.experiments.fwsim_process import FirmwareSim  # noqa: E402
from hilctl.service.control_socket import request, submit  # noqa: E402


def _abuse(sock: str, stop: threading.Event) -> list[threading.Thread]:
    def deaf() -> None:
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(sock)
        c.sendall(b'{"cmd": "status"}\n' * 200)  # ~100 kB of replies it never reads
        stop.wait()
        c.close()

    def endless_line() -> None:
        while not stop.is_set():
            with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX) as c:
                c.connect(sock)
                c.settimeout(1.0)
                c.sendall(b"x" * 10_000_000)
            stop.wait(1.0)

    def half_line() -> None:
        while not stop.is_set():
            with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX) as c:
                c.connect(sock)
                c.sendall(b'{"cmd": "sta')
                stop.wait(3.0)  # the daemon drops it after 2 s

    def crowd() -> None:
        conns = []
        for _ in range(40):
            with contextlib.suppress(OSError):
                c = socket.socket(socket.AF_UNIX)
                c.connect(sock)
                conns.append(c)
        stop.wait()
        for c in conns:
            c.close()

    def poller() -> None:
        while not stop.is_set():
            with contextlib.suppress(Exception):
                request(sock, {"cmd": "status"}, timeout_s=1.0)
            stop.wait(0.05)

    threads = [threading.Thread(target=f, daemon=True) for f in
               (deaf, endless_line, half_line, crowd, poller)]  # fmt: skip
    for t in threads:
        t.start()
    return threads


def one_run(seconds: float, abused: bool) -> dict[str, Any]:
    data = fault_config("sigkill", tolerant=True).model_dump()
    data["insertion"].update(depth_mm=2.0 * seconds, speed_mm_s=2.0)
    data["seeds"].update(depths_mm=[seconds, 2.0 * seconds])
    data["plan"].update(force_stop_depth_mm=1.5 * seconds)
    with tempfile.TemporaryDirectory() as tmp:
        sock = f"{tmp}/hilctl.sock"
        data["daemon"].update(socket_path=sock, out_dir=f"{tmp}/runs")
        cfg = HilctlConfig.model_validate(data)
        path = Path(tmp) / "daemon.json"
        path.write_text(cfg.model_dump_json(), encoding="utf-8")
        session = Path(tmp) / "s.toml"
        session.write_text(
            f'[session]\nname = "load"\nconfig = "{path}"\nrepetitions = 1\nclock = "realtime"\n'
            '[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
            encoding="utf-8",
        )
        stop = threading.Event()
        with FirmwareSim(cfg, "realtime") as sim:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "hilctl", "daemon", "--config", str(path)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
            try:
                _until(lambda: _state(sock) == "idle", 60.0)
                threads = _abuse(sock, stop) if abused else []
                time.sleep(0.5 if abused else 0.0)
                reply = submit(sock, session)
                assert reply["ok"], reply
                _until(lambda: bool(_status(sock).get("last_session")), 10 * seconds + 60)
                result = _status(sock)["last_session"]["result"]
                dropped = _status(sock)["control_socket"]["dropped"]
            finally:
                stop.set()
                daemon.terminate()
                daemon.wait(timeout=30)
            for t in threads:
                t.join(timeout=5)
        lat = sim.report["latency"]
    return {"abused": abused, "result": result, "clients_dropped": dropped, **lat}


def _status(sock: str) -> dict[str, Any]:
    try:
        return request(sock, {"cmd": "status"}, timeout_s=2.0)
    except Exception:
        return {}


def _state(sock: str) -> str:
    return str(_status(sock).get("state", ""))


def _until(cond: Any, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.1)
    raise RuntimeError("timed out")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3, help="quiet/abused pairs (default 3)")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each run (8)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--out", default=str(ROOT / "docs" / "control-socket.md"))
    args = ap.parse_args()
    runs = [one_run(args.seconds, abused) for _ in range(args.pairs) for abused in (False, True)]

    def med(abused: bool, key: str) -> float:
        return statistics.median(r[key] for r in runs if r["abused"] == abused)

    summary = {
        key: {"quiet": med(False, key), "abused": med(True, key)}
        for key in ("latency_us_p50", "latency_us_p99", "latency_us_max", "missed_cycles", "frames")
    }
    out = {"runs": runs, "median": summary}
    if args.json:
        print(json.dumps(out))
        return 0
    lines = [
        "# The control socket under abuse does not touch the loop",
        "",
        generated_by(
            f"python tools/control_socket_load.py --pairs {args.pairs} --seconds {args.seconds:g}"
        )
        + " Realtime sessions through `hilctl daemon` against `python -m "
        "firmware_sim --clock realtime` (separate processes, udp_multicast on the ff11 group), "
        "a fresh firmware_sim for each run so that its latency figures (FBG frame sent → the "
        "DriveCommand answering it received, both stamped at firmware_sim) are that run's own; "
        "quiet and abused alternately, in one invocation (this VM's speed moves by ±25 % over "
        "an hour). Abused: connected for the whole run, a client that sent 200 requests and "
        "never reads its replies, one that sends a 10 MB line (dropped at 64 KiB, and again "
        "every second), one that sends half a line and stops (dropped after 2 s, and again), "
        "40 idle connections (evicting each other down to the limit of 16), and a status "
        "poller at 20 Hz. Silence limits widened (stall-tolerant) so that every run lasts.",
        "",
        "| run | abused | result | frames | missed | p50 µs | p99 µs | max µs | dropped |",
        "|---|---|---|---|---|---|---|---|---|",
        *[
            f"| {i} | {'yes' if r['abused'] else 'no'} | {r['result']} | {r['frames']} | "
            f"{r['missed_cycles']} | {r['latency_us_p50']:.0f} | {r['latency_us_p99']:.0f} | "
            f"{r['latency_us_max']:.0f} | {r['clients_dropped']} |"
            for i, r in enumerate(runs, 1)
        ],
        "",
        "| median | quiet | abused | abused / quiet |",
        "|---|---|---|---|",
        *[
            f"| {key} | {v['quiet']:.0f} | {v['abused']:.0f} | "
            f"{v['abused'] / v['quiet'] if v['quiet'] else float('nan'):.2f} |"
            for key, v in summary.items()
        ],
        "",
        "The control socket is served from a thread of its own, every socket is non-blocking "
        "and every client has bounded buffers (`hilctl/service/control_socket.py`).",
        "",
    ]
    text = "\n".join(lines)
    Path(args.out).write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
