"""One fault-injection run (issue 7): the daemon's real-time loop in this process against
``python -m firmware_sim --clock realtime`` with a ``[faults]`` kind, over udp_multicast on
the ff11 group (or a socketcan channel), FBG frames on firmware_sim's Hyperion stream.

The figures: whether the loop reached the safe state and why, the time from injection to the
first drive disable seen *at firmware_sim* (both stamps on CLOCK_MONOTONIC, which is
system-wide), and whether the cycle data is complete up to the stop. ``sigkill`` kills
firmware_sim mid-insertion; it cannot report, so that time is the loop's own (kill →
safe stop). Used by ``tests/integration/test_faults.py`` and ``tools/fault_table.py``.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from firmware_sim.config import FAULT_KINDS
from hilctl.config import HilctlConfig
from hilctl.control.realtime import run_insertion
from hilctl.experiments.fwsim_process import FirmwareSim
from hilctl.experiments.simulate import nominal_plan
from hilctl.io.bus import make_bus
from hilctl.io.demodulators import make_demodulator
from hilctl.io.protocol import Codec, DriveFault
from hilctl.service.control_socket import request, submit
from hilctl.service.run_view import RunView

#: Every fault of the suite: the [faults] kinds, and the ones done from outside.
#: docs/faults.md's title: tools/fault_table.py writes its bus sections, tools/lab_faults.py
#: the lab PC's and the soak's.
FAULTS_DOC_TITLE = "# Faults: on the bus, the end effector on its own, and the lab PC"
SUITE: tuple[str, ...] = (*[k for k in FAULT_KINDS if k != "none"], "sigkill")
#: Where the fault starts (early: 0.25 s in, so that few runs meet a VM stall first), and
#: the insertion (4 mm at 2 mm/s: 2 s of real time).
AT_DEPTH_MM = 0.5


def fault_config(
    kind: str, can_interface: str = "udp_multicast", channel: str = "", tolerant: bool = False
) -> HilctlConfig:
    """The fault run's config. ``tolerant``: every silence timeout at 100–200 ms, both ends,
    for a run that must last to its end through this VM's stalls (a fault that is *not* to
    stop the run: the temperature step)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        tcp_port = int(s.getsockname()[1])
    base = HilctlConfig()
    data = base.model_dump()
    data["insertion"].update(depth_mm=4.0, speed_mm_s=2.0)
    data["seeds"].update(depths_mm=[2.0, 4.0])
    data["plan"].update(force_stop_depth_mm=3.0)
    data["can"].update(
        interface=can_interface, channel=channel, udp_port=random.randint(40000, 60000)
    )
    data["demodulator"].update(kind="hyperion", host="127.0.0.1", tcp_port=tcp_port)
    data["daemon"].update(realtime_priority=0, lock_memory=False)
    if kind != "sigkill":
        data["faults"].update(kind=kind, at_depth_mm=AT_DEPTH_MM)
    if tolerant:
        data["loop"].update(fbg_silence_cycles=100, overrun_budget_ms=100.0)
        data["end_effector"].update(watchdog_ms=200.0)
        data["can"].update(status_timeout_ms=200.0)
    return HilctlConfig.model_validate(data)


def run_fault_retrying(
    kind: str, can_interface: str = "udp_multicast", channel: str = "", attempts: int = 6
) -> dict[str, Any]:
    """:func:`run_fault` again (up to ``attempts``) when the run stopped *before* the
    injection. A shared VM loses CPU to its hypervisor in stalls as long as a silence
    timeout, and such a stall stops the run safely before the fault is reached. The
    attempts are counted in the result (``attempts``)."""
    for n in range(1, attempts + 1):
        out = run_fault(kind, can_interface, channel)
        out["attempts"] = n
        if out["injected"]:
            return out
    return out


def run_fault(
    kind: str, can_interface: str = "udp_multicast", channel: str = "", tolerant: bool = False
) -> dict[str, Any]:
    """Run one insertion with ``kind`` injected; returns the figures (see the module doc)."""

    cfg = fault_config(kind, can_interface, channel, tolerant)
    plan = nominal_plan(cfg)
    events: list[tuple[float, str, dict[str, object]]] = []
    view = RunView()  # the run's depth, for the kill
    killed_at: list[float] = []
    with FirmwareSim(cfg, "realtime") as sim:
        bus = make_bus(cfg.can)
        demod = make_demodulator(cfg)
        demod.open()

        def poll() -> None:
            depth_mm = view.row[1] if view.row is not None else 0.0
            if kind == "sigkill" and not killed_at and depth_mm >= AT_DEPTH_MM:
                killed_at.append(time.monotonic())
                sim.kill()

        result = run_insertion(
            cfg,
            bus,
            demod,
            "rl-apid",
            plan,
            poll=poll,
            observer=view,
            on_event=lambda name, fields: events.append((time.monotonic(), name, fields)),
            max_seconds=15.0,
        )
        demod.close()
        bus.shutdown()
    fw = sim.report
    loop = result.loop
    assert loop is not None  # run_insertion always makes its loop
    stop_t = next((t for t, name, _ in events if name == "safe_stop"), None)
    injected = (fw.get("faults_injected") or {}).get("injected_at_monotonic")
    if kind == "sigkill":
        injected = killed_at[0] if killed_at else None
        zero_ms = (stop_t - injected) * 1e3 if (stop_t and injected) else None
        measured_at = "hilctl (firmware_sim is dead)"
    else:
        disabled = fw.get("disabled_at_monotonic")
        zero_ms = (disabled - injected) * 1e3 if (disabled and injected) else None
        measured_at = "firmware_sim"
    if str(loop.state) == "done":
        zero_ms = None  # no stop was called for: the run ended normally
    rec = loop.recorder
    depth_col = rec.column("depth_mm")
    return {
        "fault": kind,
        "state": str(loop.state),
        "stop_reason": loop.stop_reason,
        "injected": injected is not None,
        "injection_to_zero_force_ms": zero_ms,
        "measured_at": measured_at,
        "rows": int(rec.n),
        "good_cycles": loop.counters["fbg_frames"] - loop.counters["fbg_bad"],
        "last_recorded_depth_mm": float(depth_col[-1]) if rec.n else None,
        "can_counters": {k: v for k, v in vars(loop.codec.counters).items() if v and k != "good"},
        "fbg_bad_frames": loop.counters["fbg_bad"],
        "fbg_order_faults": loop.frame_order.faults,
        "drive_enabled_at_end": fw.get("enabled"),
        "true_tip_final_mm": fw.get("tip_mm"),
        "sim_max_tick_late_ms": fw.get("max_tick_late_ms"),
        "tip_estimate_final_mm": float(rec.column("tip_estimate_mm")[-1]) if rec.n else None,
        "result": result,
    }


#: The SIGKILL-the-controller run: a 30 mm insertion at 5 mm/s, killed once past this depth
#: with a corrective force of at least KILL_FORCE_N applied (so that "force back to zero" is
#: a change to see). Force within FORCE_ZERO_N of zero counts as zero (the load cell's
#: offset is 0.05 N, its noise 0.02 N).
KILL_DEPTH_MM = 8.0
KILL_FORCE_N = 0.5
FORCE_ZERO_N = 0.2


def run_controller_kill(work_dir: str | Path, observe_s: float = 1.5) -> dict[str, Any]:
    """SIGKILL ``hilctl daemon`` mid-insertion (a realtime session against ``python -m
    firmware_sim --clock realtime``, separate processes), and time, on the bus, what the end
    effector does on its own: when its reported depth stops rising, and when its reported
    force is back within FORCE_ZERO_N of zero for good. Both from the kill, on
    CLOCK_MONOTONIC (this process stamps the kill and each frame as it arrives)."""

    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    base = fault_config("sigkill").model_dump()
    base["insertion"].update(depth_mm=30.0, speed_mm_s=5.0)
    base["seeds"].update(depths_mm=[15.0, 30.0])
    base["plan"].update(force_stop_depth_mm=25.0)
    # hilctl's own supervisor tolerates this VM's stalls, so that the run is still going
    # when the kill comes; the end effector's timeouts, which are measured, are the defaults.
    base["loop"].update(fbg_silence_cycles=100, overrun_budget_ms=100.0)
    base["can"].update(status_timeout_ms=200.0)
    sock = str(work / "hilctl.sock")
    base["daemon"].update(socket_path=sock, out_dir=str(work / "runs"))
    cfg = HilctlConfig.model_validate(base)
    cfg_path = work / "daemon.json"
    cfg_path.write_text(cfg.model_dump_json(), encoding="utf-8")
    session = work / "session.toml"
    session.write_text(
        f'[session]\nname = "kill"\nconfig = "{cfg_path}"\nrepetitions = 1\n'
        'clock = "realtime"\n[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    codec = Codec.load()
    names = {codec.message(n).frame_id: n for n in ("DriveStatus", "StageStatus")}
    seen: list[tuple[float, str, dict[str, Any]]] = []
    stop = threading.Event()
    listener = make_bus(cfg.can)

    def listen() -> None:
        while not stop.is_set():
            msg = listener.recv(0.05)
            if msg is not None and msg.arbitration_id in names:
                name = names[msg.arbitration_id]
                signals = codec.message(name).decode(bytes(msg.data), decode_choices=False)
                seen.append((time.monotonic(), name, dict(signals)))  # type: ignore[arg-type]

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    daemon: subprocess.Popen[str] | None = None
    killed_at: float | None = None
    try:
        with FirmwareSim(cfg, "realtime") as sim:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "hilctl", "daemon", "--config", str(cfg_path)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            _wait(lambda: _status(request, sock).get("state") == "idle", 60.0, "daemon idle")
            # It may have missed the boot frame: it asks who the end effector is every 1 s.
            _wait(lambda: bool((_status(request, sock).get("end_effector") or {}).get("identity")),
                  30.0, "the end effector's identity")  # fmt: skip
            reply = submit(sock, session)
            if not reply.get("ok"):
                raise RuntimeError(f"submit refused: {reply}")

            def under_force() -> bool:
                stage = [s for _, n, s in seen[-50:] if n == "StageStatus"]
                drive = [s for _, n, s in seen[-50:] if n == "DriveStatus"]
                return bool(
                    stage
                    and drive
                    and stage[-1]["DepthMm"] >= KILL_DEPTH_MM
                    and abs(drive[-1]["ForceN"]) >= KILL_FORCE_N
                    and drive[-1]["State"] == 1
                )

            try:
                _wait(under_force, 30.0, "the insertion under force")
            except RuntimeError as err:  # say what the end effector said last: a fault
                # latched before the kill (this VM stalled past a watchdog) is no result
                said = [s for _, n, s in seen if n == "DriveStatus"][-1:]
                said += [s for _, n, s in seen if n == "StageStatus"][-1:]
                last = {k: v for s in said for k, v in s.items() if k != "Crc"}
                raise RuntimeError(f"{err}; the end effector's last status: {last}") from None
            os.kill(daemon.pid, signal.SIGKILL)
            killed_at = time.monotonic()
            daemon.wait(timeout=10)
            time.sleep(observe_s)
        fw = sim.report
    finally:
        stop.set()
        thread.join(timeout=5)
        listener.shutdown()
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.wait(timeout=10)
    after = [(t, n, s) for t, n, s in seen if killed_at is not None and t >= killed_at]
    stage = [(t, s["DepthMm"]) for t, n, s in after if n == "StageStatus"]
    drive = [(t, s) for t, n, s in after if n == "DriveStatus"]
    depth_at_kill = stage[0][1] if stage else None
    top = max((d for _, d in stage), default=math.nan)
    rising = [t for t, d in stage if d >= top - 1e-9]
    not_zero = [t for t, s in drive if abs(s["ForceN"]) > FORCE_ZERO_N]
    faults = drive[-1][1]["Faults"] if drive else 0
    if killed_at is None:  # unreachable: the wait above raises first
        raise RuntimeError("the controller was not killed")
    return {
        "depth_at_kill_mm": depth_at_kill,
        "depth_held_mm": top,
        "force_at_kill_n": drive[0][1]["ForceN"] if drive else None,
        "stage_stopped_ms": (rising[0] - killed_at) * 1e3 if rising else None,
        "force_zero_ms": ((not_zero[-1] if not_zero else killed_at) - killed_at) * 1e3,
        "frames_after_kill": len(after),
        "latched_faults": [f.name for f in DriveFault if faults & f],
        "firmware_sim_watchdog_trips": fw.get("watchdog_trips"),
        "firmware_sim_heartbeat_trips": fw.get("heartbeat_trips"),
        "firmware_sim_max_tick_late_ms": fw.get("max_tick_late_ms"),
        "firmware_sim": json.loads(json.dumps(fw)),
    }


def _status(request: Any, sock: str) -> dict[str, Any]:
    try:
        return dict(request(sock, {"cmd": "status"}, timeout_s=1.0))
    except Exception:
        return {}


def _wait(cond: Any, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.02)
    raise RuntimeError(f"timed out waiting for {what}")
