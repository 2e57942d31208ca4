"""``hilctl bench soak``: days on the lab PC, in minutes. The daemon beside ``python -m
firmware_sim --clock realtime`` (:class:`~.lab.Lab`), real-time sessions submitted back to
back, an operator polling ``status`` meanwhile, one session aborted mid-insertion and the
latch it leaves reset, for a bounded time.

Each session is one 20 mm insertion at 5 mm/s, with its report. After each: the daemon's
resident and locked memory, open fds and threads (from /proc), the run's files checked (its
meta.json complete, run.mcap closed whole and read back by the ordinary MCAP reader), then
removed, so that a night's soak does not fill the disk. The loop latency of each session is
firmware_sim's (spec §7's, per needle track). The silence timeouts are the stall-tolerant
ones (100–200 ms): the soak is about what accumulates, the fault table about the timeouts.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hilctl.config import HilctlConfig
from hilctl.devtools.lab import Lab, lab_config
from hilctl.provenance import revision

#: The session's insertion, and where the abort comes.
DEPTH_MM, SPEED_MM_S = 20.0, 5.0
ABORT_AT_SESSION, ABORT_DEPTH_MM = 8, 8.0
#: Growth is counted from this session on (the first ones fill caches and pools).
GROWTH_FROM_SESSION = 5
#: The operator's status polls, and the daemon's memory sampled, this often (s).
POLL_S, SAMPLE_S = 0.5, 1.0


#: The first line of a mapping in /proc/PID/smaps: "start-end perms offset dev inode [path]".
_MAPPING = re.compile(r"^[0-9a-f]+-[0-9a-f]+ ")


def rss_by_mapping(pid: int, top: int = 8) -> dict[str, float]:
    """What holds a process's resident memory (MB): its heap, its anonymous mappings, and
    each file it maps (a shared library, by name), the largest ``top`` and the rest."""
    by: dict[str, int] = {}
    name = "[anon]"
    with open(f"/proc/{pid}/smaps", encoding="utf-8") as f:
        for line in f:
            if _MAPPING.match(line):
                parts = line.split(maxsplit=5)
                name = os.path.basename(parts[5].strip()) if len(parts) > 5 else "[anon]"
            elif line.startswith("Rss:"):
                by[name] = by.get(name, 0) + int(line.split()[1])
    ranked = sorted(by.items(), key=lambda kv: -kv[1])
    out = {k: v / 1024 for k, v in ranked[:top]}
    out["the rest"] = sum(v for _, v in ranked[top:]) / 1024
    return out


def proc_figures(pid: int) -> dict[str, float]:
    """A process's resident and locked memory (MB), open fds and threads, from /proc."""
    fields = {}
    with open(f"/proc/{pid}/status", encoding="utf-8") as f:
        for line in f:
            key, _, value = line.partition(":")
            fields[key] = value.split()
    return {
        "rss_mb": int(fields["VmRSS"][0]) / 1024,
        "locked_mb": int(fields.get("VmLck", ["0"])[0]) / 1024,
        "threads": int(fields["Threads"][0]),
        "fds": len(os.listdir(f"/proc/{pid}/fd")),
    }


class _Operator(threading.Thread):
    """Someone at the keyboard: ``status`` every POLL_S; how many were answered, the
    slowest; and the daemon's memory every SAMPLE_S (its maximum)."""

    def __init__(self, lab: Lab) -> None:
        super().__init__(name="soak-operator", daemon=True)
        self.lab = lab
        self.asked = self.answered = 0
        self.slowest_s = 0.0
        self.rss_mb_max = self.locked_mb_max = self.recorder_rss_mb_max = 0.0
        self.stop = threading.Event()

    def run(self) -> None:
        sampled = 0.0
        while not self.stop.wait(POLL_S):
            t = time.monotonic()
            self.asked += 1
            status: dict[str, Any] = {}
            with contextlib.suppress(Exception):
                status = self.lab.status()
                self.answered += bool(status.get("ok"))
            self.slowest_s = max(self.slowest_s, time.monotonic() - t)
            if t - sampled >= SAMPLE_S and self.lab.daemon is not None:
                sampled = t
                with contextlib.suppress(OSError, KeyError):
                    d = proc_figures(self.lab.daemon.pid)
                    self.rss_mb_max = max(self.rss_mb_max, d["rss_mb"])
                    self.locked_mb_max = max(self.locked_mb_max, d["locked_mb"])
                    pid = (status.get("recorder") or {}).get("pid")
                    if pid:
                        r = proc_figures(int(pid))
                        self.recorder_rss_mb_max = max(self.recorder_rss_mb_max, r["rss_mb"])


def _recording_problem(run: Path) -> str:
    """What keeps a run's recording from being whole ("" if nothing): meta.json must say it
    is complete, and the ordinary reader open the file and find a cycle message per row of
    cycles.csv."""
    from mcap.reader import make_reader  # lazy: read back only here

    from hilctl.recording import topics  # lazy: as above

    try:
        meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
        with (run / "run.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as err:
        return f"{run.name}: {type(err).__name__}: {err}"
    if not meta["recording"]["complete"]:
        return f"{run.name}: meta.json: {meta['recording'].get('note') or 'not complete'}"
    if summary is None or summary.statistics is None:
        return f"{run.name}: run.mcap has no summary"
    counts = summary.statistics.channel_message_counts
    cycles = sum(n for i, n in counts.items() if summary.channels[i].topic == topics.CYCLE)
    if not cycles == meta["rows"] > 0:
        return f"{run.name}: {cycles} cycle messages for {meta['rows']} rows"
    return ""


def host_cpu_times() -> tuple[int, int]:
    """This machine's CPU time so far (jiffies): all of it, and what the hypervisor stole."""
    with open("/proc/stat", encoding="utf-8") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    steal = fields[7] if len(fields) > 7 else 0
    return sum(fields[:8]), steal


def _spread(values: list[float]) -> tuple[float, float]:
    return (min(values), max(values)) if values else (float("nan"), float("nan"))


def bench_soak(
    cfg: HilctlConfig | None = None,
    minutes: float = 20.0,
    work: Path | None = None,
    say: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True),
) -> dict[str, Any]:
    """The soak; its figures (the README's ``bench soak`` keys). ``cfg``: the daemon's
    real-time priority and memory lock are taken from it (the nominal values: FIFO 50,
    locked, where permitted); ``work``: where the lab lives (a temporary directory)."""
    tmp = None
    if work is None:
        tmp = tempfile.mkdtemp(prefix="hilctl-soak-")
        work = Path(tmp)
    base = cfg or HilctlConfig()
    soak_cfg = lab_config(
        work, depth_mm=DEPTH_MM, speed_mm_s=SPEED_MM_S, privileged=True,
        daemon={"realtime_priority": base.daemon.realtime_priority,
                "lock_memory": base.daemon.lock_memory},
    )  # fmt: skip
    sessions: list[dict[str, Any]] = []
    held: dict[str, dict[str, float]] = {}
    try:
        with Lab(work, soak_cfg) as lab:
            assert lab.daemon is not None
            idle = proc_figures(lab.daemon.pid)
            held["idle"] = rss_by_mapping(lab.daemon.pid)
            operator = _Operator(lab)
            operator.start()
            session = lab.session("soak")
            deadline = time.monotonic() + minutes * 60.0
            resets = 0
            try:
                while time.monotonic() < deadline:
                    sessions.append(_one(lab, session, len(sessions) + 1))
                    s = sessions[-1]
                    if s["result"] != "complete":  # the abort's latch, or a stall's stop
                        lab.fault_reset()
                        resets += 1
                    say(
                        f"soak: session {s['n']}: {s['result'][:60]}; rss {s['rss_mb']:.0f} MB, "
                        f"fds {s['fds']}, threads {s['threads']}"
                    )
            finally:
                operator.stop.set()
                operator.join(timeout=5)
            held["after the last session"] = rss_by_mapping(lab.daemon.pid)
        fw = lab.sim_report
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return {**_figures(sessions, idle, operator, resets, fw, minutes), "rss_mb_by_mapping": held}


def _one(lab: Lab, session: Path, n: int) -> dict[str, Any]:
    """One session to its end (aborted mid-insertion if it is the ABORT_AT_SESSION-th), its
    files checked and removed, and the daemon's figures after it."""
    t0 = time.monotonic()
    cpu0 = host_cpu_times()
    reply = lab.submit(session)
    if not reply.get("ok"):  # a latch the reset has not cleared yet, say: try again later
        time.sleep(1.0)
        out = {"n": n, "result": f"refused: {reply.get('error')}", "recording": "no run"}
        return {**out, "wall_s": 0.0, "steal_pct": 0.0, **proc_figures(lab.daemon.pid)}  # type: ignore[union-attr]
    if n == ABORT_AT_SESSION:
        lab.wait_state("running", 30.0)

        def deep() -> bool:
            now = lab.status()
            run = now.get("run_now") or {}
            mine = now.get("session_dir") == reply["dir"] and run.get("state") == "active"
            return mine and (run.get("depth_mm") or 0) >= ABORT_DEPTH_MM

        with contextlib.suppress(RuntimeError):  # the run ended first: nothing to abort
            lab.wait(deep, "the depth to abort at", 60.0)
            lab.ask("abort")
    status = lab.wait_session_end(reply, 300.0)
    root = Path(reply["dir"])
    cpu1 = host_cpu_times()
    runs = [p for p in root.iterdir() if p.is_dir()]
    problems = [why for r in runs if (why := _recording_problem(r))]
    shutil.rmtree(root, ignore_errors=True)
    assert lab.daemon is not None
    return {
        "n": n,
        "result": status["last_session"]["result"],
        "recording": "; ".join(problems) if runs else "no run",  # "": every one whole
        "wall_s": time.monotonic() - t0,
        # The share of the machine's CPU time the hypervisor took while the session ran.
        "steal_pct": 100.0 * (cpu1[1] - cpu0[1]) / max(1, cpu1[0] - cpu0[0]),
        **proc_figures(lab.daemon.pid),
    }


def _figures(
    sessions: list[dict[str, Any]],
    idle: dict[str, float],
    operator: _Operator,
    resets: int,
    fw: dict[str, Any],
    minutes: float,
) -> dict[str, Any]:
    done = [s for s in sessions if s["result"] == "complete"]
    injected = [s for s in sessions if "aborted by the operator" in s["result"]]
    others = [s for s in sessions if s not in done and s not in injected]
    tracks = fw.get("latency_by_track") or []
    p99 = [float(t["latency_us_p99"]) for t in tracks if t.get("answered")]
    missed = [int(t["missed_cycles"]) for t in tracks if t.get("answered")]
    first, last = p99[:10], p99[-10:]
    since = [s for s in sessions if s["n"] >= GROWTH_FROM_SESSION]
    grown = (since[-1], since[0]) if len(since) >= 2 else None
    last_median = statistics.median(last) if last else float("nan")
    lo, hi = _spread(first)
    return {
        "revision": revision(),
        "minutes": minutes,
        "sessions": len(sessions),
        "sessions_done": len(done),
        "sessions_stopped_as_injected": len(injected),
        "sessions_other": [f"{s['n']}: {s['result']}" for s in others],
        "recordings_complete": sum(not s["recording"] for s in sessions),
        "recordings_incomplete": [
            f"{s['n']}: {s['recording']}" for s in sessions if s["recording"]
        ],
        "host_steal_pct_by_session": [round(s["steal_pct"], 2) for s in sessions],
        "session_ran": [s["recording"] != "no run" for s in sessions],
        "session_wall_s_median": statistics.median(s["wall_s"] for s in sessions)
        if sessions
        else None,
        "fault_resets": resets,
        "status_polls": operator.asked,
        "status_answered": operator.answered,
        "status_slowest_ms": operator.slowest_s * 1e3,
        "rss_mb_idle": idle["rss_mb"],
        "rss_mb_after_first": sessions[0]["rss_mb"] if sessions else None,
        "rss_mb_max": operator.rss_mb_max,
        "locked_mb_max": operator.locked_mb_max,
        "recorder_rss_mb_max": operator.recorder_rss_mb_max,
        "rss_growth_mb": grown[0]["rss_mb"] - grown[1]["rss_mb"] if grown else None,
        "fd_growth": grown[0]["fds"] - grown[1]["fds"] if grown else None,
        "thread_growth": grown[0]["threads"] - grown[1]["threads"] if grown else None,
        "growth_from_session": GROWTH_FROM_SESSION,
        "latency_us_p99_by_session": p99,
        "missed_cycles_by_session": missed,
        "latency_us_p99_first10": statistics.median(first) if first else None,
        "latency_us_p99_first10_range": [lo, hi],
        "latency_us_p99_last10": last_median,
        # Within the spread, or under it: a soak looks for what gets worse.
        "latency_last10_within_first10": bool(first and last_median <= hi),
        "firmware_sim_heartbeat_trips": fw.get("heartbeat_trips"),
        "firmware_sim_watchdog_trips": fw.get("watchdog_trips"),
        "firmware_sim_missed_cycles": (fw.get("latency") or {}).get("missed_cycles"),
    }
