"""The lab PC's faults: what goes wrong around a run rather than on the bus (a disk that
fills, the recorder dying, the end effector rebooting, a crowd on the control socket, the
operator's mistakes), each against the service as a lab runs it (:class:`~.lab.Lab`).

Each scenario returns its figures: the time from the fault to the zero-force command (at the
end effector, from firmware_sim's CLOCK_MONOTONIC stamp of the first DriveCommand with
Enable = 0, where firmware_sim lives through the fault; else hilctl's own, from its log),
what the run's files hold afterwards, and what the daemon says. Used by
``tests/service/test_lab_faults.py`` and ``tools/lab_faults.py``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

from hilctl.devtools.lab import Lab, lab_config
from hilctl.recording import topics

#: Where a fault starts in a run (mm): past the first replan, well before the end.
FAULT_DEPTH_MM = 1.0


@contextlib.contextmanager
def small_disk(where: Path, size_mb: float) -> Iterator[Path]:
    """A tmpfs of ``size_mb`` mounted at ``where`` for the block; RuntimeError if it cannot
    be mounted (it needs root)."""
    where.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={int(size_mb * 1024)}k", "tmpfs", str(where)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    if mounted.returncode != 0:
        raise RuntimeError(f"a tmpfs cannot be mounted here: {mounted.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _run_dir(reply: dict[str, Any], label: str = "rl-apid-01") -> Path:
    return Path(reply["dir"]) / label


def _wait_depth(lab: Lab, depth_mm: float) -> None:
    def deep() -> bool:
        now = lab.status()
        run = now.get("run_now") or {}
        return now["state"] == "running" and (run.get("depth_mm") or 0) >= depth_mm

    lab.wait(deep, f"the run past {depth_mm} mm")


def _logged_stop_s(lab: Lab, after_wall_s: float) -> float | None:
    """The wall time of the first safe stop the daemon logged after ``after_wall_s``."""
    for line in lab.daemon_log().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if entry.get("event") != "safe_stop":
            continue
        at = datetime.fromisoformat(entry["timestamp"].replace("Z", "+00:00")).timestamp()
        if at >= after_wall_s:
            return float(at)
    return None


def _files(run: Path) -> dict[str, Any]:
    """What a run's directory holds: meta.json's verdict, INCOMPLETE's first line, and the
    recording as the seeking reader (its summary) and the streaming one see it."""
    from mcap.reader import make_reader  # lazy: the dev extra's reader, not the product's
    from mcap.stream_reader import StreamReader  # lazy: as above

    meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
    incomplete = run / "INCOMPLETE"
    out: dict[str, Any] = {
        "state": meta["result"].get("state"),
        "stop_reason": meta["result"].get("stop_reason"),
        "complete": meta.get("complete"),
        "recording": meta.get("recording"),
        "incomplete": (
            incomplete.read_text(encoding="utf-8").splitlines()[0] if incomplete.exists() else None
        ),
        "rows": meta.get("rows"),
    }
    mcap = run / "run.mcap"
    try:
        with mcap.open("rb") as f:
            summary = make_reader(f).get_summary()
        out["mcap_summary"] = summary is not None and summary.statistics is not None
    except Exception as err:  # what an ordinary reader says of a file with no end
        out["mcap_summary"] = False
        out["mcap_error"] = type(err).__name__
    cycles = 0
    with contextlib.suppress(Exception), mcap.open("rb") as f:
        channels: dict[int, str] = {}
        for record in StreamReader(f, skip_magic=False).records:
            name = type(record).__name__
            if name == "Channel":
                channels[record.id] = record.topic  # type: ignore[attr-defined]
            elif name == "Message" and channels.get(record.channel_id) == topics.CYCLE:  # type: ignore[attr-defined]
                cycles += 1
    out["mcap_cycles_streamed"] = cycles
    return out


def operator_requests(run: Path) -> list[dict[str, Any]]:
    """The ``operator_request`` events of a run's recording (who submitted it, who aborted
    it), as the ordinary reader gives them."""
    from mcap.reader import make_reader  # lazy: the dev extra's reader, not the product's

    with (run / "run.mcap").open("rb") as f:
        events = [
            json.loads(message.data)
            for _, _, message in make_reader(f).iter_messages(topics=[topics.EVENTS])
        ]
    return [e for e in events if e["event"] == "operator_request"]


def _logged_requests(lab: Lab) -> list[dict[str, Any]]:
    """The daemon's log lines of the requests that move or reset anything."""
    out = []
    for line in lab.daemon_log().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            entry = json.loads(line)
            if entry.get("event") == "request":
                out.append({k: entry.get(k) for k in ("cmd", "ok", "uid", "pid")})
    return out


def disk_full_realtime(work: Path) -> dict[str, Any]:
    """The out dir a 48 MB tmpfs; mid-insertion a file takes all but 2 MB of it (under
    ``[output] min_free_mb`` = 6): the run stops safely, the session with it; the next
    submit is refused until the file is gone (and the stop's latch reset), then taken."""
    work.mkdir(parents=True, exist_ok=True)
    with small_disk(work / "disk", 48) as disk:
        cfg = lab_config(
            work, depth_mm=6.0, speed_mm_s=2.0, output={"min_free_mb": 6.0, "reserve_mb": 2.0},
            daemon={"out_dir": str(disk / "runs")},
        )  # fmt: skip
        with Lab(work / "lab", cfg) as lab:
            session = lab.session("full", repetitions=2)
            reply = lab.submit(session)
            assert reply["ok"], reply
            _wait_depth(lab, FAULT_DEPTH_MM)
            filler = disk / "filler"
            st = os.statvfs(disk)
            # The fill's start is the fault's time: the run's disk watch may see the space
            # go while the allocation is still under way, so its end would come after the
            # stop on a loaded machine (and the stop's time be taken for the next one's).
            at, at_wall = time.monotonic(), time.time()
            with filler.open("wb") as f:
                os.posix_fallocate(f.fileno(), 0, st.f_bavail * st.f_frsize - 2_000_000)
            ended = lab.wait_session_end(reply, 60.0)
            refused = lab.submit(session)
            filler.unlink()
            lab.fault_reset()  # the safe stop latched the end effector's ESTOP
            taken = lab.submit(session)
            if taken.get("ok"):
                lab.wait_session_end(taken, 120.0)
            runs = sorted(p.name for p in Path(reply["dir"]).iterdir() if p.is_dir())
            files = _files(_run_dir(reply))
            logged = _logged_stop_s(lab, at_wall)
            alive = lab.daemon is not None and lab.daemon.poll() is None
    return {
        "fault": "disk full (real time)",
        "zero_force_ms": _disabled_after_ms(lab.sim_report, at),
        "measured_at": "firmware_sim",
        "hilctl_stop_ms": (logged - at_wall) * 1e3 if logged else None,
        "session_result": ended["last_session"]["result"],
        "runs": runs,
        "files": files,
        "refused": refused.get("error", ""),
        "taken_after_room": bool(taken.get("ok")),
        "taken_error": taken.get("error", ""),
        "daemon_alive": alive,
    }


def disk_full_lockstep(work: Path) -> dict[str, Any]:
    """``hilctl session run`` (lockstep, two runs) with its out dir a 3 MB tmpfs that the
    first run fills: the run stops safely at the cycle the free space falls under
    ``[output] min_free_mb``, the session with it, and the CLI says so in one line."""
    import sys  # lazy: only this scenario starts the CLI

    work.mkdir(parents=True, exist_ok=True)
    (work / "scenario.toml").write_text(
        "[insertion]\ndepth_mm = 40.0\n[seeds]\ndepths_mm = [20.0, 40.0]\n"
        "[plan]\nforce_stop_depth_mm = 30.0\n[output]\nmin_free_mb = 1.5\nreserve_mb = 0.6\n",
        encoding="utf-8",
    )
    session = work / "session.toml"
    session.write_text(
        '[session]\nname = "full"\nconfig = "scenario.toml"\nrepetitions = 2\n'
        '[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    with small_disk(work / "disk", 3) as disk:
        out = subprocess.run(
            [sys.executable, "-m", "hilctl", "session", "run", str(session), "--out", str(disk),
             "--jobs", "1"],
            capture_output=True, text=True, timeout=600, check=False,
        )  # fmt: skip
        (root,) = disk.iterdir()
        runs = sorted(p.name for p in root.iterdir() if p.is_dir())
        files = _files(root / runs[0])
    lines = out.stderr.strip().splitlines()
    return {
        "fault": "disk full (lockstep)",
        "zero_force_ms": 0.0,  # lockstep: the zero-force command goes in the stopping cycle
        "measured_at": "the stopping cycle (lockstep)",
        "session_result": lines[-1] if lines else "",
        "exit_code": out.returncode,
        "tracebacks": out.stderr.count("Traceback"),
        "runs": runs,
        "files": files,
    }


def _disabled_after_ms(fw: dict[str, Any], at: float) -> float | None:
    """The time (ms) from ``at`` (CLOCK_MONOTONIC) to firmware_sim's first disable of its
    drive after it, from its exit report (None: none came)."""
    after = [t for t in fw.get("disables_at_monotonic") or [] if t >= at]
    return (after[0] - at) * 1e3 if after else None


def _recorder_pid(lab: Lab) -> int:
    pid = lab.status()["recorder"]["pid"]
    assert isinstance(pid, int)
    return pid


def recorder_killed(work: Path, written_bytes: int = 600_000) -> dict[str, Any]:
    """SIGKILL the recorder process mid-insertion, once its file has a few chunks (a 10 mm
    insertion; the recorder, at SCHED_IDLE, may lag the run by seconds on a busy machine):
    the run stops safely (an insertion that nobody records is not an experiment), its
    files say so, the next session gets a new recorder and completes."""
    with Lab(work, lab_config(work, depth_mm=10.0, speed_mm_s=2.0)) as lab:
        reply = lab.submit(lab.session("rec"))
        assert reply["ok"], reply
        mcap = _run_dir(reply) / "run.mcap"
        lab.wait_state("running", 30.0)

        def written() -> bool:
            if lab.status()["state"] != "running":
                raise RuntimeError("the run ended before its recording had a chunk")
            return mcap.exists() and mcap.stat().st_size >= written_bytes

        lab.wait(written, f"{written_bytes} bytes of run.mcap")
        old = _recorder_pid(lab)
        os.kill(old, signal.SIGKILL)
        at, at_wall = time.monotonic(), time.time()
        ended = lab.wait_session_end(reply, 60.0)
        lab.fault_reset()  # the safe stop latched the end effector's ESTOP
        again = lab.submit(lab.session("rec"))
        after = lab.wait_session_end(again, 120.0) if again.get("ok") else {}
        new = _recorder_pid(lab)
        files = _files(_run_dir(reply))
        next_files = _files(_run_dir(again)) if again.get("ok") else {}
        logged = _logged_stop_s(lab, at_wall)
        restarted = "the recorder process was gone" in lab.daemon_log()
    return {
        "fault": "recorder killed",
        "zero_force_ms": _disabled_after_ms(lab.sim_report, at),
        "measured_at": "firmware_sim",
        "hilctl_stop_ms": (logged - at_wall) * 1e3 if logged else None,
        "session_result": ended["last_session"]["result"],
        "files": files,
        "next_session": (after.get("last_session") or {}).get("result"),
        "next_files": next_files,
        "recorder_restarted": restarted and new != old,
    }


def other_dbc_revision(where: Path) -> Path:
    """A DBC file with the same messages as hilctl's and one comment changed, in ``where``:
    another revision of the protocol file, whose CRC-32 differs."""
    from hilctl.dbc import dbc_text  # lazy: only this scenario needs the file's text

    where.mkdir(parents=True, exist_ok=True)
    other = where / "other.dbc"
    revised = dbc_text().replace('CM_ BO_ 1796 "', 'CM_ BO_ 1796 "A later revision. ')
    if revised == dbc_text():
        raise RuntimeError("the DBC has no comment on IdentityRequest (1796) to revise")
    other.write_text(revised, encoding="utf-8")
    return other


def end_effector_reboot(work: Path, other_dbc: Path | None = None) -> dict[str, Any]:
    """firmware_sim killed mid-insertion and started again (a power cycle): the run stops
    safely, the reboot is latched (a realtime submit refused) until ``fault-reset``, then a
    session completes. ``other_dbc``: the restarted end effector speaks another protocol
    revision (it is refused whatever the reset)."""
    cfg = lab_config(work, depth_mm=6.0, speed_mm_s=2.0)
    with Lab(work, cfg) as lab:
        reply = lab.submit(lab.session("boot", repetitions=2))
        assert reply["ok"], reply
        _wait_depth(lab, FAULT_DEPTH_MM)
        at_wall = time.time()
        lab.kill_sim()
        ended = lab.wait_session_end(reply, 60.0)
        if other_dbc is not None:
            data = cfg.model_dump()
            data["end_effector"]["dbc"] = str(other_dbc)
            lab.start_sim(type(cfg).model_validate(data))
        else:
            lab.start_sim()

        def told(word: str) -> bool:
            ee = lab.status()["end_effector"]
            return bool(ee["rebooted"] if word == "rebooted" else ee["identity"])

        lab.wait(lambda: told("rebooted"), "the daemon to see the reboot", 30.0)
        said = lab.status()["end_effector"]
        refused = lab.submit(lab.session("boot"))
        reset = lab.fault_reset()
        taken = lab.submit(lab.session("boot"))
        after = lab.wait_session_end(taken, 120.0) if taken.get("ok") else {}
        runs = sorted(p.name for p in Path(reply["dir"]).iterdir() if p.is_dir())
        files = _files(_run_dir(reply))
        logged = _logged_stop_s(lab, at_wall)
    return {
        "fault": "end effector reboot" + (" (another DBC)" if other_dbc else ""),
        "zero_force_ms": None,  # the end effector lost power: its drive is off
        "measured_at": "hilctl (firmware_sim is dead)",
        "hilctl_stop_ms": (logged - at_wall) * 1e3 if logged else None,
        "session_result": ended["last_session"]["result"],
        "runs": runs,
        "files": files,
        "end_effector": said,
        "refused": refused.get("error", ""),
        "reset": reset,
        "taken_after_reset": bool(taken.get("ok")),
        "refused_after_reset": taken.get("error", ""),
        "next_session": (after.get("last_session") or {}).get("result"),
    }


def held_connections(work: Path, crowd: int = 50) -> dict[str, Any]:
    """``crowd`` connections held open, half of them with half a request written, while the
    operator asks for the status, and submits, and aborts: each of the operator's requests
    is answered; the slowest answer is the figure."""
    with Lab(work, lab_config(work, depth_mm=6.0, speed_mm_s=2.0)) as lab:
        held = []
        for i in range(crowd):
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.connect(lab.sock)
            if i % 2:
                c.sendall(b'{"cmd": "sta')
            held.append(c)
        worst, answered, asked = 0.0, 0, 0
        for _ in range(20):
            t = time.monotonic()
            asked += 1
            with contextlib.suppress(Exception):
                answered += bool(lab.status().get("ok"))
            worst = max(worst, time.monotonic() - t)
        reply = lab.submit(lab.session("crowd"))
        aborted: dict[str, Any] = {}
        if reply.get("ok"):
            _wait_depth(lab, FAULT_DEPTH_MM)
            aborted = lab.ask("abort")
            lab.wait_session_end(reply, 60.0)
        for c in held:
            c.close()
        dropped = lab.status()["control_socket"]["dropped"]
        recorded = operator_requests(_run_dir(reply)) if reply.get("ok") else []
        logged = _logged_requests(lab)
    return {
        "fault": f"{crowd} held connections",
        "zero_force_ms": None,
        "measured_at": "—",
        "status_answered": f"{answered}/{asked}",
        "status_worst_ms": worst * 1e3,
        "submit_ok": bool(reply.get("ok")),
        "abort_ok": bool(aborted.get("ok")),
        "dropped": dropped,
        "recorded_requests": recorded,
        "logged_requests": logged,
    }


def operator_mistakes(work: Path) -> dict[str, Any]:
    """What an operator gets wrong: ``abort`` with nothing running, a second ``submit``
    while one runs, ``fault-reset`` while a run is active, and a session file changed on
    disk after its submit (the run uses what was submitted)."""
    with Lab(work, lab_config(work, depth_mm=6.0, speed_mm_s=2.0)) as lab:
        idle_abort = lab.ask("abort")
        session = lab.session("ops")
        reply = lab.submit(session)
        assert reply["ok"], reply
        # Changed on disk once submitted: the daemon has the text; the run must not see this.
        scenario = json.loads(lab.cfg_path.read_text(encoding="utf-8"))
        scenario["insertion"]["depth_mm"] = 9.0
        lab.cfg_path.write_text(json.dumps(scenario), encoding="utf-8")
        lab.wait_state("running", 30.0)
        second = lab.submit(session)
        reset = lab.ask("fault_reset")
        lab.wait_session_end(reply, 60.0)
        config = json.loads((_run_dir(reply) / "config.json").read_text(encoding="utf-8"))
        meta = json.loads((_run_dir(reply) / "meta.json").read_text(encoding="utf-8"))
    return {
        "fault": "operator mistakes",
        "abort_idle": idle_abort.get("error", ""),
        "second_submit": second.get("error", ""),
        "fault_reset_running": reset.get("error", ""),
        "config_depth_mm": config["insertion"]["depth_mm"],
        "run_depth_final_mm": meta["result"].get("depth_final_mm"),
    }
