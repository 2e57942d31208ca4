"""Every failure inside the loop is a safe stop (issue 12): an exception injected into each
part of a cycle stops the run safely, with the reason ``internal error: <type>: <message>``,
the traceback in the log, the drive disabled (the trace's last DriveCommand has Enable 0),
the stage stopped and the e-stop raised; what was recorded is kept."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

import hilctl.control.replanner as replanner_module
from hilctl.config import HilctlConfig
from hilctl.control.loop import ControlLoop
from hilctl.control.recorder import Recorder
from hilctl.core.fbg import TipEstimator
from hilctl.core.identify import TissueIdentifier
from hilctl.core.reverse import RemovalRules
from hilctl.core.rl_apid import RlApid
from hilctl.experiments.simulate import run_lockstep
from hilctl.io.asc_trace import CanTrace
from hilctl.io.protocol import Codec

#: The runs are conftest's short_cfg: 6 mm, 1 200 cycles, replans at 2 and 4 mm.
#: Calls of the patched function after activation before it raises (~0.3 s into the run).
AFTER_CALLS = 300


class _Trace(can.Listener):
    def __init__(self) -> None:
        self.frames: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)


@pytest.fixture
def armed(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """``state["on"]`` becomes True when the loop activates: injections wait for it, so
    that configure's warm-up (which calls every kernel once) is not what fails."""
    state: dict[str, Any] = {"on": False, "calls": 0}
    activate = ControlLoop.activate

    def arming(self: ControlLoop) -> None:
        activate(self)
        state["on"] = True

    monkeypatch.setattr(ControlLoop, "activate", arming)
    return state


def _inject(
    monkeypatch: pytest.MonkeyPatch,
    state: dict[str, Any],
    owner: Any,
    name: str,
    after: int = AFTER_CALLS,
    when: Callable[..., bool] = lambda *a, **k: True,
) -> None:
    original = getattr(owner, name)

    def failing(*args: Any, **kwargs: Any) -> Any:
        if state["on"] and when(*args, **kwargs):
            state["calls"] += 1
            if state["calls"] >= after:
                raise RuntimeError(f"injected into {name}")
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, failing)


def _strict(codec: Codec, *args: Any, **kwargs: Any) -> bool:
    return codec.strict  # hilctl's codec; firmware_sim's clips and is not strict


def _enabled_drive_command(codec: Codec, name: str, signals: dict[str, Any]) -> bool:
    return codec.strict and name == "DriveCommand" and signals.get("Enable") == 1


PARTS: dict[str, tuple[Any, str, int, Callable[..., bool]]] = {
    "status decode": (Codec, "receive", AFTER_CALLS, _strict),
    "estimator": (TipEstimator, "tip_weights", AFTER_CALLS, lambda *a, **k: True),
    # F* and its removal rules (the replan strategy takes the replan's force as F*).
    "reverse model": (RemovalRules, "apply", AFTER_CALLS, lambda *a, **k: True),
    # The replan's model runs: the replanner module's insert_from_in_parts (the first replan
    # after the activation, at 2 mm).
    "replan": (replanner_module, "insert_from_in_parts", 1, lambda *a, **k: True),
    "identification": (TissueIdentifier, "add_window", 1, lambda *a, **k: True),
    "controller": (RlApid, "update", AFTER_CALLS, lambda *a, **k: True),
    "encoder": (Codec, "encode", AFTER_CALLS, _enabled_drive_command),
    "recorder": (Recorder, "add", AFTER_CALLS, lambda *a, **k: True),
}


def _last(trace: _Trace, name: str) -> dict[str, Any]:
    """The last frame of message ``name`` in the trace, decoded."""
    msg = Codec.load().message(name)
    frames = [f for f in trace.frames if f.arbitration_id == msg.frame_id]
    assert frames, f"no {name} in the trace"
    return dict(msg.decode(bytes(frames[-1].data), decode_choices=False))  # type: ignore[arg-type]


def _check_safe_state(out: dict[str, Any], trace: _Trace, what: str) -> None:
    assert out["state"] == "safe_stop", out
    assert out["stop_reason"] == f"internal error: RuntimeError: injected into {what}", out
    last = _last(trace, "DriveCommand")
    assert last["Enable"] == 0 and last["SetpointMm"] == 0.0
    stage = _last(trace, "StageCommand")
    assert stage["Enable"] == 0 and stage["SpeedMmS"] == 0.0
    assert _last(trace, "EmergencyStop")["Source"] == 1  # raised by hilctl
    assert 0 < out["cycles"] < 1200  # recorded up to the stop, not to the end


@pytest.mark.parametrize("part", sorted(PARTS))
def test_an_exception_in_each_part_is_a_safe_stop(
    short_cfg: HilctlConfig,
    part: str,
    armed: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    owner, name, after, when = PARTS[part]
    _inject(monkeypatch, armed, owner, name, after, when)
    trace = _Trace()
    with caplog.at_level(logging.ERROR, logger="hilctl.control.loop"):
        run = run_lockstep(short_cfg, "rl-apid", seed=0, observer=CanTrace(trace, True))
    out = run.figures
    _check_safe_state(out, trace, name)
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert "Traceback" in logged and f"injected into {name}" in logged
    assert run.loop is not None and run.loop.recorder.n == out["cycles"]


def test_an_exception_from_the_poll_inside_a_run_is_a_safe_stop(short_cfg: HilctlConfig) -> None:
    calls = {"n": 0}

    def poll() -> None:
        calls["n"] += 1
        if calls["n"] == 20:
            raise RuntimeError("injected into poll")

    trace = _Trace()
    observer = CanTrace(trace, True)
    out = run_lockstep(short_cfg, "rl-apid", seed=0, observer=observer, poll=poll).figures
    _check_safe_state(out, trace, "poll")


def test_a_nan_command_is_refused_by_the_encoder_and_stops_safely(
    short_cfg: HilctlConfig, armed: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Not an injected raise: the controller returns NaN, which the DBC cannot carry."""
    update = RlApid.update

    def nan_after(self: RlApid, reference: float, measured: float) -> float:
        u = update(self, reference, measured)
        armed["calls"] += armed["on"]
        return float("nan") if armed["calls"] > AFTER_CALLS else u

    monkeypatch.setattr(RlApid, "update", nan_after)
    trace = _Trace()
    out = run_lockstep(short_cfg, "rl-apid", seed=0, observer=CanTrace(trace, True)).figures
    assert out["state"] == "safe_stop"
    assert out["stop_reason"].startswith("internal error: EncodeError:"), out
    assert _last(trace, "DriveCommand")["Enable"] == 0


def test_a_runner_that_raises_ends_its_run_recorded_and_the_session(tmp_path: Path) -> None:
    """An exception out of a run (outside the loop's own guards) is that run's internal
    error: meta.json and INCOMPLETE say so, the report is written, the session ends."""
    from hilctl.experiments.session import create_session_dir, run_prepared

    session_file = tmp_path / "s.toml"
    scenario = tmp_path / "c.toml"
    scenario.write_text(
        "[insertion]\ndepth_mm = 6.0\n[seeds]\ndepths_mm = [3.0, 6.0]\n"
        "[plan]\nforce_stop_depth_mm = 5.0\n",
        encoding="utf-8",
    )
    session_file.write_text(
        '[session]\nname = "x"\nconfig = "c.toml"\nrepetitions = 2\n'
        '[[groups]]\nname = "RL"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    prepared = create_session_dir(session_file, tmp_path / "out")
    root = prepared.root

    def runner(cfg: Any, controller: str, seed: int, plan: Any, observer: Any) -> Any:
        run_lockstep(cfg, controller, seed, plan, observer=observer)
        raise RuntimeError("injected after the run")

    assert run_prepared(prepared, runner, None, lockstep=True) == (False, False)
    run = root / "rl-01"
    assert "internal error: RuntimeError: injected after the run" in (run / "INCOMPLETE").read_text(
        encoding="utf-8"
    )
    import json

    meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
    assert meta["complete"] is False and meta["rows"] > 0
    assert not (root / "rl-02").exists()  # the session ended there
    assert (root / "report.md").exists()


def test_the_daemon_survives_an_internal_error_in_a_session(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hilctl.service.queue
    from hilctl.experiments.session import create_session_dir
    from hilctl.service.daemon import Daemon

    cfg_path = tmp_path / "d.toml"
    cfg_path.write_text(f'[daemon]\nsocket_path = "{tmp_path}/d.sock"\n', encoding="utf-8")
    (tmp_path / "s.toml").write_text(
        '[session]\nname = "x"\nconfig = "d.toml"\nrepetitions = 1\n'
        '[[groups]]\nname = "RL"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    daemon = Daemon(cfg_path)
    daemon.state = "idle"
    daemon.sessions.pending = create_session_dir(tmp_path / "s.toml", tmp_path / "out")

    def broken(*args: Any, **kwargs: Any) -> bool:
        raise ZeroDivisionError("injected into the session")

    monkeypatch.setattr(hilctl.service.queue, "run_prepared", broken)
    daemon._run_pending()
    assert daemon.sessions.last_session is not None
    result = daemon.sessions.last_session["result"]
    assert result == "failed: internal error: ZeroDivisionError: injected into the session"
    assert daemon.state in ("idle", "waiting") and daemon.sessions.pending is None


@pytest.mark.slow
def test_an_exception_from_the_poll_of_a_realtime_run_is_a_safe_stop() -> None:
    """The daemon's poll inside a real-time run, against firmware_sim in its own process."""
    from hilctl.control.realtime import run_insertion
    from hilctl.devtools.faultbench import fault_config
    from hilctl.experiments.fwsim_process import FirmwareSim
    from hilctl.experiments.simulate import nominal_plan
    from hilctl.io.bus import make_bus
    from hilctl.io.demodulators import make_demodulator

    cfg = fault_config("sigkill", tolerant=True)  # no fault injected at firmware_sim
    calls = {"n": 0}

    def poll() -> None:
        calls["n"] += 1
        if calls["n"] == 30:  # ~0.3 s into the run
            raise RuntimeError("injected into poll")

    trace = _Trace()
    with FirmwareSim(cfg, "realtime") as sim:
        bus = make_bus(cfg.can)
        demod = make_demodulator(cfg)
        demod.open()
        try:
            out = run_insertion(
                cfg, bus, demod, "rl-apid", nominal_plan(cfg), poll=poll,
                observer=CanTrace(trace, False),
            ).figures  # fmt: skip
        finally:
            demod.close()
            bus.shutdown()
    _check_safe_state(out, trace, "poll")
    assert sim.report["enabled"] is False and sim.report["estops"] == 1
