"""Back-to-back over udp_multicast with firmware_sim as a separate process (spec §5)."""

from __future__ import annotations

import json
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hilctl.config import CanConfig, load_config
from hilctl.errors import ConfigError
from hilctl.experiments.fwsim_process import wait_ready
from hilctl.experiments.simulate import simulate, with_overrides
from hilctl.io.bus import LOCAL_GROUP, make_bus
from hilctl.io.protocol import Codec, DriveFault

pytestmark = pytest.mark.slow  # separate processes, real time: not the inner loop


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def udp_config(tmp_path: Path) -> Path:
    udp_port = random.randint(40000, 60000)
    path = tmp_path / "udp.toml"
    path.write_text(
        "[insertion]\ndepth_mm = 3.0\n[seeds]\ndepths_mm = [1.5, 3.0]\n"
        "[plan]\nforce_stop_depth_mm = 2.5\n"
        f'[can]\ninterface = "udp_multicast"\nudp_port = {udp_port}\n'
        f'[demodulator]\nkind = "hyperion"\ntcp_port = {_free_tcp_port()}\n',
        encoding="utf-8",
    )
    return path


@pytest.fixture
def sim_process(udp_config: Path) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "--config", str(udp_config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_ready(proc, 60.0)
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=20)


def _report(proc: subprocess.Popen[str]) -> dict:  # type: ignore[type-arg]
    proc.terminate()
    out, _ = proc.communicate(timeout=20)
    return json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])


def _drain(bus: can.BusABC, codec: Codec, out: list) -> None:  # type: ignore[type-arg]
    """Read what is waiting (a UDP socket left unread while hundreds of datagrams arrive
    overflows its buffer and drops frames)."""
    while (msg := bus.recv(0.0)) is not None:
        got = codec.receive(msg)
        if got is not None:
            out.append(got)


def _statuses(
    bus: can.BusABC, codec: Codec, seconds: float, out: list | None = None
) -> list[tuple[str, dict]]:  # type: ignore[type-arg]
    out = [] if out is None else out
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = bus.recv(0.05)
        if msg is None:
            continue
        got = codec.receive(msg)
        if got is not None:
            out.append(got)
    return out


@pytest.fixture
def link(udp_config: Path) -> Iterator[tuple[can.BusABC, Codec, Codec]]:
    """The test's end of the bus, a sending and a receiving codec."""
    bus = make_bus(load_config(udp_config).can)
    try:
        yield bus, Codec.load(), Codec.load()
    finally:
        bus.shutdown()


def test_frames_cross_processes_and_bad_ones_are_counted(
    link: tuple[can.BusABC, Codec, Codec], sim_process: subprocess.Popen[str]
) -> None:
    bus, tx, rx = link
    bus.send(
        tx.encode("StageCommand", {"Enable": 1, "Reset": 0, "SpeedMmS": 5.0, "TargetDepthMm": 3.0})
    )
    bus.send(tx.encode("HeartbeatHilctl", {"State": 1}))
    got: list = []  # type: ignore[type-arg]
    for tick in range(150):
        bus.send(tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.2}))
        bus.send(tx.encode("Sync", {"Tick": tick}))
        time.sleep(0.001)
        _drain(bus, rx, got)
    good = tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.2})
    bus.send(
        can.Message(
            arbitration_id=good.arbitration_id,
            is_extended_id=False,
            data=bytes([good.data[0] ^ 0xFF]) + bytes(good.data[1:]),
        )
    )
    bus.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=bytes(8)))
    bus.send(good)
    bus.send(good)  # the same counter twice: repeated
    _statuses(bus, rx, 1.0, got)
    names = {n for n, _ in got}
    assert {"DriveStatus", "StageStatus", "HeartbeatFwsim"} <= names
    report = _report(sim_process)
    assert report["ticks"] == 150 and report["commands"] >= 150
    assert report["rx"]["bad_crc"] == 1 and report["rx"]["repeated"] == 1
    assert report["rx"]["unknown_id"] == 1
    assert report["depth_mm"] == pytest.approx(150 * 0.005, abs=1e-6)


def test_drive_watchdog_fires_across_processes(
    link: tuple[can.BusABC, Codec, Codec], sim_process: subprocess.Popen[str]
) -> None:
    bus, tx, rx = link
    got: list = []  # type: ignore[type-arg]
    for tick in range(200):
        if tick < 50:  # then the commands stop, the Syncs go on
            bus.send(tx.encode("DriveCommand", {"Enable": 1, "SetpointMm": 0.5}))
        bus.send(tx.encode("Sync", {"Tick": tick}))
        time.sleep(0.001)
        _drain(bus, rx, got)
    _statuses(bus, rx, 1.0, got)
    drive = [s for n, s in got if n == "DriveStatus"]
    assert drive and drive[-1]["Faults"] & int(DriveFault.COMM_TIMEOUT)
    assert _report(sim_process)["watchdog_trips"] == 1


def test_lockstep_insertion_over_udp_multicast(udp_config: Path) -> None:
    cfg = load_config(udp_config)
    out = simulate(cfg, "rl-apid", seed=2)
    assert out["state"] == "done" and out["faults"] == []
    assert out["cycles"] == 600 and len(out["seed_errors_mm"]) == 2
    assert out["firmware_sim"]["rx"]["bad_crc"] == 0
    # firmware_sim in its own process, over the bus and its Hyperion stream, gives what the
    # same plant gives in this process: bit for bit, the lockstep contract.
    alone = simulate(with_overrides(cfg, can={"interface": "virtual"}), "rl-apid", seed=2)
    for key in ("tip_deflection_final_mm", "seed_errors_mm", "tip_estimate_final_mm",
                "force_overshoot_pct", "command_total_variation", "cycles"):  # fmt: skip
        assert out[key] == alone[key], key
    assert out["tip_deflection_final_mm"] != 0.0


def test_udp_multicast_refuses_groups_that_leave_the_host() -> None:
    for group in ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", "239.74.163.2", "ff02::1"):
        with pytest.raises(ConfigError, match="would leave this host"):
            make_bus(CanConfig(interface="udp_multicast", channel=group))
    assert LOCAL_GROUP.startswith("ff11:")


def test_firmware_sim_bad_config_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[can]\ninterface = "carrier-pigeon"\n', encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "firmware_sim", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("firmware_sim: error: ") and "can.interface" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_firmware_sim_that_cannot_start_is_one_line_for_simulate(
    udp_config: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hilctl.cli import main

    cfg = load_config(udp_config)
    with socket.socket() as taken:  # firmware_sim's Hyperion port is already in use
        taken.bind(("127.0.0.1", cfg.demodulator.tcp_port))
        taken.listen()
        assert main(["simulate", str(udp_config), "--controller", "pid"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hilctl: error: firmware_sim exited") and err.count("\n") == 1


@pytest.mark.parametrize(
    ("kind", "order_faults"),
    [("fbg_sequence_wrap", 0), ("fbg_clock_back", 1)],
)
def test_the_demodulator_s_sequence_wrap_is_no_fault_its_clock_going_back_is_one(
    udp_config: Path, kind: str, order_faults: int
) -> None:
    """The serial frame's u32 sequence wraps in 50 days of 1 kHz frames: a run across it goes
    on with nothing counted. A timestamp that goes back (the demodulator's clock set back)
    is one counted fault, said once, and the run goes on with the frames."""
    cfg = with_overrides(load_config(udp_config), faults={"kind": kind, "at_depth_mm": 1.0})
    out = simulate(cfg, "pid", seed=2)
    assert out["state"] == "done", out
    assert out["fbg_order_faults"] == order_faults
    assert out["fbg_frames_lost"] == 0
    assert out["firmware_sim"]["faults_injected"]["injected_at_monotonic"] is not None
