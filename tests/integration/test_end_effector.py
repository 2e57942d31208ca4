"""The end effector protects itself (issue 12), as a real device does: the command timeout
(CiA 402 abort connection) stops the stage as well as the drive, hilctl's heartbeat is
consumed (CiA 301), and every fault latches until the operator's FaultReset: neither a
Disable nor a track Reset clears one. firmware_sim's node in lockstep (tier c)."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_sim.node import SimNode
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from hilctl.config import load_config
from hilctl.core.frames import WavelengthFrame
from hilctl.io.lockstep_bus import lockstep_pair
from hilctl.io.protocol import Codec, DriveFault, HeartbeatState

CFG = load_config(Path(__file__).resolve().parents[2] / "config" / "scenarios" / "nominal.toml")
WATCHDOG_MS = 20.0
HEARTBEAT_TIMEOUT_MS = 300.0


class _Rig:
    """A node on a lockstep bus, and hilctl's end of it."""

    def __init__(self) -> None:
        self.bus, sim_bus = lockstep_pair()
        self.codec = Codec.load()
        self.frames: deque[WavelengthFrame] = deque()
        params, layout = plant_params(CFG), CFG.fbg.layout()
        self.node = SimNode(
            sim_bus,
            EndEffectorPlant(params, layout, seed=1),
            self.frames.append,
            watchdog_ms=WATCHDOG_MS,
            heartbeat_timeout_ms=HEARTBEAT_TIMEOUT_MS,
            plant_factory=lambda n: EndEffectorPlant(params, layout, seed=1 + n),
        )
        self.tick_no = 0

    def send(self, name: str, **signals: float) -> None:
        self.bus.send(self.codec.encode(name, signals))
        self.node.poll()

    def ticks(self, n: int, command: bool = False, setpoint_mm: float = 0.5) -> None:
        """``n`` ticks; a DriveCommand before each if ``command``."""
        for _ in range(n):
            if command:
                self.bus.send(
                    self.codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": setpoint_mm})
                )
            self.bus.send(self.codec.encode("Sync", {"Tick": self.tick_no}))
            self.tick_no += 1
            self.node.poll()
        while self.bus.recv(0.0) is not None:
            pass

    def start_insertion(self) -> None:
        self.send("StageCommand", Enable=1, Reset=0, SpeedMmS=5.0, TargetDepthMm=80.0)


@pytest.fixture
def rig() -> Iterator[_Rig]:
    r = _Rig()
    yield r
    r.node.close()
    r.bus.shutdown()


def test_an_estop_latches_through_disable_and_track_reset_until_fault_reset(rig: _Rig) -> None:
    rig.start_insertion()
    rig.ticks(100, command=True)
    assert rig.node.enabled and rig.node.plant.depth_mm > 0.4
    rig.send("EmergencyStop", Source=1, Reason=2)
    assert rig.node.faults & DriveFault.ESTOP and not rig.node.enabled
    assert not rig.node.plant.stage_enabled  # the stage stopped
    rig.send("DriveCommand", Enable=0, SetpointMm=0.0)  # a Disable: still latched
    assert rig.node.faults & DriveFault.ESTOP
    rig.send("StageCommand", Enable=0, Reset=1, SpeedMmS=0.0, TargetDepthMm=0.0)
    assert rig.node.stats.resets == 1 and rig.node.plant.depth_mm == 0.0  # a fresh track...
    assert rig.node.faults & DriveFault.ESTOP  # ...but the fault stays
    rig.ticks(5, command=True)  # an Enable is refused while latched
    rig.start_insertion()
    rig.ticks(50)
    assert not rig.node.enabled and rig.node.plant.depth_mm == 0.0
    rig.send("DriveCommand", Enable=0, FaultReset=1, SetpointMm=0.0)
    assert rig.node.faults == DriveFault(0) and rig.node.stats.fault_resets == 1
    rig.start_insertion()
    rig.ticks(10, command=True)
    assert rig.node.enabled and rig.node.plant.depth_mm > 0.0


def test_the_command_timeout_stops_the_stage_and_the_drive(rig: _Rig) -> None:
    rig.start_insertion()
    rig.ticks(200, command=True)
    assert rig.node.plant.drive_setpoint_mm == 0.5
    depth = rig.node.plant.depth_mm
    rig.ticks(500)  # hilctl has gone silent
    assert rig.node.stats.watchdog_trips == 1 and rig.node.faults & DriveFault.COMM_TIMEOUT
    held = rig.node.plant.depth_mm
    # The stage ran on for the command timeout and no longer: 5 mm/s × 20 ms, ± a tick.
    assert held - depth == pytest.approx(5.0 * WATCHDOG_MS / 1000.0, abs=0.0075)
    assert rig.node.plant.drive_setpoint_mm == 0.0  # ramped to zero (20 mm/s: 25 ms)
    rig.ticks(100)
    assert rig.node.plant.depth_mm == held  # and holds


def test_a_moving_stage_alone_is_watched_too(rig: _Rig) -> None:
    """The drive never enabled, the stage moving: silence still stops it."""
    rig.start_insertion()
    rig.ticks(100)
    assert rig.node.faults & DriveFault.COMM_TIMEOUT
    assert rig.node.plant.depth_mm < 5.0 * 0.022 + 1e-9


def test_the_heartbeat_is_consumed_from_the_first_one_heard(rig: _Rig) -> None:
    rig.ticks(1000)  # nothing heard yet, nothing moving: no monitoring, no fault
    assert rig.node.faults == DriveFault(0)
    rig.send("HeartbeatHilctl", State=int(HeartbeatState.IDLE))
    for _ in range(5):  # a heartbeat every 100 ms keeps it quiet
        rig.ticks(100)
        rig.send("HeartbeatHilctl", State=int(HeartbeatState.IDLE))
    assert rig.node.faults == DriveFault(0) and rig.node.stats.heartbeats == 6
    rig.ticks(int(HEARTBEAT_TIMEOUT_MS) + 5)  # hilctl died while idle
    assert rig.node.faults & DriveFault.HEARTBEAT_LOST and rig.node.stats.heartbeat_trips == 1
    rig.send("DriveCommand", Enable=0, FaultReset=1, SetpointMm=0.0)
    assert rig.node.faults == DriveFault(0)


def test_a_stopped_heartbeat_ends_the_monitoring(rig: _Rig) -> None:
    rig.send("HeartbeatHilctl", State=int(HeartbeatState.IDLE))
    rig.ticks(50)
    rig.send("HeartbeatHilctl", State=int(HeartbeatState.STOPPED))  # a clean exit
    rig.ticks(2000)
    assert rig.node.faults == DriveFault(0) and rig.node.stats.heartbeat_trips == 0


def test_a_latched_end_effector_reports_it(rig: _Rig) -> None:
    rig.send("EmergencyStop", Source=1, Reason=2)
    rig.bus.send(rig.codec.encode("Sync", {"Tick": 0}))
    rig.node.poll()
    got = {}
    while (frame := rig.bus.recv(0.0)) is not None:
        decoded = rig.codec.receive(frame)
        if decoded is not None:
            got[decoded[0]] = decoded[1]
    assert got["DriveStatus"]["State"] == 2 and got["DriveStatus"]["Faults"] & DriveFault.ESTOP
    assert got["StageStatus"]["State"] == 3


class _HeldUpClock:
    """The node's clock in real time (run_realtime), under the test's hand: a wait on the
    bus takes its timeout, a tick 50 µs, and ``stall_s`` holds the node up once."""

    def __init__(self) -> None:
        self.now = 100.0
        self.stall_s = 0.0

    def monotonic(self) -> float:
        return self.now


def _real_time_run(
    monkeypatch: pytest.MonkeyPatch, answered_ticks: int, stall_ms: float, answer_after: bool
) -> SimNode:
    """A real-time node that hilctl answers at every tick up to ``answered_ticks``; then the
    node is held up for ``stall_ms`` (as a host's stall holds firmware_sim, which sends no
    frame meanwhile), and hilctl answers on (``answer_after``) only from 5 ticks after the
    hold-up's catch-up, or never."""
    import firmware_sim.node as node_module

    clock = _HeldUpClock()
    monkeypatch.setattr(node_module, "time", clock)
    hilctl_bus, sim_bus = lockstep_pair()
    codec = Codec.load()
    params, layout = plant_params(CFG), CFG.fbg.layout()
    node = SimNode(
        sim_bus, EndEffectorPlant(params, layout, seed=1), lambda frame: None,
        watchdog_ms=WATCHDOG_MS, lockstep=False,
    )  # fmt: skip
    recv = sim_bus.recv

    def waited_recv(timeout: float | None = None) -> object:
        clock.now += timeout or 0.0
        return recv(0.0)

    sim_bus.recv = waited_recv  # type: ignore[method-assign]
    hilctl_bus.send(codec.encode("StageCommand", {"Enable": 1, "Reset": 0, "SpeedMmS": 5.0,
                                                  "TargetDepthMm": 80.0}))  # fmt: skip
    stalled_at: list[int] = []

    def stop() -> bool:
        ticks = node.stats.ticks
        if ticks == answered_ticks and not stalled_at:
            clock.now += stall_ms / 1000.0
            stalled_at.append(ticks)
        caught_up = stalled_at and ticks >= answered_ticks + stall_ms + 5
        if ticks < answered_ticks or (answer_after and caught_up):
            hilctl_bus.send(codec.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.5}))
        clock.now += 50e-6
        return ticks > answered_ticks + 200 or bool(node.faults)

    try:
        node.run_realtime(stop, tick_hz=1000.0)
    finally:
        node.close()
        hilctl_bus.shutdown()
    return node


def test_a_watchdog_trip_says_how_long_the_node_itself_was_held_up(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Issue 15: a stopped run's evidence. A hold-up of the node longer than its watchdog
    trips it though hilctl would have answered the first frame after it: the trip says
    the silence was nearly all the node's own."""
    node = _real_time_run(monkeypatch, answered_ticks=100, stall_ms=25.0, answer_after=True)
    assert node.faults & DriveFault.COMM_TIMEOUT and node.stats.watchdog_trips == 1
    # (a tick's lateness: the hold-up less the wait it began in, under a period)
    assert node.stats.trip_own_stall_ms == pytest.approx(25.0, abs=1.0)
    assert node.stats.trip_silence_ms == pytest.approx(25.0, abs=1.5)


def test_a_watchdog_trip_by_a_silent_controller_shows_no_stall_of_the_node(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    node = _real_time_run(monkeypatch, answered_ticks=100, stall_ms=0.0, answer_after=False)
    assert node.faults & DriveFault.COMM_TIMEOUT and node.stats.watchdog_trips == 1
    assert node.stats.trip_own_stall_ms == pytest.approx(0.0, abs=0.2)
    # the 20 ms watchdog, within a tick, all of it the controller's silence
    assert node.stats.trip_silence_ms == pytest.approx(WATCHDOG_MS, abs=1.5)


def test_a_hold_up_shorter_than_the_watchdog_with_an_answer_after_it_does_not_trip(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    node = _real_time_run(monkeypatch, answered_ticks=100, stall_ms=10.0, answer_after=True)
    assert not node.faults and node.stats.trip_silence_ms is None
    assert node.stats.max_tick_late_s == pytest.approx(0.010, abs=1e-3)
