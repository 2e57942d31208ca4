"""``hilctl bench realtime``: the daemon's real-time loop against its floor on this machine.

One invocation runs three insertions of ``seconds`` each against ``python -m firmware_sim
--clock realtime`` (its own process, a fresh one per run) over udp_multicast on the ff11
group, FBG frames on its Hyperion stream, at 1 kHz: a null controller, hilctl's loop
(:func:`hilctl.control.realtime.run_insertion`, this process), and the null controller again.
The null controller answers each FBG frame with a fixed DriveCommand through the same codec,
bus and demodulator client, drains the bus undecoded, and does nothing else: what any
controller needs here, on this host, in this hour. The host's speed moves from hour to hour,
so hilctl is judged against the null runs around it (spec §8), not against absolute figures.

The latency is spec §7's, stamped in firmware_sim: an FBG frame handed to the stream → the
DriveCommand that answers it (its FrameTick). A frame with no command before the next is a
missed cycle.
"""

from __future__ import annotations

import gc
import os
import random
import resource
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.control.realtime import run_insertion
from hilctl.errors import DeviceLostError
from hilctl.experiments.fwsim_process import FirmwareSim
from hilctl.experiments.simulate import nominal_plan, objects_before_the_run_frozen
from hilctl.io.bus import make_bus
from hilctl.io.demodulators import make_demodulator
from hilctl.io.drive_link import DriveLink
from hilctl.io.protocol import Codec
from hilctl.recording import RecorderProcess, Recording, topics

#: The figures of one run that the JSON reports for hilctl's run and for the null runs.
_FIGURES = ("latency_us_p50", "latency_us_p99", "latency_us_max", "missed_cycles", "frames")


def bench_realtime(
    cfg: HilctlConfig, seconds: float = 60.0, recording: bool = False
) -> dict[str, Any]:
    """Null, hilctl, null: the top level is hilctl's run (spec §7's keys), beside the null
    runs' mean (``null_*``), the difference (``overhead_us_*``) and the longest pause of the
    host that the null runs saw (``host_stall_ms_max``), how much the two null runs differ
    (``null_missed_spread_pct``, ``null_latency_us_max_spread``: the floor's own movement
    within the invocation, beside the criteria's margins), and the bench's own cost: the part
    of the null latency that the commands waited at firmware_sim's end
    (``null_fwsim_answer_wait_us_*``, and its share ``null_fwsim_share_*``). SCHED_FIFO for
    both processes where the config asks for it (``[daemon] realtime_priority``, as the
    daemon) and it is permitted.

    ``recording``: a fourth run, hilctl's recorded to a ``run.mcap`` (:mod:`hilctl.recording`),
    after the third; ``recording_*`` are its figures and their difference from the unrecorded
    run's."""
    prio = cfg.daemon.realtime_priority
    fifo = prio > 0 and _fifo_permitted()
    runs = [
        _run(cfg, seconds, fifo, null=True),
        _run(cfg, seconds, fifo, null=False),
        _run(cfg, seconds, fifo, null=True),
    ]
    out = against_the_floor(runs[1], (runs[0], runs[2]))
    if recording:
        rec = _run(cfg, seconds, fifo, null=False, recording=True)
        runs.append(rec)
        for key in _FIGURES:
            out[f"recording_{key}"] = rec[key]
        for q in ("p50", "p99"):
            out[f"recording_cost_us_{q}"] = rec[f"latency_us_{q}"] - out[f"latency_us_{q}"]
        out["recording_run_state"] = rec["run_state"]
    out["runs"] = runs
    return out


def against_the_floor(
    hilctl: dict[str, Any], nulls: tuple[dict[str, Any], dict[str, Any]]
) -> dict[str, Any]:
    """hilctl's run's figures beside the null runs': their mean (``null_*``), hilctl's
    overhead over it, the host's longest stall, the bench's own cost and how far the floor
    moved between the two null runs."""
    out = dict(hilctl)
    for key in _FIGURES:
        out[f"null_{key}"] = float(np.mean([float(r[key]) for r in nulls]))
    for q in ("p50", "p99"):
        out[f"overhead_us_{q}"] = out[f"latency_us_{q}"] - out[f"null_latency_us_{q}"]
    out["host_stall_ms_max"] = max(float(r["host_stall_ms_max"]) for r in nulls)
    # The bench's own cost: how much of the null latency is firmware_sim's (the commands'
    # wait at its end, the null runs' mean).
    for q in ("p50", "p99"):
        wait = float(np.mean([float(r[f"fwsim_answer_wait_us_{q}"]) for r in nulls]))
        out[f"null_fwsim_answer_wait_us_{q}"] = wait
        out[f"null_fwsim_share_{q}"] = wait / out[f"null_latency_us_{q}"]
    out["missed_over_null_pct"] = (
        100.0 * (out["missed_cycles"] - out["null_missed_cycles"]) / max(out["frames"], 1)
    )
    # How far the floor moves within the invocation: the two null runs' difference, in the
    # units of the criteria (missed cycles as % of the frames; the maximum latency).
    a, b = nulls
    out["null_missed_spread_pct"] = (
        100.0 * abs(a["missed_cycles"] - b["missed_cycles"]) / max(out["null_frames"], 1)
    )
    out["null_latency_us_max_spread"] = abs(float(a["latency_us_max"]) - float(b["latency_us_max"]))
    return out


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def _bench_config(cfg: HilctlConfig, seconds: float) -> HilctlConfig:
    """``cfg`` on a fresh udp_multicast port and loopback Hyperion port, its insertion slowed
    to last ``seconds``."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        tcp_port = int(s.getsockname()[1])
    depth = cfg.insertion.depth_mm
    can_cfg = cfg.can.model_copy(
        update={
            "interface": "udp_multicast",
            "channel": "",
            "udp_port": random.randint(40000, 60000),
        }
    )
    demod = cfg.demodulator.model_copy(
        update={"kind": "hyperion", "host": "127.0.0.1", "tcp_port": tcp_port}
    )
    insertion = cfg.insertion.model_copy(update={"speed_mm_s": depth / seconds})
    return cfg.model_copy(update={"can": can_cfg, "demodulator": demod, "insertion": insertion})


def _run(
    cfg: HilctlConfig, seconds: float, fifo: bool, null: bool, recording: bool = False
) -> dict[str, Any]:

    cfg = _bench_config(cfg, seconds)
    plan = None if null else nominal_plan(cfg)
    with FirmwareSim(cfg, "realtime") as sim:
        prio = os.sched_param(cfg.daemon.realtime_priority or 50)
        if fifo:
            os.sched_setscheduler(sim.pid, os.SCHED_FIFO, prio)
            os.sched_setscheduler(0, os.SCHED_FIFO, prio)
        try:
            bus = make_bus(cfg.can)
            demod = make_demodulator(cfg)
            demod.open()
            gc.collect()
            with objects_before_the_run_frozen():  # both controllers alike
                r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.monotonic()
                if plan is None:
                    result = null_controller(cfg, bus, demod, seconds)
                elif not recording:
                    result = run_insertion(
                        cfg, bus, demod, "rl-apid", plan, max_seconds=seconds + 15
                    ).figures
                else:
                    result = _recorded(cfg, bus, demod, plan, seconds)
                r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.monotonic()
            demod.close()
            bus.shutdown()
        finally:
            if fifo:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    lat = sim.report.get("latency", {})
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    out: dict[str, Any] = {
        "controller": "null" if null else "hilctl, recorded" if recording else "hilctl",
        "sched": "SCHED_FIFO" if fifo else "SCHED_OTHER",
        "seconds": round(t1 - t0, 2),
        "cycles": lat.get("answered", 0),
        "frames": lat.get("frames", 0),
        "missed_cycles": lat.get("missed_cycles", 0),
        "latency_us_p50": lat.get("latency_us_p50"),
        "latency_us_p99": lat.get("latency_us_p99"),
        "latency_us_max": lat.get("latency_us_max"),
        # firmware_sim's own part of the latency: the command's wait at its end
        "fwsim_answer_wait_us_p50": lat.get("answer_wait_us_p50"),
        "fwsim_answer_wait_us_p99": lat.get("answer_wait_us_p99"),
        "daemon_cpu_share": round(cpu / max(t1 - t0, 1e-9), 3),
        "fwsim_tick_late_ms_max": sim.report.get("max_tick_late_ms"),
        "fwsim_watchdog_trips": sim.report.get("watchdog_trips"),
        # At its first trip (None if none): the wall-clock silence of DriveCommands, and
        # firmware_sim's own longest hold-up in it (when it sent no frame to answer).
        "fwsim_watchdog_trip_silence_ms": sim.report.get("watchdog_trip_silence_ms"),
        "fwsim_watchdog_trip_own_stall_ms": sim.report.get("watchdog_trip_own_stall_ms"),
    }
    if null:
        out["host_stall_ms_max"] = result["host_stall_ms_max"]
    else:
        out.update(
            run_state=result["state"],
            stop_reason=result["stop_reason"],
            late_ticks=result["late_ticks"],
            overruns=result["overruns"],
            late_frames=result["late_frames"],
            # the loop's own longest hold-up (a wake-up this late): beside the drive's
            # silence at a COMM_TIMEOUT, whose stall it was
            longest_overrun_ms=result["longest_overrun_ms"],
            longest_overrun_cpu_ms=result["longest_overrun_cpu_ms"],
        )
    return out


def null_controller(cfg: HilctlConfig, bus: Any, demod: Any, seconds: float) -> dict[str, Any]:
    """The floor: a fresh track, the drive enabled and the stage started (as a run does,
    outside the timing), then for ``seconds``
    answer each FBG frame (the newest, if several waited) with DriveCommand setpoint 0
    through the codec, and drain the bus without decoding it, each source read only when
    select() says it is ready (as hilctl's loop); then disable and stop.

    Returns ``host_stall_ms_max``: the longest gap between two FBG frames arriving here,
    beyond one period: a pause of this process, of firmware_sim, or of the host between them.
    """

    codec, link = Codec.load(), DriveLink()
    fds = [f for f in (bus.fileno(), demod.fileno()) if f >= 0]
    period = 1.0 / cfg.drive.tick_hz

    def send(commands: list[tuple[str, dict[str, Any]]]) -> None:
        for name, signals in commands:
            bus.send(codec.encode(name, signals))

    _fresh_track(codec, link, bus, demod, send)
    send(link.start(cfg.insertion.speed_mm_s, cfg.insertion.depth_mm))
    end = time.monotonic() + seconds
    last_frame, gap = None, 0.0
    now = time.monotonic()
    while now < end:
        ready = select.select(fds, [], [], period)[0]
        frames = demod.read_available() if demod.fileno() in ready else []
        now = time.monotonic()
        if frames:
            tick = (frames[-1].timestamp_ns // 1_000_000) & 0xFFFF
            send([link.drive(0.0, tick)])
            if last_frame is not None:
                gap = max(gap, now - last_frame)
            last_frame = now
        if bus.fileno() in ready:
            while bus.recv(0.0) is not None:
                pass
    send(link.stop(0.0))
    return {"host_stall_ms_max": max(0.0, gap - period) * 1e3}


def _fresh_track(codec: Any, link: Any, bus: Any, demod: Any, send: Any) -> None:
    """As :func:`hilctl.control.realtime.run_insertion` before its run: a Reset, then three
    StageStatus at depth 0 (firmware_sim has made its new plant and ticks it)."""

    send(link.reset())
    seen, deadline = 0, time.monotonic() + 5.0
    while seen < 3:
        if time.monotonic() > deadline:
            raise DeviceLostError("firmware_sim did not report a fresh track within 5 s")
        frame = bus.recv(0.01)
        demod.read_available()
        decoded = codec.receive(frame) if frame is not None else None
        if decoded is not None and decoded[0] == "StageStatus" and decoded[1]["DepthMm"] <= 1e-6:
            seen += 1


def _recorded(cfg: HilctlConfig, bus: Any, demod: Any, plan: Any, seconds: float) -> dict[str, Any]:
    """hilctl's run with its recording, as the daemon records it with ``[live]`` on, and a
    viewer on the live view that subscribes to every topic and then never reads."""

    with tempfile.TemporaryDirectory() as tmp:
        process = RecorderProcess({"host": "127.0.0.1", "port": 0, "rate_hz": 50.0})
        viewer = _stalled_viewer(process.live_port)
        try:
            meta = {"bench": "realtime"}
            rec = Recording.start(process, Path(tmp), cfg, plan, meta, lockstep=False)
            result = run_insertion(
                cfg, bus, demod, "rl-apid", plan, max_seconds=seconds + 15, observer=rec
            ).figures
            rec.close()
        finally:
            if viewer is not None:
                viewer.kill()
                viewer.wait()
            process.close()
    return result


#: The stalled viewer, in its own process (a client in this one would share the loop's
#: GIL): it subscribes to every channel, then never reads; its library stops reading the
#: socket once its queue is full, so the server meets a full TCP window.
_VIEWER = """
import asyncio, json, sys, websockets
async def main(port, n_channels):
    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_queue=4)
    ids = set()
    while len(ids) < n_channels:
        msg = json.loads(await ws.recv())
        if msg.get("op") == "advertise":
            ids |= {c["id"] for c in msg["channels"]}
    await ws.send(json.dumps({"op": "subscribe",
                              "subscriptions": [{"id": i, "channelId": i} for i in ids]}))
    print("subscribed", flush=True)
    await asyncio.sleep(3600)
asyncio.run(main(int(sys.argv[1]), int(sys.argv[2])))
"""


def _stalled_viewer(port: int | None) -> Any:
    """The stalled viewer's process, once it has subscribed (None without a live view)."""

    if port is None:
        return None
    proc = subprocess.Popen(
        [sys.executable, "-c", _VIEWER, str(port), str(len(topics.SCHEMAS) + 1)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    proc.stdout.readline()  # "subscribed" (or "" if it failed: the run goes on without it)
    return proc
