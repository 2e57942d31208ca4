"""The real-time loop's overrun policy (hilctl/control/realtime.py): lateness is counted and
warned about at most once a second, the loop skips ahead, and only a silence longer than
``[loop] overrun_budget_ms`` (or the end effector's own watchdog) stops it."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

import numpy as np
import pytest

from hilctl.config import HilctlConfig
from hilctl.control.realtime import Overruns


def test_lateness_is_counted_and_warned_about_at_most_once_a_second() -> None:
    late = Overruns()
    late.woke(0, 0.0002)  # on time: nothing
    assert late.warning(0.0) is None
    late.woke(3, 0.0042, 0.0003)  # three periods skipped, 4.2 ms late, 0.3 ms of CPU
    late.late_frames += 3
    first = late.warning(10.0)
    assert first == {
        "overruns": 1, "late_frames": 3, "new_overruns": 1, "new_late_frames": 3,
        "longest_ms": 4.2,
    }  # fmt: skip
    late.woke(1, 0.0015, 0.0015)  # shorter: the longest stays the first
    assert late.warning(10.5) is None  # news, but within the second
    second = late.warning(11.0)
    assert second is not None and second["new_overruns"] == 1 and second["overruns"] == 2
    assert late.warning(13.0) is None  # no news: no warning
    assert late.as_dict() == {
        "overruns": 2, "late_ticks": 4, "late_frames": 3, "longest_overrun_ms": 4.2,
        "longest_overrun_cpu_ms": 0.3,
    }  # fmt: skip


#: The pause tests' pauses and the FBG silence budgets they run at. A pause within the
#: budget is 25 ms, more than a rule of 10 cycles would allow, at a budget of 100 ms: what
#: is left over is for the host's own stalls, which on a loaded 2-core machine can take
#: more than 25 ms. A pause beyond the budget is 100 ms, twice a 50 ms budget.
WITHIN_S, WITHIN_BUDGET_MS = 0.025, 100.0
BEYOND_S, BEYOND_BUDGET_MS = 0.1, 50.0


def _stall_tolerant(cfg: HilctlConfig, budget_ms: float) -> HilctlConfig:
    """``cfg`` with the FBG silence budget at ``budget_ms`` and the drive's watchdog and
    hilctl's drive-status silence rule at 60 ms, or at the budget if it is longer: the tests
    that use it try something else than those rules (tests/integration/test_faults.py tries
    them at their defaults), and at 20 ms this VM's own stalls, up to several ms at any time
    and more in its slow spells, stop a run now and then."""
    silence_ms = max(60.0, budget_ms)
    return cfg.model_copy(
        update={
            "end_effector": {**cfg.end_effector, "watchdog_ms": silence_ms},
            "can": cfg.can.model_copy(update={"status_timeout_ms": silence_ms}),
            "loop": cfg.loop.model_copy(update={"overrun_budget_ms": budget_ms}),
        }
    )


def _run_with_pause(
    short_cfg: HilctlConfig, pause_s: float, loop_too: bool, budget_ms: float
) -> tuple[dict[str, Any], list[tuple[str, dict[str, Any]]]]:
    """A 3 s real-time insertion (6 mm) against firmware_sim in its own process; ~1 s in,
    firmware_sim pauses for ``pause_s`` (SIGSTOP: no frame, no status, no tick), and the
    loop's process too if ``loop_too`` (a stall of the host: both late, an overrun) or else
    the loop runs on through it (the end effector silent)."""
    from hilctl.control.realtime import run_insertion
    from hilctl.devtools.realtime_bench import _bench_config
    from hilctl.experiments.fwsim_process import FirmwareSim
    from hilctl.experiments.simulate import nominal_plan
    from hilctl.io.bus import make_bus
    from hilctl.io.demodulators import make_demodulator

    # What these tests try is the rule, a budget in milliseconds rather than a count of
    # cycles, at a budget of ``budget_ms``: at the default 20 ms, a 12 ms pause left 8 ms
    # for this VM's own stalls, which are up to several ms at any time, and they stopped 3
    # of ~40 runs here (the FBG silence, or hilctl's drive-status silence). Nor are the end
    # effector's watchdog and hilctl's drive-status rule what they try
    # (tests/integration/test_faults.py does, at their defaults).
    cfg = _stall_tolerant(_bench_config(short_cfg, 3.0), budget_ms)
    events: list[tuple[str, dict[str, Any]]] = []
    calls = {"n": 0}
    with FirmwareSim(cfg, "realtime") as sim:

        def poll() -> None:  # every 10 iterations of the loop
            calls["n"] += 1
            if calls["n"] == 150:
                os.kill(sim.pid, signal.SIGSTOP)
                if loop_too:
                    time.sleep(pause_s)
                    os.kill(sim.pid, signal.SIGCONT)
                else:
                    threading.Timer(pause_s, os.kill, (sim.pid, signal.SIGCONT)).start()

        bus, demod = make_bus(cfg.can), make_demodulator(cfg)
        demod.open()
        try:
            out = run_insertion(
                cfg, bus, demod, "rl-apid", nominal_plan(cfg), poll=poll,
                on_event=lambda name, fields: events.append((name, fields)),
            ).figures  # fmt: skip
        finally:
            demod.close()
            bus.shutdown()
    assert calls["n"] > 150, f"the pause did not happen: {out['state']}, {out['stop_reason']!r}"
    return out, events


@pytest.mark.slow
def test_a_pause_within_the_budget_is_an_overrun_not_a_stop(short_cfg: HilctlConfig) -> None:
    """Both processes paused 25 ms (a stall of the host): more than the 10 cycles that used to
    stop the run, well within a 100 ms budget. The run goes on to its end, the lapse counted
    and warned about."""
    out, events = _run_with_pause(short_cfg, WITHIN_S, loop_too=True, budget_ms=WITHIN_BUDGET_MS)
    assert out["state"] == "done", out["stop_reason"]
    assert out["overruns"] >= 1 and out["late_ticks"] >= 20, out
    # The loop's thread slept through it (as a held-up thread would): the longest overrun
    # says it was not the loop's own work.
    assert out["longest_overrun_ms"] >= 20.0
    assert out["longest_overrun_cpu_ms"] < 0.5 * out["longest_overrun_ms"], out
    warnings = [f for name, f in events if name == "overrun"]
    assert any(w["overruns"] >= 1 and w["longest_ms"] >= 20.0 for w in warnings), warnings
    assert all(b["new_overruns"] + b["new_late_frames"] > 0 for b in warnings)  # news only


class _Hung(BaseException):
    """Raised by the test's alarm: the loop never came back (not an Exception, so that no
    guard of the loop takes it for its own error)."""


class _Babbling:
    """The bus with a babbling node on it: whenever the bus has run dry, one more frame the
    loop does not act on (a Sync), so that a drain never finds it empty."""

    def __init__(self, bus: Any) -> None:
        from hilctl.io.protocol import Codec

        self.bus, self.babbled = bus, 0
        self.sync_id = Codec.load().message("Sync").frame_id

    def recv(self, timeout: float | None = None) -> Any:
        import can

        frame = self.bus.recv(0.0)
        if frame is None:
            self.babbled += 1
            return can.Message(arbitration_id=self.sync_id, data=b"", is_extended_id=False)
        return frame

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def fileno(self) -> int:
        return int(self.bus.fileno())


@pytest.mark.slow
def test_a_bus_that_never_runs_dry_never_holds_up_the_cycle(short_cfg: HilctlConfig) -> None:
    """A babbling node (or a host too slow to keep up with the bus): each wake-up takes a
    bounded number of frames off the bus, so the statuses are still read, the commands
    still go out and the run ends as it should. A drain until the bus is empty never came
    back (the alarm ends the test)."""
    from hilctl.control.realtime import run_insertion
    from hilctl.devtools.realtime_bench import _bench_config
    from hilctl.experiments.fwsim_process import FirmwareSim
    from hilctl.experiments.simulate import nominal_plan
    from hilctl.io.bus import make_bus
    from hilctl.io.demodulators import make_demodulator

    # What this tries is that the loop comes back from the bus, not the 20 ms silence
    # rules, which a stall of a shared VM can trip, as in the pause tests.
    cfg = _stall_tolerant(_bench_config(short_cfg, 3.0), 60.0)

    def hung(signum: int, frame: Any) -> None:
        raise _Hung

    previous = signal.signal(signal.SIGALRM, hung)
    with FirmwareSim(cfg, "realtime") as sim:
        bus, demod = make_bus(cfg.can), make_demodulator(cfg)
        demod.open()
        babbling = _Babbling(bus)
        signal.alarm(40)
        try:
            out = run_insertion(cfg, babbling, demod, "rl-apid", nominal_plan(cfg)).figures  # type: ignore[arg-type]
        except _Hung:
            pytest.fail("the loop never came back from the bus")
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)
            demod.close()
            bus.shutdown()
    assert out["state"] == "done", out["stop_reason"]
    assert out["depth_final_mm"] == pytest.approx(cfg.insertion.depth_mm, abs=0.1)
    assert babbling.babbled > 1000
    assert sim.report.get("watchdog_trips") == 0


@pytest.mark.slow
def test_a_silence_beyond_the_budget_stops_safely(short_cfg: HilctlConfig) -> None:
    """The end effector silent for 100 ms while the loop runs: its budget (50 ms) stops it,
    on the FBG frames or the drive status missing, whichever it notices first."""
    out, _ = _run_with_pause(short_cfg, BEYOND_S, loop_too=False, budget_ms=BEYOND_BUDGET_MS)
    assert out["state"] == "safe_stop"
    reason = out["stop_reason"]
    assert "no FBG frame" in reason or "no drive status" in reason or "COMM_TIMEOUT" in reason


@pytest.mark.slow
def test_an_end_effector_silent_within_the_budget_is_no_stop(short_cfg: HilctlConfig) -> None:
    """The end effector silent for 25 ms while the loop runs on time: more than the 10
    cycles that used to stop the run, well within a 100 ms budget."""
    out, _ = _run_with_pause(short_cfg, WITHIN_S, loop_too=False, budget_ms=WITHIN_BUDGET_MS)
    assert out["state"] == "done", out["stop_reason"]


@pytest.mark.slow
def test_what_came_while_the_run_was_configured_is_read_before_the_drive_is_enabled(
    short_cfg: HilctlConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A configure that takes seconds, as on the first run after an install while numba
    compiles the kernels: the FBG frames that piled up meanwhile are read before the drive
    is enabled. Decoded after it (10⁴ frames), they would keep the first cycles from commanding
    for longer than the drive's watchdog."""
    from hilctl.control.pipeline import Pipeline
    from hilctl.control.realtime import run_insertion
    from hilctl.devtools.realtime_bench import _bench_config
    from hilctl.experiments.fwsim_process import FirmwareSim
    from hilctl.experiments.simulate import nominal_plan
    from hilctl.io.bus import make_bus
    from hilctl.io.demodulators import make_demodulator

    warm_up = Pipeline.warm_up

    def slow_warm_up(self: Pipeline, controller: Any) -> None:
        warm_up(self, controller)
        time.sleep(3.0)  # 3 000 frames of backlog

    monkeypatch.setattr(Pipeline, "warm_up", slow_warm_up)
    cfg = _stall_tolerant(_bench_config(short_cfg, 1.0), 60.0)
    reads: list[tuple[bool, int]] = []  # (after the activation, frames)
    with FirmwareSim(cfg, "realtime") as sim:
        bus, demod = make_bus(cfg.can), make_demodulator(cfg)
        demod.open()
        read = demod.read_available
        activated = {"yes": False}

        def counted() -> list[Any]:
            frames = read()
            reads.append((activated["yes"], len(frames)))
            return frames

        def on_event(name: str, fields: dict[str, Any]) -> None:
            activated["yes"] = activated["yes"] or name == "activated"

        demod.read_available = counted  # type: ignore[method-assign]
        try:
            out = run_insertion(
                cfg, bus, demod, "rl-apid", nominal_plan(cfg), on_event=on_event
            ).figures
        finally:
            demod.close()
            bus.shutdown()
    assert out["state"] == "done", out["stop_reason"]
    assert sim.report.get("watchdog_trips") == 0
    before = sum(n for after, n in reads if not after)
    after = [n for after, n in reads if after]
    assert before >= 2000, reads[:10]  # the backlog was there, and read before
    assert after and max(after) < 100, after[:10]  # never more than a stall's worth after


def test_firmware_sims_own_part_of_the_latency_is_the_commands_wait_at_its_end() -> None:
    """LatencyStamps: a command's wait is from its arrival (the kernel's stamp, realtime
    clock) to its stamp at the node; a bus without such a stamp adds none."""
    from firmware_sim.latency import LatencyStamps

    stamps = LatencyStamps()
    stamps.sent(1)
    time.sleep(0.003)
    stamps.answered(1, time.time() - 0.002)  # it came 2 ms ago
    stamps.sent(2)
    stamps.answered(2, None)
    stamps.sent(3)
    stamps.answered(3, 12.5)  # a bus's own counter, not this clock: no wait
    out = stamps.summary()
    assert out["answered"] == 3 and stamps.answer_waits == 1
    assert 2000.0 <= out["answer_wait_us_max"] < 3000.0
    assert out["latency_us_max"] >= 3000.0


def test_firmware_sims_latency_is_kept_per_track_in_bounded_memory() -> None:
    """A night of runs keeps histograms, not every latency: the quantiles are a sorted
    list's to the microsecond, and each needle track has its own summary."""
    from firmware_sim.latency import LatencyStamps

    stamps = LatencyStamps()
    rng = np.random.default_rng(3)
    for track, scale_s in enumerate((200e-6, 400e-6)):
        waits = rng.exponential(scale_s, 2000)
        for k, wait in enumerate(waits):
            tick = track * 10_000 + k
            stamps.sent(tick)
            stamps._sent[tick & 0xFFFF] -= wait  # as if sent ``wait`` ago
            stamps.answered(tick & 0xFFFF)
        stamps.pause()
        stamps.new_track()
        exact = np.sort(waits) * 1e6
        got = stamps.tracks[-1]
        assert got["answered"] == 2000 and got["missed_cycles"] == 0
        assert abs(got["latency_us_p99"] - exact[int(0.99 * 2000)]) <= 2.0  # 1 µs bins
        assert got["latency_us_max"] >= exact[-1]
    assert len(stamps.by_track()) == 2  # no frames since: no third track
    assert stamps.summary()["answered"] == 4000
    assert stamps._latency.counts.nbytes == LatencyStamps.HISTOGRAM_US * 8  # fixed


@pytest.mark.slow
def test_the_realtime_bench_says_how_much_of_its_floor_is_firmware_sims(
    short_cfg: HilctlConfig,
) -> None:
    """``hilctl bench realtime`` on 1 s runs: the null runs' commands waited at
    firmware_sim's end for part of their latency, which the bench reports."""
    from hilctl.devtools.realtime_bench import bench_realtime

    out = bench_realtime(short_cfg, seconds=1.0)
    for r in out["runs"]:
        # How many of the 1000 frames arrive depends on the machine's load; that some did
        # is what the quantiles below need.
        assert r["frames"] > 0, r
        assert 0.0 <= r["fwsim_answer_wait_us_p50"] <= r["latency_us_p50"], r
    for q in ("p50", "p99"):
        assert 0.0 < out[f"null_fwsim_share_{q}"] < 1.0, out
    assert [r["controller"] for r in out["runs"]] == ["null", "hilctl", "null"]


def test_hilctls_run_is_set_against_the_floor_of_the_null_runs() -> None:
    """Known figures: null runs of 1000 frames missing 10 and 4 with p99 400 and 500 µs,
    max 900 and 1200 µs; hilctl's 1000 frames missing 12 with p99 600 µs."""
    from hilctl.devtools.realtime_bench import against_the_floor

    def run(missed: int, p50: float, p99: float, most: float, wait: float) -> dict[str, float]:
        return {
            "frames": 1000, "missed_cycles": missed, "latency_us_p50": p50,
            "latency_us_p99": p99, "latency_us_max": most, "host_stall_ms_max": most / 1000,
            "fwsim_answer_wait_us_p50": wait, "fwsim_answer_wait_us_p99": 2 * wait,
        }  # fmt: skip

    out = against_the_floor(run(12, 300, 600, 2000, 50), (run(10, 200, 400, 900, 40),
                                                          run(4, 200, 500, 1200, 60)))  # fmt: skip
    assert out["null_missed_cycles"] == 7 and out["null_latency_us_p99"] == 450
    assert out["overhead_us_p50"] == 100 and out["overhead_us_p99"] == 150
    assert out["missed_over_null_pct"] == pytest.approx(0.5)  # (12 − 7) of 1000
    assert out["null_missed_spread_pct"] == pytest.approx(0.6)  # |10 − 4| of 1000
    assert out["null_latency_us_max_spread"] == 300
    assert out["host_stall_ms_max"] == pytest.approx(1.2)
    assert out["null_fwsim_share_p50"] == pytest.approx(50 / 200)
