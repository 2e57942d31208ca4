"""The daemon's live view (a Foxglove WebSocket server, [live]) read by a real WebSocket
client, the loopback-only rule, the shipped layout, and ``session status --follow`` in a pty."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import pty
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets
from mcap.reader import make_reader

from hilctl.config import load_config
from hilctl.errors import ConfigError
from hilctl.recording import topics
from hilctl.service.control_socket import request, submit

ROOT = Path(__file__).resolve().parents[2]
RATE_HZ = 20.0


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "example.org", "::"])
def test_the_live_view_binds_loopback_only(tmp_path: Path, host: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(f'[live]\nenabled = true\nhost = "{host}"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"live.host.*not a loopback address"):
        load_config(path)
    path.write_text('[live]\nenabled = true\nhost = "::1"\n', encoding="utf-8")
    assert load_config(path).live.host == "::1"


def test_the_shipped_layout_is_the_tools_output() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "foxglove_layout.py"), "--check"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    layout = json.loads((ROOT / "config" / "foxglove" / "hilctl-layout.json").read_text())
    values = json.dumps(layout["configById"])
    for topic in (topics.CYCLE, topics.SHAPE, topics.PATH, topics.EVENTS):
        assert topic in values
    # Lichtblick draws a series or a custom x axis only if it says "enabled" (else an
    # empty plot), and a synced plot takes the time range of the others.
    plots = {k: v for k, v in layout["configById"].items() if k.startswith("Plot!")}
    series = [p for v in plots.values() for p in v["paths"]]
    assert series and all(p["enabled"] and p["timestampMethod"] for p in series)
    tip = plots["Plot!tip"]
    assert tip["xAxisPath"]["enabled"] and not tip["isSynced"]
    # From one /needle/path message's arrays (Lichtblick 1.28 draws a custom x axis from a
    # series of messages on the live view only, never from a file)
    assert tip["xAxisVal"] == "currentCustom"
    assert tip["xAxisPath"]["value"] == f"{topics.PATH}.depth_mm[:]"
    assert {p["value"] for p in tip["paths"]} == {
        f"{topics.PATH}.{k}[:]" for k in ("tip_estimate_mm", "tip_true_mm", "tip_planned_mm")
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _daemon_config(tmp: Path) -> Path:
    path = tmp / "daemon.toml"
    path.write_text(
        "[insertion]\ndepth_mm = 60.0\nspeed_mm_s = 1.0\n"  # 60 000 cycles: ~8 s of lockstep
        "[seeds]\ndepths_mm = [30.0, 60.0]\n[plan]\nforce_stop_depth_mm = 50.0\n"
        f"[live]\nenabled = true\nport = 0\nrate_hz = {RATE_HZ}\n"
        f'[can]\ninterface = "udp_multicast"\nudp_port = {random.randint(40000, 60000)}\n'
        f'[demodulator]\nkind = "hyperion"\ntcp_port = {_free_port()}\n'
        f'[daemon]\nsocket_path = "{tmp / "d.sock"}"\nout_dir = "{tmp / "runs"}"\n'
        "realtime_priority = 0\nlock_memory = false\n",
        encoding="utf-8",
    )
    return path


def _wait(sock: str, pred: Any, timeout_s: float) -> dict[str, Any]:
    end, last = time.monotonic() + timeout_s, {}
    while time.monotonic() < end:
        try:
            last = request(sock, {"cmd": "status"})
            if pred(last):
                return last
        except Exception:
            pass
        time.sleep(0.05)
    raise AssertionError(f"not reached; last status {last}")


async def _subscribe(url: str) -> tuple[Any, dict[int, str]]:
    ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
    channels: dict[int, str] = {}
    while set(channels.values()) != set(topics.SCHEMAS) | {topics.SHAPE}:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
        if msg["op"] == "advertise":
            channels.update({c["id"]: c["topic"] for c in msg["channels"]})
    subs = [{"id": cid, "channelId": cid} for cid in channels]
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    return ws, channels


#: What a client may try to send a Foxglove server: publish on a channel of its own, set a
#: parameter, call a service, fetch an asset, and what is no message at all.
MEDDLING: list[str | bytes] = [
    json.dumps(
        {
            "op": "advertise",
            "channels": [
                {"id": 1, "topic": "/hilctl/command", "encoding": "json", "schemaName": "x"}
            ],
        }
    ),
    bytes([1]) + struct.pack("<I", 1) + b'{"Enable": 1, "SetpointMm": 5.0}',
    json.dumps({"op": "setParameters", "parameters": [{"name": "force_limit", "value": 99}]}),
    json.dumps({"op": "subscribeParameterUpdates", "parameterNames": ["force_limit"]}),
    bytes([2]) + struct.pack("<II", 1, 7) + b"abort",  # a service call request
    json.dumps({"op": "fetchAsset", "uri": "file:///etc/shadow", "requestId": 1}),
    json.dumps({"op": "subscribeConnectionGraph"}),
    json.dumps({"op": "no such op"}),
    "not json at all",
    bytes(range(256)) * 64,
]


async def _meddle(url: str) -> tuple[list[str], list[str]]:
    """Send every message of :data:`MEDDLING`; the server's capabilities, and what it
    answered in words (status messages), as a meddler would see them."""
    ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
    info = json.loads(await asyncio.wait_for(ws.recv(), 20))
    assert info["op"] == "serverInfo", info
    for message in MEDDLING:
        await ws.send(message)
    said: list[str] = []
    with contextlib.suppress(asyncio.TimeoutError, websockets.ConnectionClosed):
        while True:
            data = await asyncio.wait_for(ws.recv(), 1.0)
            if isinstance(data, str):
                said.append(json.loads(data)["op"])
    await ws.close()
    return list(info.get("capabilities", [])), said


async def _watch(url: str, seconds: float) -> tuple[dict[str, list[float]], list[str]]:
    """What a reading client receives: arrival times per topic, over ``seconds`` from the
    first /hilctl/cycle message. Meanwhile a second client subscribes and never reads, a
    third subscribes and vanishes, and a fourth sends what a client may try to change
    something with (:data:`MEDDLING`): the server's capabilities are returned."""
    ws, channels = await _subscribe(url)
    stalled, _ = await _subscribe(url)  # never read again
    gone, _ = await _subscribe(url)
    gone.transport.abort()  # type: ignore[attr-defined]
    meddler = asyncio.create_task(_meddle(url))
    seen: dict[str, list[float]] = {}
    start = None
    while start is None or time.monotonic() - start < seconds:
        data = await asyncio.wait_for(ws.recv(), 20)
        if isinstance(data, bytes) and data[0] == 1:
            (sub,) = struct.unpack_from("<I", data, 1)
            topic = channels[sub]
            if topic == topics.CYCLE and start is None:
                start = time.monotonic()
            if start is not None:
                seen.setdefault(topic, []).append(time.monotonic())
                if topic == topics.CYCLE:
                    json.loads(data[13:])  # a whole cycle message
    await ws.close()
    stalled.transport.abort()  # type: ignore[attr-defined]
    capabilities, _ = await meddler
    return seen, capabilities


@pytest.mark.slow
def test_the_live_view_serves_a_run_at_its_rate_and_no_viewer_changes_anything(
    tmp_path: Path,
) -> None:
    """One viewer reads at the view's rate; one stalls, one vanishes, one tries every way a
    Foxglove client has to change something: the run, its file and the daemon go on."""
    cfg = _daemon_config(tmp_path)
    sock = str(tmp_path / "d.sock")
    daemon = subprocess.Popen(
        [sys.executable, "-m", "hilctl", "daemon", "--config", str(cfg)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        status = _wait(sock, lambda s: s.get("state") == "waiting", 60.0)
        url = status["live"]["url"]
        assert url.startswith("ws://127.0.0.1:") and status["live"]["rate_hz"] == RATE_HZ
        session = tmp_path / "s.toml"
        session.write_text(
            f'[session]\nname = "live"\nconfig = "{cfg}"\nrepetitions = 1\nclock = "lockstep"\n'
            '[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
            encoding="utf-8",
        )
        reply = submit(sock, session)
        assert reply["ok"], reply
        seen, capabilities = asyncio.run(_watch(url, 3.0))
        # Read-only: the server offers a client nothing to publish, set, call or fetch with.
        assert capabilities == [], capabilities
        rate = len(seen[topics.CYCLE]) / 3.0
        assert 0.5 * RATE_HZ <= rate <= 1.2 * RATE_HZ, rate
        assert topics.SHAPE in seen and topics.CAN_FRAMES in seen and topics.FBG_FRAMES in seen
        status = _wait(
            sock, lambda s: (s.get("last_session") or {}).get("dir") == reply["dir"], 120.0
        )
        assert status["last_session"]["result"] == "complete", status
        # The run and its file are whole, whatever the viewers did.
        run = Path(reply["dir"]) / "rl-apid-01"
        rows = np.genfromtxt(run / "cycles.csv", delimiter=",", names=True).size
        end = time.monotonic() + 30
        while time.monotonic() < end and not _finished(run / "run.mcap"):
            time.sleep(0.2)
        with (run / "run.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        counts = {
            summary.channels[i].topic: n
            for i, n in summary.statistics.channel_message_counts.items()
        }
        assert counts[topics.CYCLE] == rows == 60_000
        # Nothing a client sent reached the file, nor the run (it is whole, as planned).
        assert {c.topic for c in summary.channels.values()} == set(topics.SCHEMAS) | {topics.SHAPE}
        meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
        assert meta["result"]["faults"] == []
        assert meta["result"]["depth_final_mm"] == pytest.approx(60.0, abs=1e-6)
    finally:
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=60)
    assert daemon.returncode == 0, err


def _finished(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:
        return False


@pytest.mark.slow
def test_session_status_follow_is_a_live_panel_and_ctrl_c_ends_it(tmp_path: Path) -> None:
    cfg = _daemon_config(tmp_path)
    sock = str(tmp_path / "d.sock")
    daemon = subprocess.Popen(
        [sys.executable, "-m", "hilctl", "daemon", "--config", str(cfg)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        _wait(sock, lambda s: s.get("state") == "waiting", 60.0)
        session = tmp_path / "s.toml"
        session.write_text(
            f'[session]\nname = "follow"\nconfig = "{cfg}"\nrepetitions = 1\n'
            'clock = "lockstep"\n[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
            encoding="utf-8",
        )
        assert submit(sock, session)["ok"]
        _wait(sock, lambda s: (s.get("run_now") or {}).get("cycles", 0) > 100, 60.0)
        # Ctrl-C at several moments of the panel's refresh: raised as KeyboardInterrupt into
        # rich's Live, it can leave Live's lock held and the panel hung; it must end every
        # time.
        for delay_s in (0.0, 0.03, 0.07, 0.12, 0.21):
            _follow_then_ctrl_c(sock, delay_s)
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(60)


def _follow_then_ctrl_c(sock: str, delay_s: float) -> None:
    """``session status --follow`` on a pty: its panel shows, Ctrl-C ``delay_s`` later
    ends it with status 0 within 30 s."""
    pid, fd = pty.fork()
    if pid == 0:  # the child: the command, on the pty
        os.execv(sys.executable, [sys.executable, "-m", "hilctl", "session", "status",
                                  "--follow", "--socket", sock])  # fmt: skip
    screen = b""
    end = time.monotonic() + 30
    while time.monotonic() < end and not (b"depth" in screen and b"mm" in screen
                                          and screen.count(b"hilctl") >= 3):  # fmt: skip
        if select.select([fd], [], [], 0.5)[0]:
            try:
                screen += os.read(fd, 65536)
            except OSError:
                break
    text = screen.decode(errors="replace")
    for label in ("state", "depth", "tip estimate", "F*", "measured force", "late frames",
                  "last fault", "live view", "ws://127.0.0.1:"):  # fmt: skip
        assert label in text, text[-2000:]
    time.sleep(delay_s)
    os.write(fd, b"\x03")  # Ctrl-C, through the terminal
    # ...which, like a terminal, goes on showing what the panel writes until it ends: a
    # pty nobody reads fills, and the panel's writer blocks in its last write.
    status, end = None, time.monotonic() + 30
    while status is None and time.monotonic() < end:
        if select.select([fd], [], [], 0.2)[0]:
            with contextlib.suppress(OSError):
                os.read(fd, 65536)
        done, code = os.waitpid(pid, os.WNOHANG)
        status = code if done else None
    if status is None:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    os.close(fd)
    assert status is not None, f"Ctrl-C {delay_s} s in did not end the panel in 30 s"
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, status


def test_a_live_port_taken_is_one_line_and_no_live_view(capfd: pytest.CaptureFixture[str]) -> None:
    from hilctl.recording import RecorderProcess

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        process = RecorderProcess({"host": "127.0.0.1", "port": taken.getsockname()[1],
                                   "rate_hz": 50.0})  # fmt: skip
        try:
            assert process.live_port is None
            assert "Address already in use" in process.error, process.error
        finally:
            process.close()
    err = capfd.readouterr().err
    assert "Traceback" not in err
    assert len([ln for ln in err.splitlines() if "hilctl recorder" in ln]) == 1


def test_ctrl_c_never_raises_into_the_follow_panels_refresh(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The follow panel's Ctrl-C is a flag read between refreshes: a SIGINT that comes while
    rich's Live holds its lock lets the refresh finish (a KeyboardInterrupt raised there
    could leave the lock held, and the panel's exit then waited for good). Ctrl-C lands
    here in the middle of the third refresh, inside Live's lock."""
    import rich.live

    from hilctl.cli import service
    from hilctl.service import control_socket

    calls = {"requests": 0, "refreshes_begun": 0, "refreshes_done": 0}

    def fake_request(sock: str, req: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
        calls["requests"] += 1
        return {"state": "running", "run_now": {"depth_mm": 1.0 * calls["requests"]}}

    update = rich.live.Live.update

    def update_with_ctrl_c(self: Any, renderable: Any, *, refresh: bool = False) -> None:
        with self._lock:
            calls["refreshes_begun"] += 1
            if calls["refreshes_begun"] == 3:
                os.kill(os.getpid(), signal.SIGINT)
                sum(range(100_000))  # bytecodes enough for a pending handler to run
            update(self, renderable, refresh=refresh)
            calls["refreshes_done"] += 1

    monkeypatch.setattr(control_socket, "request", fake_request)
    monkeypatch.setattr(rich.live.Live, "update", update_with_ctrl_c)
    assert service.follow("/nonexistent.sock") == 0
    assert calls["refreshes_begun"] == calls["refreshes_done"] == 3, calls
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # given back
