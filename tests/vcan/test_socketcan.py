"""The socketcan bus path end to end on vcan0 (issue 7): frames through cantools, error
frames, the bus going away (what bus-off looks like to a vcan user), and a short lockstep
insertion with firmware_sim as a separate process on vcan0."""

from __future__ import annotations

import subprocess
import time

import can
import pytest

from hilctl.config import CanConfig, HilctlConfig
from hilctl.control.controllers import make_controller
from hilctl.control.loop import ControlLoop, LoopState
from hilctl.experiments.simulate import nominal_plan, simulate
from hilctl.io.bus import make_bus
from hilctl.io.protocol import Codec

VCAN = CanConfig(interface="socketcan", channel="vcan0")


def _recv(bus: can.BusABC, codec: Codec, name: str, timeout_s: float = 5.0) -> dict:  # type: ignore[type-arg]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = bus.recv(0.2)
        if msg is None:
            continue
        got = codec.receive(msg)
        if got is not None and got[0] == name:
            return got[1]
    raise AssertionError(f"no {name} within {timeout_s} s")


def test_drive_command_and_status_round_trip_on_vcan0() -> None:
    a, b = make_bus(VCAN), make_bus(VCAN)
    try:
        tx, rx = Codec.load(), Codec.load(strict=False)
        a.send(tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": -1.23456, "FrameTick": 7}))
        got = _recv(b, rx, "DriveCommand")
        assert got["Enable"] == 1 and abs(got["SetpointMm"] + 1.23456) < 1e-5
        assert got["FrameTick"] == 7
        status = {"State": 1, "Faults": 0, "ForceN": -3.456, "PositionMm": 2.5}
        b.send(rx.encode("DriveStatus", status))
        back = _recv(a, tx, "DriveStatus")
        assert abs(back["ForceN"] + 3.456) < 1e-3 and back["State"] == 1
        # A corrupt frame on the real bus: counted, not used.
        bad = tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.0})
        data = bytearray(bad.data)
        data[3] ^= 0xFF
        a.send(can.Message(arbitration_id=bad.arbitration_id, data=data, is_extended_id=False))
        deadline = time.monotonic() + 5
        while rx.counters.bad_crc == 0 and time.monotonic() < deadline:
            msg = b.recv(0.2)
            if msg is not None:
                rx.receive(msg)
        assert rx.counters.bad_crc == 1
    finally:
        a.shutdown()
        b.shutdown()


def _active_loop(bus: can.BusABC) -> ControlLoop:
    cfg = HilctlConfig()
    loop = ControlLoop(cfg, bus, make_controller(cfg, "pid"), nominal_plan(cfg))
    loop.configure()
    loop.activate()
    return loop


@pytest.mark.parametrize(
    ("error", "reason"),
    [
        (can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)), "bus-off"),
        (
            can.Message(
                arbitration_id=0x04, is_error_frame=True, data=bytes([0, 0x30, 0, 0, 0, 0, 0, 0])
            ),
            "error passive",
        ),
    ],
    ids=["bus-off", "error-passive"],
)
def test_error_frame_on_vcan0_stops_the_loop_safely(error: can.Message, reason: str) -> None:
    """An error frame as SocketCAN delivers it (python-can's socketcan bus asks for every
    error class): bus-off, or the controller gone error passive, names itself in the stop."""
    ctl, other = make_bus(VCAN), make_bus(VCAN)
    try:
        loop = _active_loop(ctl)
        other.send(error)
        deadline = time.monotonic() + 5
        while loop.state == LoopState.ACTIVE and time.monotonic() < deadline:
            msg = ctl.recv(0.2)
            if msg is not None:
                loop.handle_frame(msg)
        assert loop.state == LoopState.SAFE_STOP
        assert loop.stop_reason == f"bus error frame ({reason})"
        assert loop.codec.counters.error_frames == 1
    finally:
        ctl.shutdown()
        other.shutdown()


def test_bus_going_down_mid_run_stops_the_loop_safely() -> None:
    """vcan has no bus-off of its own; the interface going down is the same to a sender
    (ENETDOWN on every write, as a controller in bus-off gives)."""
    ctl = make_bus(VCAN)
    try:
        loop = _active_loop(ctl)
        subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
        loop._send("DriveCommand", {"Enable": 1, "SetpointMm": 0.0})
        assert loop.state == LoopState.SAFE_STOP
        assert loop.stop_reason.startswith("bus error on send")
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
        ctl.shutdown()


def test_short_lockstep_insertion_with_firmware_sim_on_vcan0() -> None:
    cfg = HilctlConfig.model_validate(
        {
            "insertion": {"depth_mm": 2.0},
            "seeds": {"depths_mm": [1.0, 2.0]},
            "plan": {"force_stop_depth_mm": 1.5},
            "can": {"interface": "socketcan", "channel": "vcan0"},
            "demodulator": {"kind": "hyperion", "tcp_port": 52972},
        }
    )
    out = simulate(cfg, "pid", seed=3)
    assert out["state"] == "done", out
    assert out["faults"] == [] and out["can_rejected_frames"] == 0
    assert out["cycles"] == 400 and abs(out["depth_final_mm"] - 2.0) < 1e-6
    assert out["firmware_sim"]["rx"]["bad_crc"] == 0
    assert len(out["seed_errors_mm"]) == 2


def test_doctor_on_vcan0_sees_the_interface_and_an_end_effector_on_it() -> None:
    """``hilctl doctor``'s bus checks on real SocketCAN: vcan0 up (the OS gives vcan no
    bitrate), and an end effector's heartbeat, identity and status heard on it (a thread
    here speaks for it: firmware_sim's 1 kHz ticks do not keep time in this guest)."""
    import threading

    from hilctl.dbc import shipped_identity
    from hilctl.io.protocol import IdentityReason
    from hilctl.service.doctor.bus import bus_checks

    stop = threading.Event()

    def end_effector() -> None:
        bus, codec = make_bus(VCAN), Codec.load(strict=False)
        ours = shipped_identity()
        try:
            while not stop.wait(0.1):
                bus.send(codec.encode("HeartbeatFwsim", {"State": 0}))
                bus.send(codec.encode("DriveStatus", {"State": 0, "Faults": 0, "ForceN": 0.0,
                                                      "PositionMm": 0.0}))  # fmt: skip
                while (msg := bus.recv(0.0)) is not None:
                    if codec.name_of(msg.arbitration_id) == "IdentityRequest":
                        bus.send(codec.encode("EndEffectorIdentity", {
                            "Reason": int(IdentityReason.REQUEST), "ProtocolVersion":
                            ours.version, "DbcCrc32": ours.crc32, "BootId": 5}))  # fmt: skip
        finally:
            bus.shutdown()

    thread = threading.Thread(target=end_effector, daemon=True)
    thread.start()
    try:
        cfg = HilctlConfig().model_copy(update={"can": VCAN})
        checks = {c.name: c for c in bus_checks(cfg).checks}
    finally:
        stop.set()
        thread.join()
    assert checks["CAN interface"].ok and "vcan0 is up" in checks["CAN interface"].detail
    assert checks["CAN bitrate"].ok and not checks["CAN bitrate"].required
    for name in ("CAN frames", "end effector heartbeat", "end effector identity",
                 "end effector faults"):  # fmt: skip
        assert checks[name].ok, checks[name].line()
