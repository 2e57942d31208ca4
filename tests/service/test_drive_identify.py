"""``hilctl drive identify`` through the daemon against firmware_sim in real time, each its
own process (the lab, hilctl/devtools/lab.py): the drive off the config is identified within
the goal, the JSON keys the contract names are there and the override is written; a drive
that does not answer is one line, exit 1, and no file; no daemon is one line too."""

from __future__ import annotations

import json
import socketserver
import threading
from pathlib import Path

import pytest

from hilctl.cli import main
from hilctl.devtools.lab import Lab, lab_config

pytestmark = pytest.mark.slow  # separate processes, real time

KEYS = ("time_constant_ms", "dead_time_ms", "contact_stiffness_n_per_mm", "load_cell_offset_n")


def _lab(tmp_path: Path, plant: dict[str, float]) -> Lab:
    cfg = lab_config(tmp_path)
    return Lab(tmp_path, cfg, sim_cfg=cfg.model_copy(update={"plant": plant}))


def test_the_drive_off_the_config_is_identified_through_the_daemon(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plant = {"drive_time_constant_factor": 1.3, "drive_dead_time_factor": 1.5,
             "contact_stiffness_factor": 0.7}  # fmt: skip
    out = tmp_path / "drive.toml"
    with _lab(tmp_path, plant) as lab:
        args = ["drive", "identify", "--config", str(lab.cfg_path), "--out", str(out), "--json"]
        assert main(args) == 0
        last = lab.status()["last_session"]
    got = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert isinstance(got[key], float) and got[f"{key}_sd"] > 0, key
    assert got["time_constant_ms"] == pytest.approx(26.0, rel=0.05)
    assert got["dead_time_ms"] == pytest.approx(3.0, abs=0.5)
    assert got["contact_stiffness_n_per_mm"] == pytest.approx(3.5, rel=0.05)
    assert 0.5 < got["force_n_max"] <= lab.cfg.drive_identification.force_window_n
    assert last["result"] == "complete"  # supervised and recorded like every session
    assert "[drive]" in out.read_text(encoding="utf-8")
    run = Path(got["dir"]) / "drive-identify"
    assert (run / "run.mcap").stat().st_size > 0 and not (run / "INCOMPLETE").exists()


def test_a_drive_that_does_not_answer_is_one_line_and_no_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "drive.toml"
    with _lab(tmp_path, {"contact_stiffness_factor": 0.001}) as lab:
        assert main(["drive", "identify", "--config", str(lab.cfg_path), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("hilctl: error: drive identify: not identified: the drive did not")
    assert "no config written" in err[-1] and "Traceback" not in "\n".join(err)
    assert not out.exists()


def test_no_daemon_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = lab_config(tmp_path)
    path = tmp_path / "daemon.json"
    path.write_text(cfg.model_dump_json(), encoding="utf-8")
    assert main(["drive", "identify", "--config", str(path)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hilctl: error:"), err


def test_a_refused_submit_is_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A daemon that refuses (busy here; not ready, a latched fault alike): it was asked,
    and it said no."""
    cfg = lab_config(tmp_path)
    sock_path = Path(cfg.daemon.socket_path)
    sock_path.parent.mkdir(parents=True)
    path = tmp_path / "daemon.json"
    path.write_text(cfg.model_dump_json(), encoding="utf-8")
    asked: list[dict[str, object]] = []

    class Refusing(socketserver.StreamRequestHandler):
        def handle(self) -> None:
            asked.append(json.loads(self.rfile.readline()))
            self.wfile.write(b'{"ok": false, "error": "busy: a session is running"}\n')

    with socketserver.UnixStreamServer(str(sock_path), Refusing) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            assert main(["drive", "identify", "--config", str(path)]) == 1
        finally:
            server.shutdown()
            thread.join()
    assert asked and asked[0]["cmd"] == "submit"
    assert 'kind = "drive-identify"' in asked[0]["session"]["text"]  # type: ignore[index]
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "hilctl: error: drive identify: refused: busy: a session is running"


def test_a_session_that_never_ends_is_one_line_and_no_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The daemon takes the session and never says it ended (a stuck rig): the wait ends
    with one line, exit 1, and nothing written."""
    from hilctl.cli import drive
    from hilctl.control.controllers import excitation

    cfg = lab_config(tmp_path)
    sock_path = Path(cfg.daemon.socket_path)
    sock_path.parent.mkdir(parents=True)
    path, out = tmp_path / "daemon.json", tmp_path / "drive.toml"
    path.write_text(cfg.model_dump_json(), encoding="utf-8")
    monkeypatch.setattr(drive, "WAIT_MARGIN_S", 0.3 - excitation(cfg).planned_s)

    class Busy(socketserver.StreamRequestHandler):
        def handle(self) -> None:
            cmd = json.loads(self.rfile.readline())["cmd"]
            reply = {"ok": True, "dir": str(tmp_path / "s"), "number": 1}
            if cmd == "status":
                reply = {"ok": True, "last_session": None}
            self.wfile.write(json.dumps(reply).encode() + b"\n")

    with socketserver.UnixStreamServer(str(sock_path), Busy) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            assert main(["drive", "identify", "--config", str(path), "--out", str(out)]) == 1
        finally:
            server.shutdown()
            thread.join()
    err = capsys.readouterr().err.strip().splitlines()
    assert "did not end within" in err[-1] and "no config written" in err[-1]
    assert not out.exists()
