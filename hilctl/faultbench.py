"""One fault-injection run (issue 7): the daemon's real-time loop in this process against
``python -m firmware_sim --clock realtime`` with a ``[faults]`` kind, over udp_multicast on
the ff11 group (or a socketcan channel), FBG frames on firmware_sim's Hyperion stream.

The figures: whether the loop reached the safe state and why, the time from injection to the
first drive disable seen *at firmware_sim* (both stamps on CLOCK_MONOTONIC, which is
system-wide), and whether the cycle data is complete up to the stop. ``sigkill`` kills
firmware_sim mid-insertion; it cannot report, so that time is the loop's own (kill →
safe stop). Used by ``tests/test_faults.py`` and ``tools/fault_table.py``.
"""

from __future__ import annotations

import random
import socket
import time
from typing import Any

from hilctl.config import FAULT_KINDS, HilctlConfig

#: Every fault of the suite: the [faults] kinds, and the ones done from outside.
SUITE: tuple[str, ...] = (*[k for k in FAULT_KINDS if k != "none"], "sigkill")
#: Where the fault starts (early: 0.25 s in, so that few runs meet a VM stall first), and
#: the insertion (4 mm at 2 mm/s: 2 s of real time).
AT_DEPTH_MM = 0.5


def fault_config(
    kind: str, can_interface: str = "udp_multicast", channel: str = ""
) -> HilctlConfig:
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
    return HilctlConfig.model_validate(data)


def run_fault_retrying(
    kind: str, can_interface: str = "udp_multicast", channel: str = "", attempts: int = 6
) -> dict[str, Any]:
    """:func:`run_fault` again (up to ``attempts``) when the run stopped *before* the
    injection. This VM loses 3–17 % of its CPU to the hypervisor (vmstat's "st") in ~20 ms
    stalls; a stall longer than a silence timeout stops the run safely before the fault is
    reached. The attempts are counted in the result (``attempts``)."""
    for n in range(1, attempts + 1):
        out = run_fault(kind, can_interface, channel)
        out["attempts"] = n
        if out["injected"]:
            return out
    return out


def run_fault(kind: str, can_interface: str = "udp_multicast", channel: str = "") -> dict[str, Any]:
    """Run one insertion with ``kind`` injected; returns the figures (see the module doc)."""
    from hilctl.bus import make_bus
    from hilctl.demodulators import make_demodulator
    from hilctl.fwsim_process import FirmwareSim
    from hilctl.realtime import run_insertion
    from hilctl.simulate import nominal_plan

    cfg = fault_config(kind, can_interface, channel)
    plan = nominal_plan(cfg)
    events: list[tuple[float, str, dict[str, object]]] = []
    keep: dict[str, Any] = {}
    killed_at: list[float] = []
    with FirmwareSim(cfg, "realtime") as sim:
        bus = make_bus(cfg.can)
        demod = make_demodulator(cfg)
        demod.open()

        def poll() -> None:
            loop = keep.get("loop")
            if (
                kind == "sigkill"
                and not killed_at
                and loop is not None
                and loop.depth_mm >= AT_DEPTH_MM
            ):
                killed_at.append(time.monotonic())
                sim.kill()

        result = run_insertion(
            cfg,
            bus,
            demod,
            "rl-apid",
            plan,
            poll=poll,
            keep=keep,
            on_event=lambda name, fields: events.append((time.monotonic(), name, fields)),
            max_seconds=15.0,
        )
        demod.close()
        bus.shutdown()
    fw = sim.report
    loop = keep["loop"]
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
        "drive_enabled_at_end": fw.get("enabled"),
        "true_tip_final_mm": fw.get("tip_mm"),
        "sim_max_tick_late_ms": fw.get("max_tick_late_ms"),
        "tip_estimate_final_mm": float(rec.column("tip_estimate_mm")[-1]) if rec.n else None,
        "result": result,
    }
