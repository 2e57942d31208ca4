"""Fault injection (issue 7): each fault of the suite against the daemon's real-time loop and
firmware_sim as separate processes over udp_multicast. For each: the safe state with the
right reason, the time from injection to the drive's disable at firmware_sim, and the cycle
data complete up to the stop. The figures table: ``python tools/fault_table.py``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hilctl.devtools.faultbench import (
    AT_DEPTH_MM,
    FORCE_ZERO_N,
    SUITE,
    run_controller_kill,
    run_fault,
    run_fault_retrying,
)

pytestmark = pytest.mark.slow  # separate processes, real time: not the inner loop

EXPECTED = {
    "can_loss": r"no drive status",
    "can_delay": r"no drive status",
    "bad_crc": r"no drive status",
    "repeated_counter": r"no drive status",
    "drive_silent": r"no drive status",
    "demod_vanish": r"demodulator: .*closed",
    # Through the Hyperion path a peak 3 nm off is assigned to no grating: NaN there.
    "fbg_nan": r"non-finite wavelength",
    "fbg_out_of_band": r"non-finite wavelength|out of band",
    "error_frame": r"bus error frame \(bus-off\)",
    "error_passive": r"bus error frame \(error passive\)",
    "sigkill": r"no drive status|no FBG frame|demodulator: .*closed",  # whichever is first
}
#: The loop's silence timeouts are 20 ms (drive status) and, in real time, 20 ms (FBG:
#: [loop] overrun_budget_ms); the rest is one cycle. The bound leaves room for this VM's stalls.
BOUND_MS = {k: 80.0 for k in EXPECTED}


def test_the_suite_covers_every_fault_kind() -> None:
    # The three that are no reason to stop: tested below and in test_process.py.
    assert set(SUITE) == {*EXPECTED, "temperature_step", "fbg_sequence_wrap", "fbg_clock_back"}


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_fault_reaches_the_safe_state_quickly_with_the_data_kept(kind: str) -> None:
    r = run_fault_retrying(kind)
    assert r["injected"], r
    assert r["state"] == "safe_stop", r
    assert re.search(EXPECTED[kind], r["stop_reason"]), r
    ms = r["injection_to_zero_force_ms"]
    print(f"{kind}: injection → drive disabled {ms:.1f} ms ({r['measured_at']})")
    assert ms is not None and 0.0 <= ms <= BOUND_MS[kind], r
    if kind != "sigkill":
        assert r["drive_enabled_at_end"] is False  # firmware_sim saw the disable
    # Complete up to the stop: every good cycle is a row, and the rows reach the injection.
    assert r["rows"] == r["good_cycles"] > 0
    assert r["last_recorded_depth_mm"] >= AT_DEPTH_MM - 0.05


def test_temperature_step_is_compensated_not_a_stop() -> None:
    # One run, which must last to its end: the silence timeouts at 100-200 ms so that a
    # stall of this VM does not stop it (it would, rightly, at the defaults).
    r = run_fault("temperature_step", tolerant=True)
    assert r["injected"] and r["state"] == "done", r
    # 15 K is 150 pm of common mode on every grating: the curvature decoder removes it.
    assert abs(r["tip_estimate_final_mm"] - r["true_tip_final_mm"]) < 0.1, r


def test_sigkill_of_the_controller_mid_insertion_the_end_effector_stops_itself(
    tmp_path: Path,
) -> None:
    """The daemon SIGKILLed mid-insertion under force: on the bus, the stage's depth stops
    rising within 100 ms and the drive's force is within 0.2 N of zero within 600 ms,
    with the command-timeout (and later heartbeat) fault latched. docs/faults.md has the
    figures (python tools/fault_table.py)."""
    r = run_controller_kill(tmp_path)
    print(
        f"SIGKILL of hilctl: stage stopped after {r['stage_stopped_ms']:.1f} ms, force within "
        f"{FORCE_ZERO_N} N of zero after {r['force_zero_ms']:.1f} ms ({r['force_at_kill_n']} N "
        f"at the kill)"
    )
    assert abs(r["force_at_kill_n"]) >= 0.5  # under force: the zero is a change
    assert r["frames_after_kill"] > 1000  # the end effector reported throughout
    assert r["stage_stopped_ms"] is not None and r["stage_stopped_ms"] <= 100.0, r
    assert r["force_zero_ms"] <= 600.0, r
    assert r["depth_held_mm"] - r["depth_at_kill_mm"] < 0.5
    assert "COMM_TIMEOUT" in r["latched_faults"], r
