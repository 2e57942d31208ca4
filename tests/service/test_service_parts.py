"""The pieces taken out of the Daemon (issue 13), each on its own: the control socket's
protocol (service/requests.py), the end effector's idle view (service/end_effector.py),
the session queue (service/queue.py), the devices (service/devices.py), the reload rule
and the real-time privileges (service/privileges.py). The daemon as a whole is
tests/service/test_daemon.py's."""

from __future__ import annotations

import gc
import json
import random
import socket
import time
from pathlib import Path
from typing import Any

import can
import pytest

import hilctl.service.queue
from hilctl.config import HilctlConfig
from hilctl.dbc import shipped_identity
from hilctl.errors import DeviceLostError, HilctlError
from hilctl.experiments.session import Submission
from hilctl.experiments.simulate import with_overrides
from hilctl.io.bus import make_bus
from hilctl.io.protocol import Codec, DriveFault, DriveState, HeartbeatState
from hilctl.service import privileges, requests
from hilctl.service.daemon import reloaded
from hilctl.service.devices import Devices
from hilctl.service.end_effector import END_EFFECTOR_SILENT_S, EndEffectorView
from hilctl.service.logs import get as get_log
from hilctl.service.notify import Notifier
from hilctl.service.queue import SessionQueue

LOG = get_log("tests.service_parts")

# --------------------------------------------------------------------------- requests


@pytest.mark.parametrize(
    ("line", "says"),
    [
        (b"\xff\xfe", "not JSON"),
        (b"{not json", "not JSON"),
        (b"[1, 2]", "expected a JSON object"),
        (b'{"cmd": "launch"}', "unknown cmd 'launch': expected one of submit, status"),
        (b"{}", "unknown cmd None"),
    ],
)
def test_a_malformed_request_is_refused_in_words(line: bytes, says: str) -> None:
    reply = requests.parse(line)
    assert isinstance(reply, dict) and reply["ok"] is False and says in reply["error"]


def test_a_good_request_parses_to_its_command() -> None:
    assert requests.parse(b'{"cmd": "status"}\n') == ("status", {"cmd": "status"})


GOOD = {"session": {"file": "s.toml", "text": ""}, "scenario": {"file": "c.toml", "text": ""}}


@pytest.mark.parametrize(
    ("req", "says"),
    [
        ({}, 'submit needs "session"'),
        ({"session": "/abs/s.toml"}, 'submit needs "session"'),  # a path: never opened
        ({"session": {"file": "s.toml"}}, 'submit needs "session"'),
        ({**GOOD, "scenario": {"file": 3, "text": ""}}, 'submit needs "scenario"'),
        ({**GOOD, "out": 5}, '"out" must be an absolute directory path'),
        ({**GOOD, "out": "rel"}, '"out" must be an absolute directory path'),
        ({**GOOD, "out": "/var/lib/hilctl/other"}, "outside the daemon's out_dir"),
        ({**GOOD, "out": "/var/lib/hilctl/runs/../../../etc"}, "outside the daemon's out_dir"),
    ],
)
def test_a_submit_is_checked(req: dict[str, Any], says: str) -> None:
    reply = requests.submission(req, "/var/lib/hilctl/runs")
    assert isinstance(reply, dict) and says in reply["error"]


def test_a_submit_goes_to_the_out_dir_or_below_it() -> None:
    sub, out = requests.submission(GOOD, "/runs")  # type: ignore[misc]
    assert out == "/runs" and sub.session_file == "s.toml"
    _, below = requests.submission({**GOOD, "out": "/runs/mine"}, "/runs")  # type: ignore[misc]
    assert below == "/runs/mine"


# --------------------------------------------------------------------------- end effector


def _identity(boot_id: int, reason: int = 1, crc32: int | None = None) -> dict[str, int]:
    ours = shipped_identity()
    return {
        "Reason": reason,
        "ProtocolVersion": ours.version,
        "DbcCrc32": ours.crc32 if crc32 is None else crc32,
        "BootId": boot_id,
    }


def test_the_idle_view_refuses_a_silent_or_latched_end_effector() -> None:
    view = EndEffectorView()
    assert "no DriveStatus" in view.refusal(now=100.0)
    view.update("DriveStatus", {"State": int(DriveState.FAULT), "Faults": 8 | 1}, now=100.0)
    assert "has not said who it is" in view.refusal(now=100.5)
    view.update("EndEffectorIdentity", _identity(boot_id=7), now=100.5)
    why = view.refusal(now=100.5)
    assert "latched faults" in why and DriveFault(8).name in why and "fault-reset" in why
    view.update("DriveStatus", {"State": int(DriveState.DISABLED), "Faults": 0}, now=101.0)
    assert view.refusal(now=101.0 + END_EFFECTOR_SILENT_S) == ""  # at the limit: seen
    assert "no DriveStatus" in view.refusal(now=101.0 + END_EFFECTOR_SILENT_S + 0.01)
    view.update("StageStatus", {"DepthMm": 7.5}, now=102.0)
    assert view.as_dict(102.0)["depth_mm"] == 7.5


def test_a_reboot_is_latched_until_the_fault_reset_and_another_dbc_refused() -> None:
    """A rebooted end effector has lost the state a run relied on: the daemon refuses until
    the operator's fault reset, however quiet the end effector is after it."""
    view = EndEffectorView()
    view.update("DriveStatus", {"State": int(DriveState.DISABLED), "Faults": 0}, now=10.0)
    view.update("EndEffectorIdentity", _identity(boot_id=7, reason=0), now=10.0)
    assert view.refusal(now=10.0) == ""  # the first boot heard says nothing of a reboot
    view.update("EndEffectorIdentity", _identity(boot_id=7), now=10.5)  # asked again: same
    assert view.refusal(now=10.5) == ""
    view.update("EndEffectorIdentity", _identity(boot_id=7, reason=0), now=10.6)  # a boot
    assert "rebooted (boot 7 after boot 7)" in view.refusal(now=10.6)
    view.update("EndEffectorIdentity", _identity(boot_id=9), now=10.7)  # a new boot number
    assert "rebooted (boot 9 after boot 7)" in view.refusal(now=10.7)
    assert view.as_dict(10.7)["rebooted"] == "boot 9 after boot 7"
    view.fault_reset()
    assert view.refusal(now=10.7) == ""
    view.update("EndEffectorIdentity", _identity(boot_id=9, crc32=0x1234), now=10.8)
    why = view.refusal(now=10.8)
    assert "the end effector speaks" in why and "update one of them" in why
    assert view.as_dict(10.8)["identity"]["matches"] is False


# --------------------------------------------------------------------------- queue


def _session_file(tmp_path: Path) -> Path:
    (tmp_path / "c.toml").write_text(
        "[insertion]\ndepth_mm = 4.0\n[seeds]\ndepths_mm = [4.0]\n"
        "[plan]\nforce_stop_depth_mm = 3.0\n",
        encoding="utf-8",
    )
    path = tmp_path / "s.toml"
    path.write_text(
        '[session]\nname = "q"\nconfig = "c.toml"\nrepetitions = 1\n'
        '[[groups]]\nname = "RL"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    return path


def _queue() -> SessionQueue:
    return SessionQueue(LOG, Notifier(environ={}))


def test_the_queue_holds_one_session_and_refuses_a_second(tmp_path: Path) -> None:
    q, sub = _queue(), Submission.read(_session_file(tmp_path))
    first = q.submit(sub, str(tmp_path / "out"), lambda clock: "")
    assert first["ok"] and Path(first["dir"]).is_dir() and q.waiting_clock() == "lockstep"
    second = q.submit(sub, str(tmp_path / "out"), lambda clock: "")
    assert not second["ok"] and "busy" in second["error"] and first["dir"] in second["error"]


def test_a_session_runs_what_was_submitted_whatever_its_files_become(tmp_path: Path) -> None:
    """The daemon never reads the session's files: they are read once, by the client.
    Changed on disk after the submit, the run and its config.json are what was sent."""
    path = _session_file(tmp_path)
    sub = Submission.read(path)
    (tmp_path / "c.toml").write_text("[insertion]\ndepth_mm = 9.0\n", encoding="utf-8")
    path.unlink()
    q = _queue()
    assert q.submit(sub, str(tmp_path / "out"), lambda clock: "")["ok"]
    assert q.pending is not None and q.pending.cfg.insertion.depth_mm == 4.0
    assert (q.pending.root / "session.toml").read_text(encoding="utf-8") == sub.session_text


def test_the_queue_asks_the_daemon_with_the_sessions_clock(tmp_path: Path) -> None:
    q, path, asked = _queue(), _session_file(tmp_path), []

    def refuse(clock: str) -> str:
        asked.append(clock)
        return "not ready: waiting"

    reply = q.submit(Submission.read(path), str(tmp_path / "out"), refuse)
    assert asked == ["lockstep"] and reply == {"ok": False, "error": "not ready: waiting"}
    assert q.pending is None
    broken = Submission("s.toml", "[session]\nname = 3\n", "c.toml", "")
    bad = q.submit(broken, str(tmp_path / "out"), lambda c: "")
    assert not bad["ok"] and bad["error"].startswith("s.toml: ")


@pytest.mark.parametrize(
    ("outcome", "result"),
    [
        ((True, False), "complete"),
        ((False, False), "fault at rl-apid-01: disk full: 3.0 MB free"),
        ((False, True), "interrupted: SIGTERM"),
        (HilctlError("disk full"), "failed: disk full"),
        (ZeroDivisionError("bug"), "failed: internal error: ZeroDivisionError: bug"),
    ],
)
def test_every_ending_of_a_session_is_recorded_and_the_queue_is_free_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, outcome: Any, result: str
) -> None:
    def run_prepared(prepared: Any, *args: Any, **kwargs: Any) -> tuple[bool, bool]:
        if isinstance(outcome, BaseException):
            raise outcome
        if outcome == (False, False):  # the run that faulted says why, as record_run leaves it
            (prepared.root / "rl-apid-01").mkdir()
            (prepared.root / "rl-apid-01" / "INCOMPLETE").write_text("disk full: 3.0 MB free\n")
        return outcome  # type: ignore[no-any-return]

    monkeypatch.setattr(hilctl.service.queue, "run_prepared", run_prepared)
    q = _queue()
    q.submit(Submission.read(_session_file(tmp_path)), str(tmp_path / "out"), lambda c: "")
    q.run(lambda session: "", lambda clock: lambda *a: {}, None, lambda: "SIGTERM")  # type: ignore[arg-type,return-value]
    assert q.last_session is not None and q.last_session["result"] == result
    assert q.pending is None and q.session_dir is None and q.run_label == ""


def test_a_session_that_may_not_start_is_recorded_as_not_started(tmp_path: Path) -> None:
    q = _queue()
    q.submit(Submission.read(_session_file(tmp_path)), str(tmp_path / "out"), lambda c: "")
    q.run(lambda session: "latched faults", lambda clock: pytest.fail, None, lambda: "")  # type: ignore[arg-type,return-value]
    assert q.last_session is not None
    assert q.last_session["result"] == "not started: latched faults"
    assert q.session_dir is None and q.pending is None


# --------------------------------------------------------------------------- reload


def test_a_reload_keeps_the_bus_and_the_socket_and_says_so() -> None:
    running = with_overrides(HilctlConfig(), daemon={"socket_path": "/run/a.sock"})
    read = with_overrides(
        HilctlConfig(),
        daemon={"socket_path": "/run/b.sock", "out_dir": "/data/runs"},
        can={"channel": "vcan1"},
        loop={"force_margin_n": 0.5},
    )
    cfg, deferred = reloaded(running, read)
    assert deferred
    assert cfg.daemon.socket_path == "/run/a.sock" and cfg.can == running.can
    assert cfg.daemon.out_dir == "/data/runs" and cfg.loop.force_margin_n == 0.5
    same = with_overrides(read, daemon={"socket_path": "/run/a.sock"}, can=running.can.model_dump())
    assert reloaded(running, same)[1] is False


# --------------------------------------------------------------------------- devices


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_an_absent_demodulator_is_retried_only_after_the_retry_period() -> None:
    cfg = with_overrides(
        HilctlConfig(),
        demodulator={"kind": "hyperion", "tcp_port": _free_port(), "timeout_ms": 50.0},
        daemon={"demodulator_retry_ms": 60_000.0},
    )
    devices = Devices(Codec.load(), LOG)
    try:
        why = devices.connect_demodulator(cfg)
        assert why and devices.demod is None  # refused: nothing listens there
        assert devices.connect_demodulator(cfg) is None  # not tried again yet
        with pytest.raises(DeviceLostError), devices.lent():
            pass
    finally:
        devices.close()


def test_a_demodulator_lost_and_found_again_is_read_again() -> None:
    """firmware_sim restarted under an idle daemon: the Hyperion
    demodulator closes its socket when the stream ends, so its entry in the selector must
    go by the number it had. Left behind, it refused the next connection's socket, which
    the kernel gives the same number (KeyError), and the daemon waited for good."""
    server = socket.create_server(("127.0.0.1", 0))
    cfg = with_overrides(
        HilctlConfig(),
        demodulator={"kind": "hyperion", "tcp_port": server.getsockname()[1]},
        daemon={"demodulator_retry_ms": 1.0},
    )
    devices = Devices(Codec.load(), LOG)
    try:
        assert devices.connect_demodulator(cfg) == ""
        first, _ = server.accept()
        assert devices.demod is not None
        fd = devices.demod.fileno()
        first.close()
        lost = ""
        for _ in range(20):
            lost = lost or devices.service(0.05)
        assert "closed the connection" in lost and devices.demod.fileno() == -1
        devices.drop_demodulator()
        assert fd not in devices.sel.get_map()
        time.sleep(0.01)
        assert devices.connect_demodulator(cfg) == ""
        second, _ = server.accept()
        assert devices.demod is not None and devices.demod.fileno() == fd  # the same number
        assert devices.sel.get_map()[fd].data == "demod"
        second.close()
        lost = ""
        for _ in range(20):
            lost = lost or devices.service(0.05)
        assert "closed the connection" in lost  # the new socket is the one watched
    finally:
        devices.close()
        server.close()


def test_the_idle_bus_feeds_the_view_and_carries_the_fault_reset() -> None:
    port = random.randint(40000, 60000)
    cfg = with_overrides(HilctlConfig(), can={"interface": "udp_multicast", "udp_port": port})
    devices, fwsim = Devices(Codec.load(), LOG), Codec.load(strict=False)
    assert not devices.send_fault_reset()  # no bus yet
    devices.open_bus(cfg, lambda: HeartbeatState.IDLE)
    peer = make_bus(cfg.can)
    try:
        status = {"State": int(DriveState.FAULT), "Faults": 8, "ForceN": 0.0, "PositionMm": 0.0}
        peer.send(fwsim.encode("DriveStatus", status))
        peer.send(fwsim.encode("StageStatus", {"State": 0, "DepthMm": 3.0, "SpeedMmS": 0.0}))
        for _ in range(5):
            devices.service(0.05)
        ee = devices.end_effector
        assert ee.latched() == ["ESTOP"] and ee.depth_mm == pytest.approx(3.0, abs=1e-5)
        assert devices.send_fault_reset()
        command = None
        while command is None and (m := peer.recv(2.0)) is not None:  # heartbeats besides
            if fwsim.name_of(m.arbitration_id) == "DriveCommand":
                command = m
        assert command is not None
        decoded = fwsim.receive(command)
        assert decoded is not None and decoded[1]["FaultReset"] == 1
        assert decoded[1]["Enable"] == 0
    finally:
        peer.shutdown()
        devices.close()


def test_an_internal_error_is_logged_with_its_traceback(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The daemon's "internal error in the daemon's loop" as a JSON line (journald): the
    traceback is in it, not only ``"exc_info": true``."""
    import json

    import structlog

    from hilctl.service import logs

    logs.configure(json_lines=True)
    try:
        try:
            {}["missing"]
        except KeyError:
            logs.get("test").exception("internal error in the daemon's loop")
        line = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
    finally:
        structlog.reset_defaults()
    assert line["event"] == "internal error in the daemon's loop"
    assert "Traceback" in line["exception"] and "KeyError: 'missing'" in line["exception"]


# --------------------------------------------------------------------------- privileges


def test_privileges_say_what_was_asked_for_and_what_was_obtained() -> None:
    cfg = with_overrides(HilctlConfig(), daemon={"realtime_priority": 0, "lock_memory": False})
    try:
        got = privileges.acquire(cfg.daemon, LOG)
    finally:
        gc.unfreeze()
    assert got == {"sched": "SCHED_OTHER (realtime_priority = 0)", "gc": "frozen after start-up"}
    json.dumps(got)  # it goes into status as it is


def test_the_main_thread_is_real_time_only_inside_the_block() -> None:
    """SCHED_FIFO for a real-time insertion, given back after it (a lockstep session or a
    report after it must not run at real-time priority); refused where not permitted."""
    import os

    before = os.sched_getscheduler(0)
    try:
        with privileges.realtime(10):
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            assert os.sched_getparam(0).sched_priority == 10
    except PermissionError:
        pytest.skip("SCHED_FIFO is not permitted here")
    assert os.sched_getscheduler(0) == before


def test_a_daemon_started_real_time_is_ordinary_between_insertions() -> None:
    """Started at SCHED_FIFO (a unit's CPUSchedulingPolicy, chrt), the main thread is made
    ordinary: it takes FIFO for each real-time insertion only."""
    import os
    import threading

    got: list[int] = []

    def started_fifo() -> None:  # a thread of its own: the test's policy is left alone
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
        except PermissionError:
            got.append(-1)
            return
        privileges.ordinary()
        got.append(os.sched_getscheduler(0))

    t = threading.Thread(target=started_fifo)
    t.start()
    t.join()
    if got == [-1]:
        pytest.skip("SCHED_FIFO is not permitted here")
    assert got == [os.SCHED_OTHER]


def test_the_heartbeat_runs_above_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """The heartbeat's thread takes its own real-time priority, so that nothing the main
    thread does can starve it (it did: a lockstep session at SCHED_FIFO latched the end
    effector's HEARTBEAT_LOST)."""
    import os

    from hilctl.service.heartbeat import HeartbeatProducer

    bus = can.Bus(interface="virtual", channel="hb-prio")
    seen: list[int] = []

    def state() -> HeartbeatState:
        seen.append(os.sched_getscheduler(0))
        return HeartbeatState.IDLE

    hb = HeartbeatProducer(bus, Codec.load(), 0.01, state, priority=11)
    try:
        hb.start()
        time.sleep(0.2)
    finally:
        hb.close()
        bus.shutdown()
    if hb.sched.startswith("SCHED_OTHER (SCHED_FIFO refused"):
        pytest.skip("SCHED_FIFO is not permitted here")
    assert hb.sched == "SCHED_FIFO 11" and seen and set(seen) == {os.SCHED_FIFO}


# --------------------------------------------------------------------------- the CLI client
STATUS = {
    "ok": True, "state": "running", "detail": "paper-2025 (lockstep)", "pid": 4242,
    "session_dir": "/runs/paper-2025-x", "pending": None, "run": "PID 2/5 [6/15]",
    "last_session": {"dir": "/runs/old", "result": "complete"},
    "end_effector": {"seen": True, "drive_state": "enabled", "latched_faults": []},
    "run_now": {"depth_mm": 41.25}, "live": {"enabled": False},
}  # fmt: skip


def test_session_status_is_a_summary_at_a_terminal_and_json_when_piped(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import sys

    import hilctl.service.control_socket
    from hilctl.cli import main

    monkeypatch.setattr(hilctl.service.control_socket, "request", lambda sock, req: STATUS)
    assert main(["session", "status", "--socket", "/nowhere.sock"]) == 0
    assert json.loads(capsys.readouterr().out) == STATUS  # not a terminal: JSON
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    assert main(["session", "status", "--socket", "/nowhere.sock"]) == 0
    text = capsys.readouterr().out
    assert text.splitlines() == [
        "hilctl daemon (pid 4242): running (paper-2025 (lockstep))",
        "  end effector: drive enabled, latched faults: none",
        "  running: /runs/paper-2025-x PID 2/5 [6/15], depth 41.2 mm",
        "  last session: /runs/old: complete",
        "  live view: off",
    ]
    assert main(["session", "status", "--socket", "/nowhere.sock", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == STATUS  # --json at a terminal too


def test_a_latched_end_effector_says_how_to_reset_it() -> None:
    from hilctl.cli.service import status_summary

    latched = {**STATUS, "end_effector": {"seen": True, "drive_state": "fault",
                                          "latched_faults": ["HEARTBEAT_LOST"]}}  # fmt: skip
    assert "latched faults: HEARTBEAT_LOST (hilctl fault-reset" in status_summary(latched)
    silent = {**STATUS, "end_effector": {"seen": False}}
    assert "end effector: not heard on the bus" in status_summary(silent)
