"""``python -m firmware_sim --config C``: the end effector as its own process.

CAN on the configured bus (``udp_multicast`` on one machine, ``socketcan`` with vcan or a
real interface), FBG frames as a Hyperion peak stream on 127.0.0.1:``[demodulator]
tcp_port``. Clock: ``--clock lockstep`` (one tick per Sync) or ``realtime`` (1 kHz).
SIGTERM or SIGINT: a clean exit that prints one JSON line of counters on stdout.
"""

from __future__ import annotations

import argparse
import gc
import json
import secrets
import signal
import sys
from dataclasses import asdict
from pathlib import Path

from firmware_sim.config import load_scenario
from firmware_sim.demodulator import HyperionServer
from firmware_sim.faults import FaultInjector
from firmware_sim.node import SimNode
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from hilctl.config import read_text
from hilctl.dbc import ProtocolIdentity
from hilctl.errors import HilctlError
from hilctl.io.bus import make_bus
from hilctl.io.protocol import Codec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="firmware_sim", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    args = ap.parse_args(argv)
    try:
        cfg, sim = load_scenario(args.config)
        # The DBC this end effector was built with (``[end_effector] dbc``): its codec and
        # the identity it gives.
        dbc = read_text(Path(sim.end_effector.dbc)) if sim.end_effector.dbc else None
        codec = Codec.load(sim.end_effector.dbc or None, strict=False)
        server = HyperionServer(
            lambda: [],
            port=cfg.demodulator.tcp_port,
            channels=cfg.demodulator.hyperion_channels,
            blocking=args.clock == "lockstep",
        )
        bus = make_bus(cfg.can)
    except (HilctlError, OSError) as err:
        print(f"firmware_sim: error: {err}", file=sys.stderr)
        return 2
    stop = {"now": False}

    def on_signal(signum: int, frame: object) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    injector = FaultInjector(sim.faults, seed=args.seed) if sim.faults.kind != "none" else None
    if injector is not None:
        injector.on_vanish = server.close  # the interrogator is unplugged
    params, layout = plant_params(cfg, sim), cfg.fbg.layout()
    plant = EndEffectorPlant(params, layout, seed=args.seed)

    def fresh_plant(n: int) -> EndEffectorPlant:  # StageCommand Reset: the n-th new track
        return EndEffectorPlant(params, layout, seed=args.seed + 1000 * n, needle_seed=args.seed)

    node = SimNode(
        bus,
        plant,
        server.push,
        watchdog_ms=sim.end_effector.watchdog_ms,
        heartbeat_timeout_ms=sim.end_effector.heartbeat_timeout_ms,
        lockstep=args.clock == "lockstep",
        seed_depths_mm=tuple(cfg.seeds.depths_mm),
        plant_factory=fresh_plant,
        injector=injector,
        codec=codec,
        identity=ProtocolIdentity.of(dbc) if dbc is not None else None,
        boot_id=secrets.randbits(8),
    )
    gc.collect()
    gc.freeze()  # start-up objects out of the collector's way: no long pauses at 1 kHz
    print(
        f"firmware_sim ready: {cfg.can.interface} {cfg.can.channel or '(default)'}, "
        f"hyperion 127.0.0.1:{server.port}, {args.clock}",
        file=sys.stderr,
        flush=True,
    )
    try:
        if args.clock == "lockstep":
            while not stop["now"]:
                node.poll(0.05)
        else:
            node.run_realtime(lambda: stop["now"], cfg.drive.tick_hz)
    finally:
        node.close()
        server.close()
        report = {
            "ticks": node.stats.ticks,
            "commands": node.stats.commands,
            "watchdog_trips": node.stats.watchdog_trips,
            "heartbeat_trips": node.stats.heartbeat_trips,
            "heartbeats": node.stats.heartbeats,
            "fault_resets": node.stats.fault_resets,
            "estops": node.stats.estops,
            "resets": node.stats.resets,
            "max_tick_late_ms": node.stats.max_tick_late_s * 1e3,
            "ticks_late_5": node.stats.ticks_late_5,
            "watchdog_trip_silence_ms": node.stats.trip_silence_ms,
            "watchdog_trip_own_stall_ms": node.stats.trip_own_stall_ms,
            "enabled": node.enabled,
            "disabled_at_monotonic": node.stats.disabled_at_monotonic,
            "disables_at_monotonic": list(node.stats.disables_at_monotonic),
            "faults": int(node.faults),
            "rx": asdict(node.codec.counters),
            "depth_mm": node.plant.depth_mm,
            "tip_mm": node.plant.true_tip_mm(),
            "seed_tips_mm": node.seed_tips_mm,
            "latency": node.latency.summary(),
            "latency_by_track": node.latency.by_track(),
            "fbg_frames_dropped": server.dropped,
            "faults_injected": injector.report() if injector is not None else None,
        }
        print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
