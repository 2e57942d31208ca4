"""CAN protocol, the firmware_sim node and the control loop's supervisor (tier c)."""

from __future__ import annotations

import json
import math
from collections import deque
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.config import sim_config
from firmware_sim.node import SimNode
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from hilctl.cli import main
from hilctl.config import HilctlConfig, load_config
from hilctl.control.controllers import make_controller
from hilctl.control.loop import ControlLoop, LoopState
from hilctl.core.frames import WavelengthFrame
from hilctl.experiments.simulate import nominal_plan, run_lockstep, simulate, with_overrides
from hilctl.io.lockstep_bus import lockstep_pair
from hilctl.io.protocol import DATA_IDS, Codec, DriveFault, profile2_crc

NOMINAL = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "nominal.toml"
CFG = load_config(NOMINAL)
SHORT = with_overrides(
    CFG,
    insertion={"depth_mm": 12.0},
    seeds={"depths_mm": [6.0, 12.0]},
    plan={"force_stop_depth_mm": 10.0},
)
PLAN = nominal_plan(SHORT)

SAMPLES = {
    "EmergencyStop": {"Source": 2, "Reason": 4},
    "Sync": {"Tick": 123456},
    "DriveCommand": {"Enable": 1, "SetpointMm": -1.23456},
    "DriveStatus": {"State": 1, "Faults": 5, "ForceN": -3.456, "PositionMm": 2.5},
    "StageCommand": {"Enable": 1, "Reset": 0, "SpeedMmS": 5.0, "TargetDepthMm": 80.0},
    "StageStatus": {"State": 1, "DepthMm": 42.12345, "SpeedMmS": 5.0},
    "HeartbeatHilctl": {"State": 1},
    "HeartbeatFwsim": {"State": 2},
    "EndEffectorIdentity": {
        "Reason": 1,
        "ProtocolVersion": 3,
        "DbcCrc32": 0xDEADBEEF,
        "BootId": 200,
    },
    "IdentityRequest": {},
}


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), data_id=st.integers(0, 255))
def test_fast_crc_equals_cantools_profile2(payload: bytes, data_id: int) -> None:
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


@pytest.mark.parametrize("kind", ["lockstep", "virtual"])
def test_every_dbc_frame_round_trips(kind: str) -> None:
    if kind == "lockstep":
        a, b = lockstep_pair()
    else:
        a = can.Bus(interface="virtual", channel="rt-test", receive_own_messages=False)
        b = can.Bus(interface="virtual", channel="rt-test", receive_own_messages=False)
    tx, rx = Codec.load(), Codec.load()
    try:
        assert set(SAMPLES) == {m.name for m in tx.db.messages}
        for name, signals in SAMPLES.items():
            for _ in range(3):  # counters advance
                a.send(tx.encode(name, signals))
                got = rx.receive(b.recv(1.0))
                assert got is not None and got[0] == name
                for key, value in signals.items():
                    assert got[1][key] == pytest.approx(value, abs=1e-5)
        assert rx.counters.good == 3 * len(SAMPLES) and rx.counters.rejected() == 0
    finally:
        a.shutdown()
        b.shutdown()


def test_bad_frames_are_rejected_and_counted_by_kind() -> None:
    tx = Codec.load()
    faults: list[str] = []
    rx = Codec.load(on_fault=lambda kind, text: faults.append(kind))
    good = tx.encode("DriveStatus", SAMPLES["DriveStatus"])
    assert rx.receive(good) is not None
    corrupt = can.Message(
        arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 1]) + bytes(good.data[1:])
    )
    short = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:5]))
    unknown = can.Message(arbitration_id=0x5AA, data=bytes(8))
    assert rx.receive(corrupt) is None
    assert rx.receive(short) is None
    assert rx.receive(unknown) is None
    assert rx.receive(good) is None  # the same counter again: repeated
    for _ in range(5):  # counters 1..5 advance inside tx; jump by 5 is stale
        nxt = tx.encode("DriveStatus", SAMPLES["DriveStatus"])
    assert rx.receive(nxt) is None
    c = rx.counters
    assert (c.bad_crc, c.short, c.unknown_id, c.repeated, c.stale) == (1, 1, 1, 1, 1)
    assert faults == ["bad_crc"]  # one report for the whole burst
    assert rx.receive(tx.encode("DriveStatus", SAMPLES["DriveStatus"])) is not None
    assert rx.receive(corrupt) is None and faults == ["bad_crc", "bad_crc"]


def test_out_of_range_value_is_rejected() -> None:
    tx, rx = Codec.load(), Codec.load()
    msg = tx.encode("StageStatus", SAMPLES["StageStatus"])
    data = bytearray(msg.data)
    data[2:5] = (0xFFFFFF).to_bytes(3, "little")  # 167.77 mm > the DBC's 160
    data[0] = profile2_crc(data, DATA_IDS["StageStatus"])
    assert rx.receive(can.Message(arbitration_id=msg.arbitration_id, data=data)) is None
    assert rx.counters.out_of_range == 1
    with pytest.raises(cantools.database.EncodeError):
        tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": 99.0})


def test_strict_encode_checks_signals_and_ranges_as_cantools_does() -> None:
    tx = Codec.load()
    for bad in (
        {"Enable": 1},  # a signal missing
        {"Enable": 1, "SetpointMm": 0.0, "Extra": 1},  # one too many
        {"Enable": 1, "SetpointMm": math.nan},
        {"Enable": 1, "SetpointMm": -80.5},  # the DBC's range is ±80 mm
    ):
        with pytest.raises(cantools.database.EncodeError):
            tx.encode("DriveCommand", bad)
    # At the range's edge, within cantools' own tolerance of 1e-6 of a scale step: accepted.
    assert tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": 80.0}) is not None
    # Non-strict (firmware_sim's statuses): clipped to the DBC's range, then encoded.
    lax, rx = Codec.load(strict=False), Codec.load()
    status = dict(SAMPLES["DriveStatus"], ForceN=99.0)
    decoded = rx.receive(lax.encode("DriveStatus", status))
    assert decoded is not None and decoded[1]["ForceN"] == pytest.approx(32.0, abs=2e-3)


def _node() -> tuple[SimNode, can.BusABC, Codec, deque[WavelengthFrame]]:
    ctl_bus, sim_bus = lockstep_pair()
    frames: deque[WavelengthFrame] = deque()
    plant = EndEffectorPlant(plant_params(CFG), CFG.fbg.layout(), seed=1)
    return SimNode(sim_bus, plant, frames.append, watchdog_ms=20.0), ctl_bus, Codec.load(), frames


def test_drive_watchdog_ramps_to_zero_and_reports() -> None:
    node, bus, codec, _ = _node()
    bus.send(codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": 1.0}))
    for tick in range(200):
        if tick < 100:
            bus.send(codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": 1.0}))
        bus.send(codec.encode("Sync", {"Tick": tick}))
        node.poll()
    assert node.stats.watchdog_trips == 1
    assert node.faults & DriveFault.COMM_TIMEOUT
    assert node.plant.drive_setpoint_mm == 0.0
    zero_tick = node.stats.first_zero_after_fault_tick
    assert zero_tick is not None and 100 + 20 < zero_tick <= 100 + 21 + 1.0 / 0.02 + 1
    statuses = []
    while (frame := bus.recv(0.0)) is not None:
        statuses.append(codec.receive(frame))
    drive = [s[1] for s in statuses if s and s[0] == "DriveStatus"]
    assert drive[-1]["Faults"] & int(DriveFault.COMM_TIMEOUT) and drive[-1]["State"] == 2
    node.close()
    bus.shutdown()


def _run(cfg: HilctlConfig, *, ticks: int = 3000, inject=None):  # type: ignore[no-untyped-def]
    """A lockstep run of the real loop and node; ``inject(tick, node, frames)`` may misbehave."""
    ctl_bus, sim_bus = lockstep_pair()
    frames: deque[WavelengthFrame] = deque()
    plant = EndEffectorPlant(plant_params(cfg), cfg.fbg.layout(), seed=0)
    node = SimNode(
        sim_bus, plant, frames.append, watchdog_ms=sim_config(cfg).end_effector.watchdog_ms
    )
    sent: list[tuple[str, dict[str, float]]] = []
    loop = ControlLoop(cfg, ctl_bus, make_controller(cfg, "pid"), PLAN, truth=plant.true_tip_mm)
    encode = loop.codec.encode

    def spy(name: str, signals: dict[str, float]) -> can.Message:
        sent.append((name, signals))
        return encode(name, signals)

    loop.codec.encode = spy  # type: ignore[method-assign]
    loop.configure()
    loop.activate()
    for tick in range(ticks):
        ctl_bus.send(encode("Sync", {"Tick": tick}))
        if inject is not None:
            inject(tick, node, frames)
        node.poll()
        loop.on_bus()
        loop.on_tick()
        while frames:
            loop.on_fbg(frames.popleft())
        if loop.state is not LoopState.ACTIVE:
            break
    for _ in range(100):  # let the node see the stop and ramp down
        ctl_bus.send(encode("Sync", {"Tick": 0}))
        node.poll()
        frames.clear()
    node.close()
    ctl_bus.shutdown()
    return loop, node, sent


def _assert_safe_stop(loop: ControlLoop, node: SimNode, sent, reason: str) -> None:  # type: ignore[no-untyped-def]
    assert loop.state is LoopState.SAFE_STOP
    assert reason in loop.stop_reason, loop.stop_reason
    names = [n for n, _ in sent]
    last_cmd = [s for n, s in sent if n == "DriveCommand"][-1]
    assert last_cmd["Enable"] == 0 and last_cmd["SetpointMm"] == 0.0
    assert "EmergencyStop" in names
    assert node.plant.drive_setpoint_mm == 0.0 and not node.enabled


def _drop_statuses(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node._send = lambda name, signals: None  # type: ignore[method-assign]


def _silence_fbg(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node.fbg_sink = lambda frame: None


def _nan_frame(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node.plant.fbg.params = node.plant.fbg.params.__class__(nan_rate=1.0)


def _out_of_band(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node.plant.fbg.params = node.plant.fbg.params.__class__(axial_strain=0.01)


def _error_frame(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node.bus.send(can.Message(arbitration_id=0x100, is_error_frame=True, data=bytes(8)))


def _estop_from_sim(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node.bus.send(node.codec.encode("EmergencyStop", {"Source": 2, "Reason": 1}))


def _drive_fault(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node._fault(DriveFault.TRAVEL_LIMIT)


def _over_force(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
    if tick == 500:
        node.plant.drive.p = node.plant.drive.p.__class__(load_cell_offset_n=9.0)


@pytest.mark.parametrize(
    ("inject", "reason"),
    [
        (_drop_statuses, "no drive status for 20 ms"),
        (_silence_fbg, "no FBG frame for 10 cycles"),
        (_nan_frame, "non-finite wavelength"),
        (_out_of_band, "wavelength out of band"),
        (_error_frame, "bus error frame"),
        (_estop_from_sim, "emergency stop from the end effector"),
        (_drive_fault, "drive fault"),
        (_over_force, "measured force"),
    ],
)
def test_supervisor_stops_safely_and_records_why(inject, reason) -> None:  # type: ignore[no-untyped-def]
    loop, node, sent = _run(SHORT, inject=inject)
    _assert_safe_stop(loop, node, sent, reason)
    assert loop.recorder.n > 400  # what was recorded up to the stop is kept


def test_depth_limit_stops() -> None:
    cfg = with_overrides(SHORT, loop={"depth_margin_mm": 0.0})

    def overshoot(tick: int, node: SimNode, frames) -> None:  # type: ignore[no-untyped-def]
        if tick == 200:
            node.plant.depth_mm = 13.5

    loop, node, sent = _run(cfg, inject=overshoot)
    _assert_safe_stop(loop, node, sent, "depth")


def test_a_bus_that_fails_every_send_stops_the_loop_once() -> None:
    """The bus going away mid-run (vcan0 down, bus-off): the first failed send stops the loop;
    the stop's own sends fail too and are recorded, without stopping again (this recursed
    until the vcan lane found it)."""
    from hilctl.control.controllers import make_controller
    from hilctl.control.loop import ControlLoop, LoopState
    from hilctl.experiments.simulate import nominal_plan

    ctl, other = lockstep_pair()
    loop = ControlLoop(SHORT, ctl, make_controller(SHORT, "pid"), nominal_plan(SHORT))
    loop.configure()
    loop.activate()
    other.shutdown()  # every send on ctl now raises CanOperationError
    try:
        loop._send("DriveCommand", {"Enable": 1, "SetpointMm": 0.0})
        assert loop.state == LoopState.SAFE_STOP
        assert loop.stop_reason.startswith("bus error on send")
        assert loop.faults == [loop.stop_reason]  # the stop's failed sends: the same fault
    finally:
        ctl.shutdown()


def test_short_insertion_completes_and_is_reproducible() -> None:
    a = simulate(SHORT, "rl-apid", seed=3, plan=PLAN)
    b = simulate(SHORT, "rl-apid", seed=3, plan=PLAN)
    assert a["state"] == "done" and a["faults"] == []
    assert a["cycles"] == 2400 and len(a["seed_errors_mm"]) == 2
    for key in (
        "tip_deflection_final_mm",
        "tip_estimate_rms_error_mm",
        "seed_errors_mm",
        "command_total_variation",
    ):
        assert a[key] == b[key]  # bit for bit
    assert a["tip_estimate_rms_error_mm"] < 0.1
    ref = run_lockstep(SHORT, "rl-apid", 3, PLAN).loop.recorder.column("force_reference_n")
    assert a["force_reference_tv_n"] == pytest.approx(float(np.sum(np.abs(np.diff(ref)))))
    assert a["force_reference_tv_n"] > 0
    c = simulate(SHORT, "rl-apid", seed=4, plan=PLAN)
    assert c["tip_deflection_final_mm"] != a["tip_deflection_final_mm"]


def test_simulate_cli_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "short.toml"
    text = "[insertion]\ndepth_mm = 10.0\n[seeds]\ndepths_mm = [5.0, 10.0]\n"
    text += "[plan]\nforce_stop_depth_mm = 8.0\n"
    path.write_text(text, encoding="utf-8")
    assert main(["simulate", str(path), "--controller", "pid", "--seed", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "controller",
        "tip_deflection_final_mm",
        "tip_estimate_rms_error_mm",
        "tip_tracking_rms_mm",
        "force_overshoot_pct",
        "force_tracking_rms_n",
        "command_total_variation",
        "force_reference_tv_n",
        "seed_errors_mm",
        "cycles",
        "faults",
        "tip_path_rms_mm",
        "tip_estimate_path_rms_mm",
    ):
        assert key in out
    assert out["controller"] == "pid" and out["cycles"] == 2000
    assert math.isfinite(out["tip_deflection_final_mm"]) and len(out["seed_errors_mm"]) == 2
    assert np.isfinite(out["force_tracking_rms_n"])


def test_a_lockstep_run_keeps_the_objects_before_it_out_of_the_collector_and_gives_them_back(
    short_cfg: HilctlConfig,
) -> None:
    import gc

    during: list[int] = []
    poll = lambda: during.append(gc.get_freeze_count())  # noqa: E731
    out = run_lockstep(short_cfg, "pid", seed=1, poll=poll).figures
    assert out["state"] == "done" and during and min(during) > 0  # frozen while it ran
    assert gc.get_freeze_count() == 0  # and given back
    gc.freeze()  # frozen already (as the daemon's are): left so
    try:
        simulate(short_cfg, "pid", seed=1)
        assert gc.get_freeze_count() > 0  # not given back (the run's own may have gone)
    finally:
        gc.unfreeze()
