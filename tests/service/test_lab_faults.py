"""The lab PC's faults against the service as a lab runs it (firmware_sim in real time and
the daemon, separate processes): a disk that fills mid-insertion, the recorder killed, the
end effector rebooting (and coming back with another DBC), a crowd on the control socket,
the operator's mistakes. Each ends in a safe stop with its reason, files that say what
happened, and a daemon that is up and says why it refuses what it refuses. The figures:
``python tools/lab_faults.py`` (hilctl/devtools/labfaults.py)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from hilctl.dbc import dbc_text
from hilctl.devtools import labfaults

pytestmark = pytest.mark.slow  # separate processes, real time: not the inner loop


def _can_mount_tmpfs(tmp_path: Path) -> bool:
    probe = tmp_path / "probe"
    probe.mkdir()
    out = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(probe)],
        capture_output=True, check=False,
    )  # fmt: skip
    subprocess.run(["umount", str(probe)], capture_output=True, check=False)
    return out.returncode == 0


def test_a_disk_that_fills_mid_insertion_stops_the_realtime_session_safely(
    tmp_path: Path,
) -> None:
    if not _can_mount_tmpfs(tmp_path):
        pytest.skip("a tmpfs cannot be mounted here (needs root)")
    r = labfaults.disk_full_realtime(tmp_path)
    assert r["session_result"].startswith("fault at rl-apid-01"), r
    assert "disk full" in r["session_result"], r
    assert r["runs"] == ["rl-apid-01"]  # no run started on the full disk
    f = r["files"]
    assert f["state"] == "safe_stop" and f["stop_reason"].startswith("disk full"), f
    assert f["complete"] is False and "disk full" in f["incomplete"], f
    assert f["mcap_summary"] is True, f  # closed whole: the ordinary reader opens it
    assert f["mcap_cycles_streamed"] == f["rows"] > 0, f
    # The watch looks every 100 cycles: the stop is within ~0.1 s of the fill, plus a stall.
    assert r["zero_force_ms"] is not None and 0 < r["zero_force_ms"] < 400, r
    assert r["refused"].startswith("disk full:") and "min_free_mb" in r["refused"], r
    assert r["taken_after_room"] and r["daemon_alive"], r


def test_the_recorder_killed_mid_insertion_stops_the_run_and_the_next_one_records(
    tmp_path: Path,
) -> None:
    r = labfaults.recorder_killed(tmp_path)
    assert "the recorder" in r["session_result"], r
    f = r["files"]
    assert f["state"] == "safe_stop" and "the recorder" in f["stop_reason"], f
    assert f["complete"] is False and f["recording"]["complete"] is False, f
    assert f["incomplete"] is not None
    assert f["mcap_cycles_streamed"] > 0, f  # read back to its last chunk
    assert r["hilctl_stop_ms"] is not None and r["hilctl_stop_ms"] < 400, r
    assert r["recorder_restarted"] and r["next_session"] == "complete", r
    assert r["next_files"]["complete"] is True and r["next_files"]["mcap_summary"] is True


def test_an_end_effector_that_reboots_mid_session_is_latched_until_the_fault_reset(
    tmp_path: Path,
) -> None:
    r = labfaults.end_effector_reboot(tmp_path)
    assert r["session_result"].startswith("fault at rl-apid-01"), r
    assert r["runs"] == ["rl-apid-01"], r
    assert r["files"]["state"] == "safe_stop" and r["files"]["complete"] is False, r
    assert r["hilctl_stop_ms"] is not None and r["hilctl_stop_ms"] < 400, r
    assert r["end_effector"]["rebooted"], r
    assert "rebooted" in r["refused"] and "fault-reset" in r["refused"], r
    assert r["reset"]["ok"] and r["taken_after_reset"] and r["next_session"] == "complete", r


def test_an_end_effector_back_with_another_dbc_is_refused_after_the_reset_too(
    tmp_path: Path,
) -> None:
    """Same messages, another revision of the file (a comment changed): its CRC-32 differs,
    and hilctl drives no end effector built against a DBC it was not."""
    other = labfaults.other_dbc_revision(tmp_path)
    assert other.read_text(encoding="utf-8") != dbc_text()
    r = labfaults.end_effector_reboot(tmp_path / "lab", other_dbc=other)
    assert r["end_effector"]["identity"]["matches"] is False, r
    assert "the end effector speaks" in r["refused"], r
    assert not r["taken_after_reset"] and "the end effector speaks" in r["refused_after_reset"]


def test_fifty_held_connections_never_lock_the_operator_out(tmp_path: Path) -> None:
    r = labfaults.held_connections(tmp_path, crowd=50)
    assert r["status_answered"] == "20/20", r
    assert r["status_worst_ms"] < 1000, r
    assert r["submit_ok"] and r["abort_ok"], r
    # Who submitted and who aborted, in the run's recording and in the daemon's log.
    me = {"uid": os.getuid(), "pid": os.getpid()}
    assert [(e["request"], e["uid"], e["pid"]) for e in r["recorded_requests"]] == [
        ("submit", me["uid"], me["pid"]),
        ("abort", me["uid"], me["pid"]),
    ], r["recorded_requests"]
    assert {"cmd": "submit", "ok": True, **me} in r["logged_requests"]
    assert {"cmd": "abort", "ok": True, **me} in r["logged_requests"]


def test_the_operator_s_mistakes_are_one_line_each_and_change_nothing(tmp_path: Path) -> None:
    r = labfaults.operator_mistakes(tmp_path)
    assert r["abort_idle"].startswith("nothing to abort"), r
    assert r["second_submit"].startswith("busy: a session is running"), r
    assert r["fault_reset_running"] == "a session is running: abort it first", r
    # The file was changed to 9 mm after the submit: the run is what was submitted.
    assert r["config_depth_mm"] == 6.0 and r["run_depth_final_mm"] == pytest.approx(6.0, abs=0.01)


def test_status_never_shows_the_last_sessions_run_as_this_ones(tmp_path: Path) -> None:
    """Between a session's start and its first run, ``run_now`` is None, not the last
    session's run at its final depth: an operator (or the soak) waiting for a depth to
    abort at would otherwise abort a run that has not begun."""
    from hilctl.devtools.lab import Lab, lab_config

    with Lab(tmp_path, lab_config(tmp_path, depth_mm=4.0)) as lab:
        first = lab.submit(lab.session("first"))
        lab.wait_session_end(first, 120.0)
        ended = lab.status()["run_now"]
        assert ended["state"] == "done" and ended["cycles"] > 1000, ended
        second = lab.submit(lab.session("second"))
        seen = []
        while (lab.status().get("last_session") or {}).get("number") != second["number"]:
            now = lab.status()
            if now.get("session_dir") == second["dir"] and now.get("run_now"):
                seen.append((now["run_now"]["state"], now["run_now"]["cycles"]))
    # From the new run's first cycles on, never the last one's done state and count.
    assert seen and seen[0] != ("done", ended["cycles"]) and seen[0][1] < 1000, seen[:5]
