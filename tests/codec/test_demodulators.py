"""Tier (c): the demodulator adapters against the simulator's emulators, over a real pty
(serial) and a real loopback TCP socket (hyperion), including the device vanishing."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.demodulator import EmulatorParams, FbgEmulator, HyperionServer, PtySerialServer
from hilctl.cli import main
from hilctl.config import HilctlConfig
from hilctl.core.frames import WavelengthFrame, encode_serial
from hilctl.errors import DeviceLostError, LinkTimeoutError
from hilctl.io.demodulators import (
    HyperionDemodulator,
    ReplayDemodulator,
    SerialDemodulator,
    make_demodulator,
)

CFG = HilctlConfig()
LAYOUT = CFG.fbg.layout()


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not leaked:
            return
        time.sleep(0.05)
    pytest.fail(f"test leaked threads: {leaked}")


def _source(params: EmulatorParams | None = None, seed: int = 0):  # type: ignore[no-untyped-def]
    emu = FbgEmulator(LAYOUT, params or EmulatorParams(noise_pm=1.0, drift_k=0.0), seed)
    t0 = time.monotonic()
    kx = np.linspace(1e-4, 6e-4, 6)

    def source() -> list[WavelengthFrame]:
        return emu.frames(time.monotonic() - t0, kx, np.zeros(6))

    return emu, source


def test_serial_over_pty_reads_frames_and_counts_corruption() -> None:
    emu, source = _source(EmulatorParams(noise_pm=1.0, drift_k=0.0, corrupt_rate=0.2), seed=3)
    server = PtySerialServer(source, rate_hz=500.0, encode=emu.encode).start()
    demod = SerialDemodulator(server.port_name, 921_600, timeout_s=0.5)
    try:
        demod.open()
        frames = [demod.read_frame() for _ in range(100)]
    finally:
        demod.close()
        server.close()
    assert all(f.wavelengths_nm.shape == (3, 6) for f in frames)
    seqs = [f.sequence for f in frames]
    assert seqs == sorted(seqs)
    assert demod.counters.bad_crc + demod.counters.bad_length > 5  # ~20 % were corrupted
    assert np.abs(frames[-1].wavelengths_nm - LAYOUT.center_wavelengths_nm).max() < 1.0


def test_serial_device_vanishing_mid_stream_is_a_typed_error_not_a_hang() -> None:
    _, source = _source()
    server = PtySerialServer(source, rate_hz=500.0).start()
    demod = SerialDemodulator(server.port_name, 921_600, timeout_s=0.5)
    demod.open()
    try:
        demod.read_frame()
        server.close()
        t0 = time.monotonic()
        with pytest.raises((DeviceLostError, LinkTimeoutError)):
            for _ in range(10_000):  # drain what was buffered, then it must fail
                demod.read_frame()
        assert time.monotonic() - t0 < 2.0
    finally:
        demod.close()
        demod.close()  # idempotent


def test_serial_silence_is_a_timeout_within_the_configured_time() -> None:
    server = PtySerialServer(lambda: [], rate_hz=100.0)  # never started: says nothing
    demod = SerialDemodulator(server.port_name, 921_600, timeout_s=0.1)
    demod.open()
    try:
        t0 = time.monotonic()
        with pytest.raises(LinkTimeoutError, match="no frame within 100 ms"):
            demod.read_frame()
        assert 0.09 < time.monotonic() - t0 < 0.5
    finally:
        demod.close()
        server.close()


def test_serial_cannot_open_missing_port() -> None:
    with pytest.raises(DeviceLostError, match="cannot open /dev/nonexistent-tty"):
        SerialDemodulator("/dev/nonexistent-tty", 921_600, 0.1).open()


def test_hyperion_over_loopback_tcp_and_vanishing() -> None:
    _, source = _source()
    server = HyperionServer(source, rate_hz=500.0).start()
    demod = HyperionDemodulator(
        "127.0.0.1", server.port, 4, LAYOUT.center_wavelengths_nm, 2.5, timeout_s=1.0
    )
    try:
        demod.open()
        frames = [demod.read_frame() for _ in range(50)]
        assert all(np.all(np.isfinite(f.wavelengths_nm)) for f in frames)
        assert demod.counters.frames >= 50
        server.close()
        with pytest.raises((DeviceLostError, LinkTimeoutError)):
            for _ in range(10_000):
                demod.read_frame()
    finally:
        demod.close()
        server.close()


def test_hyperion_refused_connection() -> None:
    server = HyperionServer(lambda: [], rate_hz=10.0)
    port = server.port
    server.close()
    with pytest.raises(DeviceLostError, match="cannot connect"):
        HyperionDemodulator("127.0.0.1", port, 4, LAYOUT.center_wavelengths_nm, 2.5, 0.2).open()


def test_replay_at_fixed_rate_and_end_of_recording(tmp_path: Path) -> None:
    path = tmp_path / "rec.bin"
    path.write_bytes(
        b"".join(
            encode_serial(WavelengthFrame(i, i * 10_000_000, LAYOUT.center_wavelengths_nm))
            for i in range(20)
        )
    )
    demod = ReplayDemodulator(path, rate_hz=200.0, timeout_s=0.5)
    demod.open()
    t0 = time.monotonic()
    seqs = [demod.read_frame().sequence for _ in range(20)]
    assert seqs == list(range(20))
    assert time.monotonic() - t0 == pytest.approx(19 / 200.0, abs=0.05)
    with pytest.raises(DeviceLostError, match="end of recording"):
        demod.read_frame()


def test_replay_read_available_returns_what_is_due_and_never_waits(tmp_path: Path) -> None:
    path = tmp_path / "rec.bin"
    path.write_bytes(
        b"".join(
            encode_serial(WavelengthFrame(i, i * 10_000_000, LAYOUT.center_wavelengths_nm))
            for i in range(5)
        )
    )
    demod = ReplayDemodulator(path, rate_hz=100.0, timeout_s=0.5)
    demod.open()
    assert [f.sequence for f in demod.read_available()] == [0]  # only the first is due
    assert demod.read_available() == []  # the next is 10 ms away: nothing, at once
    time.sleep(0.05)
    assert [f.sequence for f in demod.read_available()] == [1, 2, 3, 4]
    with pytest.raises(DeviceLostError, match="end of recording"):
        demod.read_available()


def test_registry_builds_each_kind() -> None:
    for kind, cls in (
        ("serial", SerialDemodulator),
        ("hyperion", HyperionDemodulator),
        ("replay", ReplayDemodulator),
    ):
        cfg = HilctlConfig.model_validate({"demodulator": {"kind": kind, "replay_path": "x"}})
        assert isinstance(make_demodulator(cfg), cls)


def test_fbg_record_cli_from_a_pty_then_decode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, source = _source()
    server = PtySerialServer(source, rate_hz=500.0).start()
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(
        f'[demodulator]\nkind = "serial"\nport = "{server.port_name}"\n', encoding="utf-8"
    )
    out = tmp_path / "rec.bin"
    try:
        assert (
            main(
                ["fbg", "record", str(out), "--config", str(cfg_path), "--seconds", "0.3", "--json"]
            )
            == 0
        )
    finally:
        server.close()
    rec = json.loads(capsys.readouterr().out)
    assert rec["frames"] > 50 and rec["device_lost"] == ""
    assert (
        main(["fbg", "decode", str(out), "--config", str(cfg_path), "--depth-mm", "40", "--json"])
        == 0
    )
    dec = json.loads(capsys.readouterr().out)
    assert dec["frames"] == rec["frames"] and dec["bad_frames"] == 0


def test_emulator_drops_late_and_drift() -> None:
    emu = FbgEmulator(
        LAYOUT,
        EmulatorParams(
            noise_pm=0.0, drift_k=15.0, drift_duration_s=60.0, drop_rate=0.1, late_rate=0.1
        ),
        seed=1,
    )
    got = []
    for k in range(2000):
        got += emu.frames(k * 0.001, np.zeros(6), np.zeros(6))
    seqs = [f.sequence for f in got]
    assert 1500 < len(got) < 1900  # ~10 % dropped; late ones still arrive
    assert seqs != sorted(seqs)  # late frames come out of order
    assert emu.temperature_k(30.0) == pytest.approx(7.5)
    shift = got[-1].wavelengths_nm - LAYOUT.center_wavelengths_nm
    assert shift.mean() * 1e3 == pytest.approx(10.0 * emu.temperature_k(2.0), rel=0.05)
