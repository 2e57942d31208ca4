"""The service: sd_notify, the control socket, sessions, SIGTERM and SIGHUP (issue 6).

The lab set-up on one machine: ``hilctl daemon`` and ``python -m firmware_sim --clock
realtime`` as separate processes over udp_multicast (the ff11 group), the FBG frames on
firmware_sim's Hyperion stream. Each test has its own UDP port, TCP port and socket.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hilctl.experiments.fwsim_process import wait_ready
from hilctl.experiments.session import Submission
from hilctl.service.control_socket import request, submit
from hilctl.service.daemon import Daemon
from hilctl.service.notify import Notifier

pytestmark = pytest.mark.slow  # separate processes, real time: not the inner loop


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: stall_tolerant: for the tests that need a realtime run to last. A shared VM's hypervisor
#: stalls would otherwise trip the 10-cycle FBG silence or the 20 ms drive watchdog now and
#: then: the right reaction, but not what these tests are about (test_faults is).
def _write_config(
    tmp: Path, depth_mm: float = 4.0, speed_mm_s: float = 5.0, stall_tolerant: bool = False
) -> Path:
    path = tmp / "daemon.toml"
    loop = (
        "[loop]\nfbg_silence_cycles = 100\noverrun_budget_ms = 100.0\n"
        "[end_effector]\nwatchdog_ms = 200.0\n"
        if stall_tolerant
        else ""
    )
    status = "status_timeout_ms = 200.0\n" if stall_tolerant else ""
    path.write_text(
        loop + f"[insertion]\ndepth_mm = {depth_mm}\nspeed_mm_s = {speed_mm_s}\n"
        f"[seeds]\ndepths_mm = [{depth_mm / 2}, {depth_mm}]\n"
        f"[plan]\nforce_stop_depth_mm = {depth_mm * 0.75}\n"
        f'[can]\ninterface = "udp_multicast"\nudp_port = {random.randint(40000, 60000)}\n'
        + status
        + f'[demodulator]\nkind = "hyperion"\ntcp_port = {_free_tcp_port()}\n'
        f'[daemon]\nsocket_path = "{tmp / "d.sock"}"\nout_dir = "{tmp / "runs"}"\n'
        "demodulator_retry_ms = 100.0\nrealtime_priority = 0\nlock_memory = false\n",
        encoding="utf-8",
    )
    return path


def _session(tmp: Path, cfg: Path, clock: str = "realtime", reps: int = 1) -> Path:
    path = tmp / f"s-{clock}.toml"
    path.write_text(
        f'[session]\nname = "t-{clock}"\nconfig = "{cfg}"\nrepetitions = {reps}\n'
        f'clock = "{clock}"\n[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    return path


class _NotifySocket:
    """A test NOTIFY_SOCKET: what systemd would receive."""

    def __init__(self, tmp: Path) -> None:
        self.path = str(tmp / "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []

    def wait_for(self, text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in m for m in self.messages):
                return True
            with contextlib.suppress(TimeoutError):
                self.messages.append(self.sock.recv(4096).decode())
        return any(text in m for m in self.messages)


def _start_daemon(cfg: Path, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "hilctl.cli", "daemon", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def _start_sim(cfg: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--config", str(cfg), "--clock", "realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_ready(proc, 60.0)
    return proc


def _lab_up(lab: dict, cfg: Path) -> tuple[subprocess.Popen[str], subprocess.Popen[str]]:  # type: ignore[type-arg]
    """firmware_sim in real time, then the daemon, both on ``cfg``; once the daemon is idle."""
    sim = _start_sim(cfg)
    lab["procs"].append(sim)
    daemon = _start_daemon(cfg)
    lab["procs"].append(daemon)
    _wait_ready(lab["sock"])
    return sim, daemon


def _wait_ready(sock: str) -> None:
    """The daemon idle and knowing who the end effector is. Started after firmware_sim's
    boot frame, it learns that from its next answer (it asks every second): a realtime
    submit before it is refused as not ready."""
    _wait_state(sock, "idle", 60.0)
    end = time.monotonic() + 30.0
    while not (request(sock, {"cmd": "status"}).get("end_effector") or {}).get("identity"):
        assert time.monotonic() < end, "the daemon never heard the end effector's identity"
        time.sleep(0.1)


def _wait_state(sock: str, state: str, timeout_s: float) -> dict:  # type: ignore[type-arg]
    end = time.monotonic() + timeout_s
    last: dict = {}  # type: ignore[type-arg]
    while time.monotonic() < end:
        try:
            last = request(sock, {"cmd": "status"})
            if last.get("state") == state:
                return last
        except Exception:
            pass
        time.sleep(0.1)
    raise AssertionError(f"daemon never reached {state!r}; last status {last}")


def _stop(proc: subprocess.Popen[str], timeout_s: float = 20.0) -> tuple[int, str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, out, err


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[dict]:  # type: ignore[type-arg]
    """The config; processes started by a test go in lab["procs"] and are stopped after."""
    env: dict = {"cfg": _write_config(tmp_path), "tmp": tmp_path, "procs": []}  # type: ignore[type-arg]
    env["sock"] = str(tmp_path / "d.sock")
    yield env
    for p in env["procs"]:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=20)


def test_notifier_sends_datagrams_and_halves_the_watchdog(tmp_path: Path) -> None:
    ns = _NotifySocket(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": ns.path, "WATCHDOG_USEC": "400000"})
    assert n.watchdog_period_s == pytest.approx(0.2)
    n.ready("idle")
    n.watchdog(now=10.0)
    n.watchdog(now=10.1)  # too soon: not sent
    n.watchdog(now=10.25)
    n.stopping()
    assert ns.wait_for("STOPPING=1", 2.0)
    assert ns.messages[0] == "READY=1\nSTATUS=idle"
    assert ns.messages.count("WATCHDOG=1") == 2
    # Another process's watchdog, and no systemd at all: nothing is sent, nothing fails.
    assert Notifier({"WATCHDOG_USEC": "400000", "WATCHDOG_PID": "1"}).watchdog_period_s is None
    Notifier({}).ready("idle")


def test_daemon_either_start_order_sd_notify_and_sigterm_when_idle(lab: dict) -> None:  # type: ignore[type-arg]
    ns = _NotifySocket(lab["tmp"])
    env = {"NOTIFY_SOCKET": ns.path, "WATCHDOG_USEC": "300000"}
    daemon = _start_daemon(lab["cfg"], env)  # daemon first: it waits for the demodulator
    lab["procs"].append(daemon)
    status = _wait_state(lab["sock"], "waiting", 60.0)
    assert "demodulator" in status["detail"]
    assert not any("READY=1" in m for m in ns.messages)
    assert oct(os.stat(lab["sock"]).st_mode & 0o777) == "0o660"
    sim = _start_sim(lab["cfg"])
    lab["procs"].append(sim)
    assert ns.wait_for("READY=1", 30.0)
    _wait_state(lab["sock"], "idle", 10.0)
    assert ns.wait_for("WATCHDOG=1", 2.0)
    rc, _, err = _stop(daemon)
    assert rc == 0
    assert ns.wait_for("STOPPING=1", 2.0)
    assert not os.path.exists(lab["sock"])
    lines = [json.loads(ln) for ln in err.splitlines() if ln.startswith("{")]
    assert {"state", "demodulator up", "stopped"} <= {ln["event"] for ln in lines}  # JSON logs

    # firmware_sim first this time (it is still running): the daemon is ready at once.
    daemon2 = _start_daemon(lab["cfg"])
    lab["procs"].append(daemon2)
    _wait_state(lab["sock"], "idle", 60.0)
    assert _stop(daemon2)[0] == 0


def test_control_socket_refuses_malformed_requests_clearly(lab: dict, tmp_path: Path) -> None:  # type: ignore[type-arg]
    daemon = _start_daemon(lab["cfg"])
    lab["procs"].append(daemon)
    _wait_state(lab["sock"], "waiting", 60.0)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(lab["sock"])
        s.settimeout(5.0)
        f = s.makefile("rwb")
        replies = []
        for line in (b"not json", b"[1, 2]", b'{"cmd": "dance"}', b'{"cmd": "submit"}',
                     b'{"cmd": "submit", "session": "relative.toml"}', b'{"cmd": "abort"}',
                     b'{"cmd": "status"}'):  # fmt: skip
            f.write(line + b"\n")
            f.flush()
            replies.append(json.loads(f.readline()))
    assert [r["ok"] for r in replies] == [False] * 6 + [True]  # the connection stays usable
    errors = [r["error"] for r in replies[:6]]
    assert "not JSON" in errors[0] and "JSON object" in errors[1]
    assert "unknown cmd 'dance'" in errors[2]
    assert 'submit needs "session"' in errors[3] and 'submit needs "session"' in errors[4]
    assert "nothing to abort" in errors[5]
    # A bad session file's text: the reply names the file and the bad key, and the daemon
    # carries on.
    bad = tmp_path / "bad.toml"
    bad.write_text('[session]\nname = "x"\nrepetitons = 3\n[[groups]]\nname = "a"\n'
                   'controller = "pid"\n', encoding="utf-8")  # fmt: skip
    good = Submission.read(_session(lab["tmp"], lab["cfg"], clock="lockstep"))
    sent = {**good.as_request(), "session": {"file": "bad.toml", "text": bad.read_text()}}
    reply = request(lab["sock"], {"cmd": "submit", **sent})
    assert not reply["ok"] and reply["error"].startswith("bad.toml: session.repetitons")
    # The daemon writes only under its out_dir: an out elsewhere is refused, and a session
    # name cannot climb out of it either (it is slugged).
    elsewhere = request(lab["sock"], {"cmd": "submit", **good.as_request(), "out": "/tmp"})
    assert not elsewhere["ok"] and "outside the daemon's out_dir" in elsewhere["error"]
    escaping = good.session_text.replace('name = "t-lockstep"', 'name = "../../../etc/x"')
    sent = {**good.as_request(), "session": {"file": "s.toml", "text": escaping}}
    reply = request(lab["sock"], {"cmd": "submit", **sent})
    assert reply["ok"] and Path(reply["dir"]).parent == lab["tmp"] / "runs", reply
    _wait_session_end(lab["sock"], Path(reply["dir"]), 60.0)
    # The CLI client reads the file first: a mistake in it is one line on stderr and exit
    # status 2, as from `session run`, before the daemon is asked anything; so is a file
    # that is not there.
    for path in (bad, tmp_path / "missing.toml"):
        cli = [sys.executable, "-m", "hilctl.cli", "session", "submit", str(path)]
        out = subprocess.run(
            [*cli, "--socket", lab["sock"]], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
        assert str(path) in out.stderr and "Traceback" not in out.stderr
    assert "session.repetitons" in out.stderr or "no such file" in out.stderr
    assert _stop(daemon)[0] == 0


def test_lockstep_session_through_the_daemon_and_sighup_reload(lab: dict) -> None:  # type: ignore[type-arg]
    daemon = _start_daemon(lab["cfg"])
    lab["procs"].append(daemon)
    _wait_state(lab["sock"], "waiting", 60.0)  # lockstep needs no end effector
    session = _session(lab["tmp"], lab["cfg"], clock="lockstep", reps=2)
    reply = submit(lab["sock"], session)
    assert reply["ok"], reply
    root = Path(reply["dir"])
    end = time.monotonic() + 120
    while time.monotonic() < end and not (root / "report.md").exists():
        time.sleep(0.2)
    status = _wait_session_end(lab["sock"], root, 30.0)
    assert status["last_session"]["result"] == "complete" and status["state"] == "waiting"
    runs = sorted(p for p in root.iterdir() if p.is_dir())
    assert [p.name for p in runs] == ["rl-apid-01", "rl-apid-02"]
    assert all((p / "cycles.csv").exists() and not (p / "INCOMPLETE").exists() for p in runs)
    # SIGHUP between sessions: a bad file is refused and the old config kept...
    good = lab["cfg"].read_text(encoding="utf-8")
    lab["cfg"].write_text(good + "[loop]\nlookahed_mm = 1.0\n", encoding="utf-8")
    daemon.send_signal(signal.SIGHUP)
    time.sleep(1.0)
    assert request(lab["sock"], {"cmd": "status"})["ok"]
    # ...a good one is taken.
    lab["cfg"].write_text(good, encoding="utf-8")
    daemon.send_signal(signal.SIGHUP)
    time.sleep(1.0)
    rc, _, err = _stop(daemon)
    assert rc == 0
    events = [json.loads(ln) for ln in err.splitlines() if ln.startswith("{")]
    refused = [e for e in events if e["event"].startswith("reload refused")]
    assert refused and "loop.lookahed_mm" in refused[0]["error"]
    assert any(e["event"] == "reloaded" for e in events)


def test_sigterm_mid_insertion_stops_safely_and_keeps_the_recording(lab: dict) -> None:  # type: ignore[type-arg]
    cfg = _write_config(lab["tmp"], depth_mm=8.0, speed_mm_s=1.0, stall_tolerant=True)
    sim, daemon = _lab_up(lab, cfg)
    reply = submit(lab["sock"], _session(lab["tmp"], cfg))
    assert reply["ok"], reply
    run = Path(reply["dir"]) / "rl-apid-01"
    end = time.monotonic() + 60
    while time.monotonic() < end:  # well into the insertion: 1 500 cycles, not a time (the
        # fresh needle track and the warm-up before the first cycle vary with this VM)
        s = request(lab["sock"], {"cmd": "status"})
        if (
            s["state"] == "running"
            and run.exists()
            and (s["run_now"] or {}).get("cycles", 0) > 1500
        ):
            break
        time.sleep(0.05)
    t_kill = time.monotonic()
    daemon.send_signal(signal.SIGTERM)
    rc, _, err = _stop(daemon)
    assert rc == 0, err
    rows = (run / "cycles.csv").read_text(encoding="utf-8").splitlines()
    assert len(rows) > 1000  # ~2 s at 1 kHz, header included
    assert "SIGTERM" in (run / "INCOMPLETE").read_text(encoding="utf-8")
    assert json.loads((run / "meta.json").read_text(encoding="utf-8"))["complete"] is False
    assert (run / "can.asc").stat().st_size > 0
    assert (Path(reply["dir"]) / "report.md").exists()
    sim.send_signal(signal.SIGTERM)
    out, _ = sim.communicate(timeout=20)
    fw = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    assert fw["enabled"] is False and fw["estops"] >= 1
    stop_ms = (fw["disabled_at_monotonic"] - t_kill) * 1000.0
    print(f"SIGTERM → drive disabled at firmware_sim: {stop_ms:.1f} ms")
    assert 0.0 < stop_ms <= 50.0


def test_daemon_config_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[daemon]\nsocket_pth = 'x'\n", encoding="utf-8")
    out = subprocess.run(
        [sys.executable, "-m", "hilctl.cli", "daemon", "--config", str(bad)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "daemon.socket_pth" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    with pytest.raises(Exception, match="socket_pth"):
        Daemon(bad)


def test_abort_and_a_fault_end_the_session_never_the_daemon(lab: dict) -> None:  # type: ignore[type-arg]
    # A realtime session whose end effector fails (NaN wavelengths from 1 mm on).
    cfg = _write_config(lab["tmp"], depth_mm=6.0, speed_mm_s=2.0, stall_tolerant=True)
    text = cfg.read_text(encoding="utf-8")
    faulty = lab["tmp"] / "faulty.toml"
    faulty.write_text(text + '[faults]\nkind = "fbg_nan"\nat_depth_mm = 1.0\n', encoding="utf-8")
    sim = _start_sim(faulty)
    lab["procs"].append(sim)
    daemon = _start_daemon(cfg)
    lab["procs"].append(daemon)
    _wait_ready(lab["sock"])
    reply = submit(lab["sock"], _session(lab["tmp"], cfg, reps=3))
    assert reply["ok"], reply
    # Idle says nothing yet: the daemon is idle before it takes the session up, too. The
    # session is over once the status names it as the last one.
    status = _wait_session_end(lab["sock"], Path(reply["dir"]), 120.0)
    assert "fault" in status["last_session"]["result"], status
    root = Path(reply["dir"])
    runs = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert runs == ["rl-apid-01"]  # the session ended at the faulted run
    assert "non-finite" in (root / "rl-apid-01" / "INCOMPLETE").read_text(encoding="utf-8")
    # The daemon is still up and takes the next session; this one is aborted.
    lock = _session(lab["tmp"], cfg, clock="lockstep", reps=3)
    slow = lab["tmp"] / "slow.toml"
    slow.write_text(text.replace("depth_mm = 6.0", "depth_mm = 60.0", 1)
                    .replace("force_stop_depth_mm = 4.5", "force_stop_depth_mm = 45.0"),
                    encoding="utf-8")  # fmt: skip
    lock.write_text(lock.read_text(encoding="utf-8").replace(str(cfg), str(slow)), encoding="utf-8")
    reply = submit(lab["sock"], lock)
    assert reply["ok"], reply
    _wait_state(lab["sock"], "running", 30.0)
    time.sleep(1.0)
    assert request(lab["sock"], {"cmd": "abort"})["ok"]
    status = _wait_session_end(lab["sock"], Path(reply["dir"]), 60.0)
    assert "aborted by the operator" in status["last_session"]["result"], status
    first = Path(reply["dir"]) / "rl-apid-01"
    assert "interrupted" in (first / "INCOMPLETE").read_text(encoding="utf-8")
    assert daemon.poll() is None
    assert _stop(daemon)[0] == 0


def _wait_file(path: Path, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not path.exists():
        time.sleep(0.1)
    assert path.exists(), f"{path} did not appear within {timeout_s} s"


def _wait_session_end(sock: str, root: Path, timeout_s: float) -> dict:  # type: ignore[type-arg]
    end = time.monotonic() + timeout_s
    status: dict = {}  # type: ignore[type-arg]
    while time.monotonic() < end:
        status = request(sock, {"cmd": "status"})
        if (status["last_session"] or {}).get("dir") == str(root):
            return status
        time.sleep(0.1)
    raise AssertionError(f"the session in {root} did not end; last status {status}")


def test_a_realtime_session_completes_with_its_report_and_the_daemon_goes_on(lab: dict) -> None:  # type: ignore[type-arg]
    """The lab's use, end to end: firmware_sim in real time, the daemon, a one-run realtime
    session to its end; the report is built from what a real run has (the FBG estimate);
    a latched end effector is refused until the operator's fault reset; the next session
    is taken; SIGTERM exits 0."""
    cfg = _write_config(lab["tmp"], depth_mm=4.0, speed_mm_s=2.0, stall_tolerant=True)
    sim, daemon = _lab_up(lab, cfg)
    session = _session(lab["tmp"], cfg)
    reply = submit(lab["sock"], session)
    assert reply["ok"], reply
    root = Path(reply["dir"])
    status = _wait_session_end(lab["sock"], root, 60.0)
    assert status["last_session"]["result"] == "complete", status
    run = root / "rl-apid-01"
    assert not (run / "INCOMPLETE").exists()
    meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
    assert meta["complete"] and meta["result"]["state"] == "done"
    assert meta["result"]["depth_final_mm"] == pytest.approx(4.0, abs=0.01)
    # The overrun counts, in the run's meta.json and in the daemon's status.
    lateness = {k: meta["result"][k] for k in ("overruns", "late_ticks", "late_frames")}
    assert all(isinstance(v, int) and v >= 0 for v in lateness.values()), meta["result"]
    assert {k: status["realtime"][k] for k in lateness} == lateness, status
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    group = summary["groups"]["RL-APID"]
    assert group["tip_source"] == "FBG estimate" and group["runs"] == 1
    assert group["tip_deflection_final_mm_mean"] is None  # no truth on a real run
    assert group["tip_final_mm_mean"] == pytest.approx(meta["result"]["tip_estimate_final_mm"])
    assert len(group["seed_error_mm_by_depth"]) == 2 and group["seed_error_mm_mean"] is not None
    assert "FBG estimate" in (root / "report.md").read_text(encoding="utf-8")
    assert (root / "fig14_tip_trajectories.png").stat().st_size > 0
    # `hilctl report` on that directory gives the same, with no traceback.
    out = subprocess.run(
        [sys.executable, "-m", "hilctl", "report", str(root)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr

    # The end effector is e-stopped from outside: latched, so no realtime run starts on it.
    from hilctl.config import load_config
    from hilctl.io.bus import make_bus
    from hilctl.io.protocol import Codec

    bus = make_bus(load_config(cfg).can)
    try:
        bus.send(Codec.load().encode("EmergencyStop", {"Source": 2, "Reason": 1}))
    finally:
        bus.shutdown()
    end = time.monotonic() + 10
    while time.monotonic() < end:
        ee = request(lab["sock"], {"cmd": "status"})["end_effector"]
        if "ESTOP" in ee["latched_faults"]:
            break
        time.sleep(0.05)
    assert ee["latched_faults"] == ["ESTOP"], ee
    refused = submit(lab["sock"], session)
    assert not refused["ok"] and "latched faults (ESTOP)" in refused["error"], refused
    reset = subprocess.run(
        [sys.executable, "-m", "hilctl", "fault-reset", "--socket", lab["sock"], "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert reset.returncode == 0, reset.stderr
    assert json.loads(reset.stdout) == {"ok": True, "cleared": ["ESTOP"], "latched_faults": []}
    reply = submit(lab["sock"], session)
    assert reply["ok"], reply
    status = _wait_session_end(lab["sock"], Path(reply["dir"]), 60.0)
    assert status["last_session"]["result"] == "complete", status
    rc, _, err = _stop(daemon)
    assert rc == 0, err
    sim.send_signal(signal.SIGTERM)
    out_text, _ = sim.communicate(timeout=20)
    fw = json.loads([ln for ln in out_text.splitlines() if ln.startswith("{")][-1])
    assert fw["fault_resets"] == 1 and fw["heartbeats"] > 0
    assert fw["heartbeat_trips"] == 0  # the daemon's clean exit said STOPPED


def _timed_status(sock: str) -> float:
    t = time.monotonic()
    reply = request(sock, {"cmd": "status"}, timeout_s=1.0)
    assert reply["ok"]
    return time.monotonic() - t


def test_status_answers_within_a_second_through_a_session_start(lab: dict) -> None:  # type: ignore[type-arg]
    daemon = _start_daemon(lab["cfg"])
    lab["procs"].append(daemon)
    _wait_state(lab["sock"], "waiting", 60.0)
    session = _session(lab["tmp"], lab["cfg"], clock="lockstep", reps=2)
    reply = submit(lab["sock"], session)
    assert reply["ok"], reply
    root = Path(reply["dir"])
    # The start (plan, warm-up of every kernel, the first replan) blocks the main thread
    # for a while; the control thread answers meanwhile. request() raises past 1 s.
    worst, replies = 0.0, 0
    end = time.monotonic() + 60
    while time.monotonic() < end:
        worst = max(worst, _timed_status(lab["sock"]))
        replies += 1
        if (request(lab["sock"], {"cmd": "status"})["last_session"] or {}).get("dir") == str(root):
            break
        time.sleep(0.02)
    print(f"status during a session start: {replies} replies, slowest {worst * 1e3:.0f} ms")
    assert replies > 10 and worst < 1.0
    assert _stop(daemon)[0] == 0


def test_control_socket_abuse_is_dropped_and_the_daemon_answers_on(lab: dict) -> None:  # type: ignore[type-arg]
    """A client that never reads, one that sends a 10 MB line, and more connections than
    the limit: each is dropped; well-behaved clients are answered throughout."""
    daemon = _start_daemon(lab["cfg"])
    lab["procs"].append(daemon)
    _wait_state(lab["sock"], "waiting", 60.0)
    sock = lab["sock"]
    # A client that sends requests and never reads the replies (~1 MB of them).
    deaf = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    deaf.connect(sock)
    deaf.sendall(b'{"cmd": "status"}\n' * 4000)
    # A client that sends one 10 MB line: dropped before the line ends.
    big = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    big.connect(sock)
    big.settimeout(10.0)
    with pytest.raises(OSError):  # EPIPE / ECONNRESET once the daemon has dropped it
        big.sendall(b"x" * 10_000_000)
    # More connections than the limit (16), all idle: the crowd evicts its own oldest, and
    # a client that asks at once is answered meanwhile.
    crowd = []
    for _ in range(40):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(sock)
        crowd.append(c)
    assert _timed_status(sock) < 1.0
    time.sleep(0.5)
    closed = 0
    for c in crowd:
        c.settimeout(0.2)
        with contextlib.suppress(TimeoutError):
            try:
                data = c.recv(4096)
            except ConnectionResetError:
                data = b""
            closed += data == b"" or b"too many connections" in data
    assert closed >= 40 - 16 - 1, closed  # at most the limit stays (the status took one)
    for c in crowd:
        c.close()
    time.sleep(0.3)
    assert _timed_status(sock) < 1.0  # answered after all of it
    status = request(sock, {"cmd": "status"})
    assert status["control_socket"]["dropped"] >= 2 + closed, status["control_socket"]
    # The deaf client was dropped: it finds the end of the stream (or a reset: the daemon
    # closed it with requests unread), not 4000 replies.
    deaf.settimeout(5.0)
    received = b""
    with contextlib.suppress(ConnectionResetError):
        while chunk := deaf.recv(1 << 20):
            received += chunk
    assert received.count(b"\n") < 4000
    deaf.close()
    big.close()
    assert _stop(daemon)[0] == 0


def test_sighup_with_a_new_socket_path_keeps_the_old_one_until_exit(lab: dict) -> None:  # type: ignore[type-arg]
    daemon = _start_daemon(lab["cfg"])
    lab["procs"].append(daemon)
    _wait_state(lab["sock"], "waiting", 60.0)
    moved = lab["tmp"] / "moved.sock"
    text = lab["cfg"].read_text(encoding="utf-8")
    lab["cfg"].write_text(text.replace(lab["sock"], str(moved)), encoding="utf-8")
    daemon.send_signal(signal.SIGHUP)
    time.sleep(1.0)
    assert request(lab["sock"], {"cmd": "status"})["ok"]  # still served where it was bound
    assert not moved.exists()
    assert _stop(daemon)[0] == 0
    assert not os.path.exists(lab["sock"]) and not moved.exists()  # nothing left behind


def test_a_daemon_on_a_virtual_bus_is_refused_in_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "virtual.toml"
    cfg.write_text(
        f'[can]\ninterface = "virtual"\n[daemon]\nsocket_path = "{tmp_path / "d.sock"}"\n'
        "realtime_priority = 0\nlock_memory = false\n",
        encoding="utf-8",
    )
    out = subprocess.run(
        [sys.executable, "-m", "hilctl.cli", "daemon", "--config", str(cfg)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("hilctl: error:")]
    assert len(errors) == 1 and "can.interface" in errors[0] and "virtual" in errors[0]
    assert not (tmp_path / "d.sock").exists()  # the socket it had bound is gone


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO and the memory lock need root")
def test_the_readme_service_example_never_starves_the_heartbeat(tmp_path: Path) -> None:
    """The README's lab on one machine, as root: the daemon at config/daemon.toml's
    real-time priority with its memory locked, firmware_sim at SCHED_FIFO above it. A
    lockstep session first: it runs at the ordinary priority, and the daemon goes on
    sending its heartbeat and reading the FBG stream. Then the shipped real-time session is
    taken (nothing latched) and runs; the end effector never missed a heartbeat."""
    from hilctl.config import HilctlConfig, load_config
    from hilctl.devtools.lab import Lab, free_tcp_port

    root = Path(__file__).resolve().parents[2]
    data = load_config(root / "config" / "daemon.toml").model_dump()
    data["can"]["udp_port"] = random.randint(40000, 60000)
    data["demodulator"]["tcp_port"] = free_tcp_port()
    data["daemon"].update(socket_path=str(tmp_path / "d.sock"), out_dir=str(tmp_path / "runs"))
    cfg = HilctlConfig.model_validate(data)
    assert cfg.daemon.realtime_priority > 0 and cfg.daemon.lock_memory
    with Lab(tmp_path, cfg, sim_prefix=["chrt", "-f", "60"]) as lab:
        assert lab.daemon is not None
        lockstep = lab.submit(lab.session("lockstep", repetitions=2, clock="lockstep"))
        assert lockstep["ok"], lockstep
        lab.wait_state("running", 30.0)
        policies = set()
        while lab.status()["state"] == "running":
            policies.add(os.sched_getscheduler(lab.daemon.pid))  # the main thread
            time.sleep(0.2)
        assert policies == {os.SCHED_OTHER}, policies
        status = lab.wait_session_end(lockstep, 300.0)
        assert status["last_session"]["result"] == "complete", status
        assert status["end_effector"]["latched_faults"] == [], status
        assert "SCHED_FIFO" in status["privileges"]["heartbeat"], status["privileges"]
        realtime = lab.submit(root / "config" / "sessions" / "realtime-demo.toml")
        assert realtime["ok"], realtime
        lab.wait_state("running", 30.0)

        seen: set[int] = set()

        def running_or_over() -> bool:
            now = lab.status()
            run = now.get("run_now") or {}
            if now["session_dir"] == realtime["dir"] and run.get("state") == "active":
                seen.add(os.sched_getscheduler(lab.daemon.pid))  # type: ignore[union-attr]
                return run.get("cycles", 0) > 200
            return (now.get("last_session") or {}).get("number") == realtime["number"]

        lab.wait(running_or_over, "the real-time run under way, or over")
        status = lab.wait_session_end(realtime, 300.0)
        result = status["last_session"]["result"]
        # A stall of this VM longer than a silence timeout stops the run safely before it is
        # seen active; else its main thread was seen, at FIFO.
        stalled = "no drive status" in result or "no FBG frame" in result
        assert seen == {os.SCHED_FIFO} or (not seen and stalled), (seen, result)
    fw = lab.sim_report
    print(f"realtime-demo beside FIFO firmware_sim: {status['last_session']['result']}")
    assert fw["heartbeat_trips"] == 0 and fw["heartbeats"] > 0, fw
