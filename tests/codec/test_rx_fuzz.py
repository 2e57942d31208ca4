"""Received frames never raise (issue 12): any payload with a valid CRC and alive counter
that the DBC can carry is either used or counted as a fault, at hilctl (the loop, and the
daemon's idle view) and at firmware_sim alike, enum values this code does not know
included. Tier (b): property-based, over every message each side consumes."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator

import can
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_sim.node import SimNode
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from hilctl.config import HilctlConfig
from hilctl.control.controllers import make_controller
from hilctl.control.loop import ControlLoop
from hilctl.core.frames import WavelengthFrame
from hilctl.experiments.simulate import nominal_plan
from hilctl.io.lockstep_bus import lockstep_pair
from hilctl.io.protocol import DATA_IDS, Codec, profile2_crc
from hilctl.service.end_effector import EndEffectorView

HILCTL_CONSUMES = ("DriveStatus", "StageStatus", "HeartbeatFwsim", "EmergencyStop")
FWSIM_CONSUMES = ("DriveCommand", "StageCommand", "EmergencyStop", "Sync", "HeartbeatHilctl")


def _protected(codec: Codec, name: str, body: bytes) -> can.Message:
    """``body`` (bytes 1..7) with the counter ``codec`` expects next and a valid CRC."""
    data = bytearray(8)
    data[1:] = body
    data[1] = (data[1] & 0xF0) | codec.expected_counter(name)
    data[0] = profile2_crc(data, DATA_IDS[name])
    return can.Message(arbitration_id=codec.message(name).frame_id, data=data, is_extended_id=False)


@pytest.fixture(scope="module")
def loop(short_cfg: HilctlConfig) -> Iterator[ControlLoop]:
    """One configured, active loop for every example (configure warms numba: ~1 s)."""
    bus, other = lockstep_pair()
    loop = ControlLoop(
        short_cfg, bus, make_controller(short_cfg, "rl-apid"), nominal_plan(short_cfg)
    )
    loop.configure()
    loop.activate()
    yield loop
    bus.shutdown()
    other.shutdown()


def _counted(codec: Codec) -> tuple[int, int]:
    return codec.counters.good, codec.counters.rejected()


# A DriveStatus with State 7 (the DBC's 4-bit field allows 0-15; the code knows 0-3) raised
# ValueError in the loop before the DBC got value tables.
@example(name="DriveStatus", body=bytes([0x70, 0, 0, 0, 0, 0, 0]))
@example(name="StageStatus", body=bytes([0xF0, 0, 0, 0, 0, 0, 0]))
@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(HILCTL_CONSUMES), body=st.binary(min_size=7, max_size=7))
def test_hilctl_uses_or_counts_every_valid_crc_frame(
    loop: ControlLoop, name: str, body: bytes
) -> None:
    frame = _protected(loop.codec, name, body)
    before = _counted(loop.codec)
    loop.handle_frame(frame)
    after = _counted(loop.codec)
    assert after != before  # used (good) or counted (rejected)
    assert not any(f.startswith("internal error") for f in loop.faults), loop.faults
    # The daemon's idle view of the end effector takes the same decoded frames.
    view, codec = EndEffectorView(), Codec.load()
    decoded = codec.receive(_protected(codec, name, body))
    if decoded is not None:
        view.update(*decoded, 0.0)
        view.as_dict(0.0)
        view.latched()


@pytest.fixture(scope="module")
def node(short_cfg: HilctlConfig) -> Iterator[SimNode]:
    ctl_bus, sim_bus = lockstep_pair()
    frames: deque[WavelengthFrame] = deque()
    plant = EndEffectorPlant(plant_params(short_cfg), short_cfg.fbg.layout(), seed=1)
    node = SimNode(sim_bus, plant, frames.append, lockstep=True)
    yield node
    node.close()
    ctl_bus.shutdown()


@example(name="HeartbeatHilctl", body=bytes([0xF0, 0, 0, 0, 0, 0, 0]))
@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(FWSIM_CONSUMES), body=st.binary(min_size=7, max_size=7))
def test_firmware_sim_uses_or_counts_every_valid_crc_frame(
    node: SimNode, name: str, body: bytes
) -> None:
    frame = _protected(node.codec, name, body)
    before = _counted(node.codec)
    node._handle(frame)  # raises, and fails the test, if a value is not handled
    assert _counted(node.codec) != before
