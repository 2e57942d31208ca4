"""``hilctl bench soak``'s verdicts from known sessions: what counts as done, as stopped for
the injected reason, as growth (from the 5th session on), and when the last sessions'
latency is no worse than the first ones'."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from hilctl.devtools.soak import GROWTH_FROM_SESSION, _figures


def _session(n: int, result: str = "complete", rss: float = 200.0, fds: int = 30) -> dict[str, Any]:
    return {"n": n, "result": result, "recording": "" if result == "complete" else
            "rl-apid-01: meta.json: not complete", "wall_s": 8.0, "steal_pct": 1.0,
            "rss_mb": rss, "fds": fds, "threads": 12}  # fmt: skip


def _soak(p99: list[float], sessions: list[dict[str, Any]]) -> dict[str, Any]:
    operator = SimpleNamespace(asked=10, answered=10, slowest_s=0.05, rss_mb_max=230.0,
                               locked_mb_max=700.0, recorder_rss_mb_max=150.0)  # fmt: skip
    fw = {"latency_by_track": [{"answered": 4000, "latency_us_p99": v, "missed_cycles": 9}
                               for v in p99]}  # fmt: skip
    return _figures(sessions, {"rss_mb": 190.0}, operator, 1, fw, 20.0)  # type: ignore[arg-type]


def test_growth_counts_from_the_fifth_session_and_the_abort_is_not_a_failure() -> None:
    sessions = [_session(n, rss=150.0 + n) for n in range(1, 13)]
    sessions[7] = _session(8, "fault at RUN: aborted by the operator", rss=158.0)
    sessions[10] = _session(11, "fault at RUN: no drive status for 200 ms", rss=161.0)
    out = _soak([1000.0] * 12, sessions)
    assert out["sessions"] == 12 and out["sessions_done"] == 10
    assert out["sessions_stopped_as_injected"] == 1
    assert out["sessions_other"] == ["11: fault at RUN: no drive status for 200 ms"]
    assert out["recordings_complete"] == 10
    assert out["recordings_incomplete"][0] == "8: rl-apid-01: meta.json: not complete"
    assert out["rss_growth_mb"] == 12 - GROWTH_FROM_SESSION  # 162 − 155, not 162 − 151
    assert out["fd_growth"] == 0 and out["thread_growth"] == 0


def test_the_last_ten_may_be_faster_than_the_first_ten_but_not_slower() -> None:
    sessions = [_session(n) for n in range(1, 21)]
    first = [1500.0, 3000.0, 2000.0, 1800.0, 2500.0, 1600.0, 2200.0, 1700.0, 2100.0, 1900.0]
    faster = _soak(first + [1200.0] * 10, sessions)
    assert faster["latency_us_p99_first10_range"] == [1500.0, 3000.0]
    assert faster["latency_last10_within_first10"] is True
    slower = _soak(first + [3100.0] * 10, sessions)
    assert slower["latency_us_p99_last10"] == 3100.0
    assert slower["latency_last10_within_first10"] is False
