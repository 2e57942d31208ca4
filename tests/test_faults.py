"""Fault injection (issue 7): each fault of the suite against the daemon's real-time loop and
firmware_sim as separate processes over udp_multicast. For each: the safe state with the
right reason, the time from injection to the drive's disable at firmware_sim, and the cycle
data complete up to the stop. The figures table: ``python tools/fault_table.py``."""

from __future__ import annotations

import re

import pytest

from hilctl.faultbench import AT_DEPTH_MM, SUITE, run_fault_retrying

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
    "error_frame": r"bus error frame",
    "sigkill": r"no drive status|no FBG frame|demodulator: .*closed",  # whichever is first
}
#: The loop's silence timeouts are 20 ms (drive status) and 10 cycles (FBG); the rest is
#: one cycle. The bound leaves room for this VM's stalls.
BOUND_MS = {k: 80.0 for k in EXPECTED}


def test_the_suite_covers_every_fault_kind() -> None:
    assert set(SUITE) == {*EXPECTED, "temperature_step"}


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
    for _ in range(6):  # the run must last to the end: repeated if a VM stall stopped it
        r = run_fault_retrying("temperature_step")
        if r["state"] == "done":
            break
    assert r["injected"] and r["state"] == "done", r
    # 15 K is 150 pm of common mode on every grating: the curvature decoder removes it.
    assert abs(r["tip_estimate_final_mm"] - r["true_tip_final_mm"]) < 0.1, r
