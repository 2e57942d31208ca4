"""``hilctl doctor`` against firmware_sim in real time, its own process: every required
check passes beside it with the shipped config/daemon.toml; each thing a first day on the
rig gets wrong (no end effector, another DBC, a latched fault, a demodulator that sends
nothing, a grating out of its band) fails its check in one line, and nothing else."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from hilctl.cli import main
from hilctl.config import HilctlConfig, load_config
from hilctl.devtools import labfaults
from hilctl.devtools.lab import free_tcp_port
from hilctl.experiments.fwsim_process import FirmwareSim
from hilctl.io.bus import make_bus
from hilctl.io.protocol import Codec, HeartbeatState
from hilctl.service.doctor import Check, doctor, passed

pytestmark = pytest.mark.slow  # separate processes, real time
ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "config" / "daemon.toml"


def _cfg(**sections: dict[str, object]) -> HilctlConfig:
    """The shipped config on ports of its own, with ``sections`` merged in."""
    data = load_config(SHIPPED).model_dump()
    data["can"]["udp_port"] = free_tcp_port()
    data["demodulator"]["tcp_port"] = free_tcp_port()
    for name, values in sections.items():
        data[name].update(values)
    return HilctlConfig.model_validate(data)


def _by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.name.split(" (")[0]: c for c in checks}


def _failed(checks: list[Check]) -> set[str]:
    return {c.name.split(" (")[0] for c in checks if c.required and not c.ok}


def test_beside_firmware_sim_with_the_shipped_config_every_required_check_passes(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with FirmwareSim(load_config(SHIPPED), "realtime"):
        rc = main(["doctor", "--config", str(SHIPPED)])
        lines = capsys.readouterr().out.splitlines()
        assert rc == 0, lines
        rc = main(["doctor", "--config", str(SHIPPED), "--json"])
        out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["ok"] is True
    names = [c["name"] for c in out["checks"]]
    for name in ("CAN frames", "end effector heartbeat", "end effector identity",
                 "end effector faults", "FBG gratings", "tip at rest", "disk"):  # fmt: skip
        assert name in names, names
    assert set(out["checks"][0]) >= {"name", "ok", "detail", "fix"}
    calibration = next(c for c in out["checks"] if c["name"] == "FBG calibration")
    assert not calibration["ok"] and not calibration["required"]  # the nominal needle: warned
    assert lines[-1] == "all required checks pass"
    assert any(line.startswith("✓ CAN interface") and "not SocketCAN" in line for line in lines)


def test_without_the_end_effector_the_bus_and_demodulator_checks_fail_in_one_line_each(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    path = tmp_path / "rig.json"
    path.write_text(_cfg().model_dump_json(), encoding="utf-8")
    rc = main(["doctor", "--config", str(path)])
    captured = capsys.readouterr()
    assert rc == 1 and "Traceback" not in captured.err
    failed = [line for line in captured.out.splitlines() if line.startswith("✗")]
    names = {line[2:].split(":")[0].split(" (")[0] for line in failed if "(warning)" not in line}
    assert names == {"CAN frames", "end effector heartbeat", "end effector identity",
                     "end effector faults", "demodulator"}, failed  # fmt: skip
    assert all("→" in line for line in failed), failed  # each says what to do


def test_an_end_effector_built_with_another_dbc_fails_the_identity_check(tmp_path: Path) -> None:
    other = labfaults.other_dbc_revision(tmp_path)
    cfg = _cfg(end_effector={"dbc": str(other)})
    with FirmwareSim(cfg, "realtime"):
        checks = doctor(cfg)
    assert _failed(checks) == {"end effector identity"}, [c.line() for c in checks]
    assert "the end effector speaks" in _by_name(checks)["end effector identity"].detail


def _heartbeats_then_silence(cfg: HilctlConfig, n: int = 5) -> None:
    """A controller that sends a few heartbeats and dies without a last STOPPED one."""
    codec = Codec.load()
    bus = make_bus(cfg.can)
    try:
        for _ in range(n):
            bus.send(codec.encode("HeartbeatHilctl", {"State": int(HeartbeatState.IDLE)}))
            time.sleep(cfg.can.heartbeat_period_ms / 1000.0)
    finally:
        bus.shutdown()


def test_a_latched_fault_is_named_with_its_reset(tmp_path: Path) -> None:
    cfg = _cfg()
    with FirmwareSim(cfg, "realtime"):
        _heartbeats_then_silence(cfg)
        time.sleep(0.6)  # past the end effector's heartbeat timeout (300 ms)
        checks = doctor(cfg)
    assert _failed(checks) == {"end effector faults"}, [c.line() for c in checks]
    faults = _by_name(checks)["end effector faults"]
    assert faults.detail == "HEARTBEAT_LOST latched" and "hilctl fault-reset" in faults.fix


@pytest.fixture
def mute_demodulator() -> Iterator[int]:
    """A TCP server that takes the connection and sends nothing: its port."""
    server = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except TimeoutError:
                continue

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield int(server.getsockname()[1])
    finally:
        stop.set()
        thread.join()
        for c in held:
            c.close()
        server.close()


def test_a_demodulator_that_sends_nothing_is_reachable_but_fails(mute_demodulator: int) -> None:
    cfg = _cfg()
    mute = cfg.model_copy(
        update={"demodulator": cfg.demodulator.model_copy(update={"tcp_port": mute_demodulator})}
    )
    with FirmwareSim(cfg, "realtime"):
        checks = doctor(mute)
    assert _failed(checks) == {"demodulator"}, [c.line() for c in checks]
    assert "no frame in" in _by_name(checks)["demodulator"].detail


def test_a_grating_out_of_its_band_is_named(tmp_path: Path) -> None:
    cfg = _cfg()
    shifted = [list(row) for row in cfg.fbg.center_wavelengths_nm]
    shifted[0][0] -= 3.0  # the config's λ0 3 nm off the needle's: beyond the 2.5 nm band
    doctor_cfg = cfg.model_copy(
        update={"fbg": cfg.fbg.model_copy(update={"center_wavelengths_nm": shifted})}
    )
    with FirmwareSim(cfg, "realtime"):
        checks = doctor(doctor_cfg)
    assert _failed(checks) == {"FBG gratings"}, [c.line() for c in checks]
    assert "fibre 1 grating 1 (λ0 1527.000 nm): no peak" in _by_name(checks)["FBG gratings"].detail


def test_a_grating_whose_lambda0_lies_nearer_a_neighbour_shares_its_peak(tmp_path: Path) -> None:
    cfg = _cfg()
    shifted = [list(row) for row in cfg.fbg.center_wavelengths_nm]
    shifted[1][2] += 3.0  # 1543 nm: 2 nm from the next grating's 1545 nm, in band of it
    doctor_cfg = cfg.model_copy(
        update={"fbg": cfg.fbg.model_copy(update={"center_wavelengths_nm": shifted})}
    )
    with FirmwareSim(cfg, "realtime"):
        checks = doctor(doctor_cfg)
    assert "FBG gratings" in _failed(checks), [c.line() for c in checks]
    assert "fibre 2 gratings 3 and 4: one peak" in _by_name(checks)["FBG gratings"].detail


def test_a_calibration_of_another_needle_fails_and_one_of_this_needle_passes() -> None:
    from hilctl.service.doctor.host import host_checks

    other = _cfg(fbg={"needle_id": "N-7", "calibration_needle_id": "N-3",
                      "calibrated_utc": "2026-01-05T10:00:00+00:00"})  # fmt: skip
    (cal,) = [c for c in host_checks(other) if c.name == "FBG calibration"]
    assert not cal.ok and cal.required and "--needle-id N-7" in cal.fix
    same = _cfg(fbg={"needle_id": "N-7", "calibration_needle_id": "N-7",
                     "calibrated_utc": "2026-01-05T10:00:00+00:00"})  # fmt: skip
    (cal,) = [c for c in host_checks(same) if c.name == "FBG calibration"]
    assert cal.ok and "for needle N-7" in cal.detail
    assert passed([cal])


def test_a_missing_can_interface_is_one_line_with_the_command_to_bring_it_up() -> None:
    from hilctl.service.doctor.bus import interface_checks

    (gone,) = interface_checks("vcan9", 1_000_000)
    assert not gone.ok and gone.required and "vcan9" in gone.detail
    assert gone.fix == "bring it up: ip link set vcan9 up type can bitrate 1000000"
