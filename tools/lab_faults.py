#!/usr/bin/env python3
"""The lab PC's faults and the soak: writes their sections of docs/faults.md (and
faults-lab.json beside it). Each fault of ``hilctl/devtools/labfaults.py`` once, against
the service as the lab runs it; then ``hilctl bench soak`` (or its JSON, from a soak run
by hand).

Usage: python tools/lab_faults.py [--soak-minutes 20 | --soak-json FILE | --no-soak]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hilctl.devtools import labfaults
from hilctl.devtools.docs import generated_by, replace_section
from hilctl.devtools.faultbench import FAULTS_DOC_TITLE
from hilctl.devtools.soak import bench_soak

ROOT = Path(__file__).resolve().parents[1]


def _ms(value: float | None, where: str) -> str:
    return f"{value:.1f} ({where})" if value is not None else "—"


def _files(f: dict[str, Any]) -> str:
    """What a run's directory holds, in a table cell."""
    if not f:
        return "—"
    rec = f.get("recording") or {}
    mcap = (
        "summary readable"
        if f.get("mcap_summary")
        else f"no summary (its writer was killed: {f.get('mcap_error')}), read to its last chunk"
    )
    return (
        f"meta.json: {f['state']}, “{f['stop_reason']}”, complete {f['complete']}, "
        f"recording complete {rec.get('complete')}; INCOMPLETE: “{f['incomplete']}”; "
        f"run.mcap: {mcap}, {f['mcap_cycles_streamed']} cycles; {f['rows']} rows"
    )


def _row(r: dict[str, Any]) -> list[str]:
    """fault | zero-force command (ms) | hilctl's stop (ms) | what is said | files | then."""
    kind = r["fault"]
    zero = _ms(r.get("zero_force_ms"), r.get("measured_at", "—"))
    stop = _ms(r.get("hilctl_stop_ms"), "its log")
    if kind.startswith("disk full (lockstep)"):
        said = f"CLI: “{r['session_result']}” (exit {r['exit_code']}, {r['tracebacks']} tracebacks)"
        then = f"runs made: {', '.join(r['runs'])} (none after the stop)"
    elif kind.startswith("disk full"):
        said = f"session: “{r['session_result']}”"
        then = (
            f"next submit: “{r['refused']}”; with room again and a fault-reset: "
            f"{'taken' if r['taken_after_room'] else 'refused: ' + r['taken_error']}; "
            f"runs made: {', '.join(r['runs'])}; daemon up: {r['daemon_alive']}"
        )
    elif kind == "recorder killed":
        said = f"session: “{r['session_result']}”"
        then = (
            f"next session: “{r['next_session']}” with a new recorder "
            f"({r['recorder_restarted']}), its recording complete "
            f"{(r['next_files'].get('recording') or {}).get('complete')}"
        )
    elif kind.startswith("end effector reboot"):
        ee = r["end_effector"]
        said = (
            f"session: “{r['session_result']}”; status: rebooted {ee.get('rebooted')}, "
            f"identity {ee.get('identity')}"
        )
        after = (
            f"taken, “{r['next_session']}”"
            if r["taken_after_reset"]
            else f"refused: “{r['refused_after_reset']}”"
        )
        then = f"submit before a reset: “{r['refused']}”; after it: {after}"
    elif kind.endswith("held connections"):
        said = (
            f"status answered {r['status_answered']}, slowest {r['status_worst_ms']:.0f} ms; "
            f"submit ok {r['submit_ok']}, abort ok {r['abort_ok']}"
        )
        then = (
            f"idle connections dropped: {r['dropped']}; requests in the run's MCAP: "
            + ", ".join(f"{e.get('request')} by uid {e.get('uid')}" for e in r["recorded_requests"])
        )
        return [kind, "—", "—", said, "—", then]
    elif kind == "operator mistakes":
        said = (
            f"abort when idle: “{r['abort_idle']}”; a second submit: “{r['second_submit']}”; "
            f"fault-reset while running: “{r['fault_reset_running']}”"
        )
        then = (
            f"the session file changed on disk after submit: config.json says depth "
            f"{r['config_depth_mm']} mm, the run ended at {r['run_depth_final_mm'] or 0:.2f} mm"
        )
        return [kind, "—", "—", said, "—", then]
    else:
        raise ValueError(f"no row for {kind!r}")
    return [kind, zero, stop, said, _files(r.get("files") or {}), then]


def _generic(text: str) -> str:
    """A cell without the scenario's temporary directories and ports."""
    text = re.sub(r"/tmp/hilctl-[^\s,;)”]*", "DIR", text)
    return re.sub(r"127\.0\.0\.1:\d+", "127.0.0.1:PORT", text)


def _lab_section(results: list[dict[str, Any]]) -> str:
    lines = [
        "## The lab PC: the disk, the recorder, a reboot, a crowd, the operator",
        "",
        generated_by("python tools/lab_faults.py") + " Each scenario once, against "
        "`hilctl daemon` beside `python -m firmware_sim --clock realtime` as separate "
        "processes (`hilctl/devtools/lab.py`), except the lockstep disk, which is "
        "`hilctl session run`. The fault comes past "
        f"{labfaults.FAULT_DEPTH_MM:g} mm of depth. *Zero-force command*: from the fault to "
        "the first DriveCommand with Enable = 0 received by firmware_sim (CLOCK_MONOTONIC); "
        "*hilctl's stop*: to the daemon's `safe_stop` log line (wall clock, its log's "
        "resolution). Tests: `tests/service/test_lab_faults.py`, "
        "`tests/integration/test_disk_full.py`.",
        "",
        "| fault | zero-force command (ms) | hilctl's stop (ms) | what hilctl says "
        "| the run's files afterwards | then |",
        "|---|---|---|---|---|---|",
        *["| " + " | ".join(_generic(cell) for cell in _row(r)) + " |" for r in results],
    ]
    return "\n".join(lines)


def _soak_section(soak: dict[str, Any], command: str) -> str:
    def met(ok: bool) -> str:
        return "met" if ok else "**not met**"

    first_lo, first_hi = soak["latency_us_p99_first10_range"]
    rows = [
        ("sessions", f"{soak['sessions']} in {soak['minutes']:g} min", "≥ 50",
         met(soak["sessions"] >= 50)),
        ("done, or stopped as injected",
         f"{soak['sessions_done']} + {soak['sessions_stopped_as_injected']}; others: "
         f"{', '.join(soak['sessions_other']) or 'none'}", "all",
         met(not soak["sessions_other"])),
        ("recordings complete and readable", str(soak["recordings_complete"]),
         "every session's", met(soak["recordings_complete"] == soak["sessions"])),
        ("RSS idle / after the first session / max (MB)",
         f"{soak['rss_mb_idle']:.0f} / {soak['rss_mb_after_first']:.0f} / "
         f"{soak['rss_mb_max']:.0f}", "max ≤ 250", met(soak["rss_mb_max"] <= 250)),
        (f"RSS growth from session {soak['growth_from_session']} (MB)",
         f"{soak['rss_growth_mb']:+.1f}", "≤ 5", met(soak["rss_growth_mb"] <= 5)),
        ("fd / thread growth", f"{soak['fd_growth']} / {soak['thread_growth']}", "0 / 0",
         met(soak["fd_growth"] <= 0 and soak["thread_growth"] <= 0)),
        ("latency p99, median of the last 10 sessions (µs)",
         f"{soak['latency_us_p99_last10']:.0f}; first 10: {first_lo:.0f}–{first_hi:.0f}",
         "within the first 10's spread, or under it",
         met(soak["latency_last10_within_first10"])),
        ("status polls answered", f"{soak['status_answered']}/{soak['status_polls']}, "
         f"slowest {soak['status_slowest_ms']:.0f} ms", "all",
         met(soak["status_answered"] == soak["status_polls"])),
        ("firmware_sim heartbeat / watchdog trips",
         f"{soak['firmware_sim_heartbeat_trips']} / {soak['firmware_sim_watchdog_trips']}",
         "0 / 0 (the abort's stop is not a trip)",
         met(not soak["firmware_sim_heartbeat_trips"] and not soak["firmware_sim_watchdog_trips"])),
    ]  # fmt: skip
    held = soak["rss_mb_by_mapping"]
    after = held.get("after the last session") or {}
    ran_at = f" The soak ran at revision {soak['revision']}." if soak.get("revision") else ""
    lines = [
        "## The soak",
        "",
        generated_by(command) + ran_at + " Real-time sessions back to back (one 20 mm insertion at "
        "5 mm/s each, with its report), an operator polling `status` every 0.5 s, one "
        "session aborted mid-insertion and the latch reset; the daemon at SCHED_FIFO 50 with "
        "its memory locked (`hilctl/devtools/soak.py`). The latency is firmware_sim's, per "
        "needle track (spec §7).",
        "",
        "| figure | value | goal | |",
        "|---|---|---|---|",
        *[f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows],
        "",
        "What holds the daemon's resident memory (MB, /proc/PID/smaps), idle and after the "
        "last session. The memory lock is `mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)`: "
        f"a page is locked once touched, so the locked size ({soak['locked_mb_max']:.0f} MB, "
        "VmLck) counts mapped address space that was never touched and is not resident. "
        "libllvmlite is numba's compiler (the RL-APID and model kernels), loaded once.",
        "",
        "| mapping | idle | after the last session |",
        "|---|---|---|",
        *[
            f"| {name} | {mb:.1f} | {after.get(name, float('nan')):.1f} |"
            for name, mb in held["idle"].items()
        ],
        "",
        "Latency p99 per session (µs): "
        + ", ".join(f"{v:.0f}" for v in soak["latency_us_p99_by_session"]),
        "",
        "Missed cycles per session (of ~4000): "
        + ", ".join(str(v) for v in soak["missed_cycles_by_session"]),
    ]
    if steal := soak.get("host_steal_pct_by_session"):
        lines += ["", "CPU time the hypervisor stole per session (%, /proc/stat): "
                  + ", ".join(f"{v:.1f}" for v in steal)]  # fmt: skip
        p99 = soak["latency_us_p99_by_session"]
        # The latency's tracks are the runs: a session without a run has none.
        ran = [st for st, s in zip(steal, soak.get("session_ran", [True] * len(steal)),
                                   strict=False) if s]  # fmt: skip
        slow = [st for st, p in zip(ran, p99, strict=False) if p > first_hi]
        fast = [st for st, p in zip(ran, p99, strict=False) if p <= first_hi]
        if slow and fast:
            lines += ["", f"The {len(slow)} sessions whose p99 was above the first ten's "
                      f"worst ({first_hi:.0f} µs) lost a median {statistics.median(slow):.1f} % "
                      f"of the CPU to the hypervisor, the other {len(fast)} "
                      f"{statistics.median(fast):.2f} %."]  # fmt: skip
    if soak.get("recordings_incomplete"):
        lines += ["", "Recordings not whole: " + "; ".join(soak["recordings_incomplete"])]
    return "\n".join(lines)


def _write_raw(out: Path, raw: dict[str, Any]) -> None:
    out.with_name("faults-lab.json").write_text(
        json.dumps(raw, indent=1, default=str), encoding="utf-8"
    )


def _reboot_with_another_dbc(work: Path) -> dict[str, Any]:
    return labfaults.end_effector_reboot(work / "lab", labfaults.other_dbc_revision(work))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--soak-minutes", type=float, default=20.0)
    ap.add_argument("--soak-json", help="a soak's figures (hilctl bench soak --json > FILE)")
    ap.add_argument("--no-soak", action="store_true", help="the faults only")
    ap.add_argument("--from-json", help="render a faults-lab.json again, running nothing")
    ap.add_argument("--out", default=str(ROOT / "docs" / "faults.md"))
    args = ap.parse_args()
    out = Path(args.out)
    scenarios: list[tuple[str, Callable[[Path], dict[str, Any]]]] = [
        ("disk-lockstep", labfaults.disk_full_lockstep),
        ("disk-realtime", labfaults.disk_full_realtime),
        ("recorder", labfaults.recorder_killed),
        ("reboot", labfaults.end_effector_reboot),
        ("reboot-other-dbc", _reboot_with_another_dbc),
        ("crowd", labfaults.held_connections),
        ("operator", labfaults.operator_mistakes),
    ]
    if args.from_json:  # the tables again from the figures, e.g. after a change of wording
        raw = json.loads(Path(args.from_json).read_text(encoding="utf-8"))
        replace_section(out, "lab", _lab_section(raw["lab"]), title=FAULTS_DOC_TITLE)
        if "soak" in raw:
            command = f"hilctl bench soak --minutes {raw['soak']['minutes']:g} --json"
            replace_section(out, "soak", _soak_section(raw["soak"], command), FAULTS_DOC_TITLE)
        print(out.read_text(encoding="utf-8"))
        return 0
    results = []
    for name, scenario in scenarios:
        print(f"lab_faults: {name}", file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory(prefix=f"hilctl-{name}-") as tmp:
            results.append(scenario(Path(tmp)))
    raw: dict[str, Any] = {"lab": results}
    _write_raw(out, raw)  # kept, whatever the rendering below makes of it
    replace_section(out, "lab", _lab_section(results), title=FAULTS_DOC_TITLE)
    if not args.no_soak:
        if args.soak_json:
            soak = json.loads(Path(args.soak_json).read_text(encoding="utf-8"))
            command = f"hilctl bench soak --minutes {soak['minutes']:g} --json"
        else:
            soak = bench_soak(minutes=args.soak_minutes)
            command = f"python tools/lab_faults.py --soak-minutes {args.soak_minutes:g}"
        raw["soak"] = soak
        _write_raw(out, raw)
        replace_section(out, "soak", _soak_section(soak, command), title=FAULTS_DOC_TITLE)
    print(out.read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
