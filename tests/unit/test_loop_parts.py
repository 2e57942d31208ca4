"""The pieces taken out of ControlLoop (issue 13), each on its own: the end effector's status
(control/status.py), the cycle's numerics (control/pipeline.py), the seeds' tally
(control/recorder.py), the drive link's sequences (io/drive_link.py), the event sink
(control/events.py) and the supervisor's limits from the config."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator

import can
import numpy as np
import pytest

from hilctl.config import HilctlConfig
from hilctl.control.controllers import make_controller
from hilctl.control.events import Events
from hilctl.control.loop import supervisor_limits
from hilctl.control.pipeline import Pipeline
from hilctl.control.recorder import COLUMNS, Recorder, SeedTally
from hilctl.control.status import EndEffectorStatus
from hilctl.core.supervisor import Inputs
from hilctl.experiments.simulate import nominal_plan, with_overrides
from hilctl.io.drive_link import SOURCE_HILCTL, DriveLink
from hilctl.io.lockstep_bus import lockstep_pair
from hilctl.io.protocol import Codec, DriveFault, DriveState, EstopReason

# --------------------------------------------------------------------------- status


def _from_end_effector(name: str, signals: dict[str, float]) -> can.Message:
    """A frame as firmware_sim sends it (its codec, its alive counters)."""
    return _FWSIM.encode(name, signals)


_FWSIM = Codec.load(strict=False)


@pytest.fixture
def hilctl_codec() -> Codec:
    return Codec.load()


def test_a_drive_status_updates_the_force_state_faults_and_when(hilctl_codec: Codec) -> None:
    st = EndEffectorStatus()
    frame = _from_end_effector(
        "DriveStatus",
        {"ForceN": 1.25, "PositionMm": 0.5, "State": int(DriveState.FAULT), "Faults": 8},
    )
    assert st.receive(frame, hilctl_codec, tick=42) == ""
    assert st.force_n == pytest.approx(1.25, abs=1e-3)
    assert (st.drive_state, st.drive_faults) == (DriveState.FAULT, 8)
    assert (st.drive_seen_tick, st.drive_count, st.stage_count) == (42, 1, 0)
    assert st.drive_fault() == f"{DriveFault(8)!r}"
    st.drive_state = DriveState.ENABLED
    assert st.drive_fault() == ""  # fault bits without the FAULT state: not a drive fault


def test_a_stage_status_updates_the_depth(hilctl_codec: Codec) -> None:
    st = EndEffectorStatus()
    frame = _from_end_effector("StageStatus", {"DepthMm": 12.5, "SpeedMmS": 5.0, "State": 1})
    assert st.receive(frame, hilctl_codec, tick=3) == ""
    assert st.depth_mm == pytest.approx(12.5, abs=1e-5)  # the DBC's resolution
    assert (st.stage_count, st.drive_count) == (1, 0)


def test_own_frames_are_dropped_before_decoding_and_not_traced(hilctl_codec: Codec) -> None:
    st, traced = EndEffectorStatus(), []
    own = Codec.load().encode(*DriveLink().disable())  # looped back by udp_multicast
    assert st.receive(own, hilctl_codec, tick=1, trace=traced.append) == ""
    assert traced == [] and hilctl_codec.counters.good == 0
    assert hilctl_codec.counters.rejected() == 0
    status = _from_end_effector("StageStatus", {"DepthMm": 1.0, "SpeedMmS": 0.0, "State": 0})
    st.receive(status, hilctl_codec, tick=2, trace=traced.append)
    assert traced == [status] and hilctl_codec.counters.good == 1


def test_an_error_frame_and_an_end_effector_estop_are_reasons_to_stop(
    hilctl_codec: Codec,
) -> None:
    st = EndEffectorStatus()
    error = can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8))
    assert st.receive(error, hilctl_codec, tick=1) == "bus error frame (bus-off)"
    assert hilctl_codec.counters.error_frames == 1
    ours = _from_end_effector("EmergencyStop", {"Source": SOURCE_HILCTL, "Reason": 2})
    assert st.receive(ours, hilctl_codec, tick=2) == ""  # our own e-stop, echoed
    theirs = _from_end_effector("EmergencyStop", {"Source": 2, "Reason": 1})
    assert st.receive(theirs, hilctl_codec, tick=3) == "emergency stop from the end effector"


def test_a_corrupt_status_is_counted_and_changes_nothing(hilctl_codec: Codec) -> None:
    st = EndEffectorStatus()
    signals = {"ForceN": 2.0, "PositionMm": 0.0, "State": 1, "Faults": 0}
    frame = _from_end_effector("DriveStatus", signals)
    data = bytearray(frame.data)
    data[0] ^= 0xFF  # the E2E CRC
    frame.data = data
    assert st.receive(frame, hilctl_codec, tick=5) == ""
    assert st.drive_count == 0 and st.force_n == 0.0 and hilctl_codec.counters.bad_crc == 1


# --------------------------------------------------------------------------- seeds


def test_each_seed_is_tallied_once_even_when_a_cycle_passes_two() -> None:
    tally = SeedTally([2.0, 4.0, 6.0], lateral_mm=0.5)
    tally.passed(1.0, tip_mm=0.0, true_tip_mm=0.0)
    assert tally.estimate_errors_mm == []
    tally.passed(4.0, tip_mm=0.2, true_tip_mm=0.4)  # 2 and 4 mm at once
    tally.passed(4.5, tip_mm=9.0, true_tip_mm=9.0)  # nothing new
    assert tally.estimate_errors_mm == pytest.approx([0.3, 0.3])
    assert tally.true_errors_mm == pytest.approx([0.1, 0.1])
    tally.passed(6.0 - 1e-10, tip_mm=1.5, true_tip_mm=None)  # within 1e-9: reached
    assert tally.estimate_errors_mm[-1] == pytest.approx(1.0) and len(tally.true_errors_mm) == 2


# --------------------------------------------------------------------------- pipeline


@pytest.fixture(scope="module")
def pipe(short_cfg: HilctlConfig) -> Iterator[Pipeline]:
    p = Pipeline(short_cfg, nominal_plan(short_cfg))
    p.warm_up(make_controller(short_cfg, "pid"))
    yield p


def _fixed_force(pipe: Pipeline, raw: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """The replan's force: F* of the reverse solve toward the model's own δ_e."""
    monkeypatch.setattr(pipe.replanner, "force_n", raw)


def test_the_reference_slews_toward_f_star_and_a_removal_acts_at_once(
    pipe: Pipeline, short_cfg: HilctlConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    slew = short_cfg.loop.force_reference_slew_n_per_s
    _fixed_force(pipe, 1.0, monkeypatch)
    pipe._force_ref = 0.0
    refs = [pipe.reference(1.0, elapsed_s=1e-3).force_n for _ in range(30)]
    assert refs[0] == pytest.approx(slew * 1e-3)
    assert np.diff(refs).max() <= slew * 1e-3 + 1e-12
    assert refs[-1] == pytest.approx(1.0) and max(refs) <= 1.0  # reaches F*, no overshoot
    _fixed_force(pipe, 10.0 * short_cfg.plan.max_force_n, monkeypatch)
    over = pipe.reference(1.0, elapsed_s=1e-3)
    assert (over.force_n, over.removal) == (0.0, "over_max_force")  # at once, not slewed
    stop = short_cfg.plan.force_stop_depth_mm
    _fixed_force(pipe, 0.5, monkeypatch)
    past = pipe.reference(stop, elapsed_s=1e-3)  # the look-ahead is past d_l2
    assert (past.force_n, past.removal, past.raw_force_n) == (0.0, "past_stop_depth", 0.0)


def test_a_force_that_is_not_a_number_is_no_force(
    pipe: Pipeline, monkeypatch: pytest.MonkeyPatch
) -> None:
    _fixed_force(pipe, math.nan, monkeypatch)
    pipe._force_ref = 0.8
    ref = pipe.reference(1.0, elapsed_s=1e-3)
    assert math.isnan(ref.raw_force_n) and ref.force_n == 0.0 and ref.removal == "not_finite"


def test_the_per_cycle_reverse_solve_toward_the_models_own_tip_is_the_replanned_force(
    short_cfg: HilctlConfig,
) -> None:
    """Why the cycle takes the replan's force as F*: on the path the loop measures, the
    reverse solve toward the forward model's tip under a force gives that force back."""
    from hilctl.core.needle import CutPath, RitzModel

    model = RitzModel(short_cfg.needle_params())
    l0 = short_cfg.geometry.guide_to_tissue_mm
    rng = np.random.default_rng(7)
    for _ in range(20):
        cut = CutPath(l0)
        for k in range(int(rng.integers(1, 300))):
            cut.append(l0 + 0.25 * (k + 1), float(rng.normal(0.0, 0.5)))
        l = cut.last[0] + float(rng.uniform(0.01, 1.5))
        force = float(rng.uniform(-3.8, 3.8))
        system = model.system(l, cut)
        tip = float(model.solve_forward(system, force).sum())
        assert model.reverse_to(l, cut, tip) == pytest.approx(force, abs=1e-9)


def test_replans_are_due_every_replan_mm_and_never_two_at_once(short_cfg: HilctlConfig) -> None:
    pipe = Pipeline(short_cfg, nominal_plan(short_cfg))
    rec = Recorder(100)
    every = short_cfg.loop.replan_mm
    pipe.first_replan(rec)
    assert pipe.replanner.replans == 1 and pipe.replan_at == every
    assert not pipe.start_replan(every - 0.01, rec)
    assert pipe.start_replan(every + 0.1, rec)
    assert not pipe.start_replan(every * 3, rec)  # one is running
    steps = 0
    while pipe._job is not None:
        pipe.step_replan()
        steps += 1
    assert steps >= 2 and pipe.replanner.replans == 2
    assert pipe.replan_at == pytest.approx(every + 0.1 + every)


@pytest.mark.parametrize("identify", [False, True])
def test_a_real_time_replan_in_parts_gives_the_whole_runs_force_over_more_cycles(
    identify: bool,
) -> None:
    """``replan_steps_per_cycle`` (real time): a replan's model runs are cut into parts of
    that many model steps, a cycle each, and so are the tissue estimate's window (a cycle
    per model run) and the least squares (a cycle for BVLS when a bound binds); the force,
    the tissue estimate and the predicted final tip are those of the replan made whole, bit
    for bit. With the estimate, the cycles so far are the recorded forces: a square wave."""
    cfg = with_overrides(
        HilctlConfig(), identify={"enabled": identify, "stiffness_factors": [0.8, 1.0, 1.25]}
    )
    plan = nominal_plan(cfg)
    out = []
    for part in (0, 24, 5):
        pipe = Pipeline(cfg, plan)
        pipe.replan_steps_per_cycle = part
        rec = Recorder(1000)
        pipe.first_replan(rec)
        for d in np.arange(0.05, 20.0, 0.05):  # a bent needle's cut path, to 20 mm
            pipe.cut.append(pipe.l0 + float(d), -0.01 * float(d) ** 1.5)
            row = np.full(len(COLUMNS), np.nan)
            row[COLUMNS.index("depth_mm")] = d
            row[COLUMNS.index("force_measured_n")] = 2.0 if int(d) % 2 else -2.0
            rec.add(tuple(row))
        assert pipe.start_replan(20.0, rec)
        steps = 0
        while pipe._job is not None:
            pipe.step_replan()
            steps += 1
        r = pipe.replanner
        out.append((steps, r.force_n, r.predicted_final_mm, r.tissue_estimate))
    (whole, *_), (in_24, *_), (in_5, *_) = out
    # 120 steps of 0.5 mm a run: 5 parts of 24, 24 of 5; the window's 6 runs (3 K × 2)
    # a cycle each in parts only
    assert whole < in_24 < in_5
    assert out[0][1:] == out[1][1:] == out[2][1:]
    assert out[0][1] != 0.0
    assert (out[0][3].windows == 1) == identify


def test_the_tip_estimate_grows_the_cut_path_at_its_spacing(short_cfg: HilctlConfig) -> None:
    pipe = Pipeline(short_cfg, nominal_plan(short_cfg))
    lam0 = np.asarray(pipe.layout.center_wavelengths_nm, dtype=np.float64)
    spacing = short_cfg.loop.cut_path_spacing_mm
    n0 = len(pipe.cut)
    for d in np.arange(0.0, 2.0, 0.05):
        tip = pipe.tip(lam0, float(d), 0.0)
        assert tip == pytest.approx(0.0, abs=1e-9)  # straight gratings: a straight needle
    assert len(pipe.cut) - n0 == pytest.approx(2.0 / spacing, abs=1)


# --------------------------------------------------------------------------- drive link


def test_the_drive_links_sequences_in_order_and_each_frame_encodes() -> None:
    link, codec = DriveLink(), Codec.load()
    names = {
        "start": [c[0] for c in link.start(5.0, 80.0)],
        "stop": [c[0] for c in link.stop(12.0)],
        "emergency": [c[0] for c in link.emergency_stop(12.0, EstopReason.SUPERVISOR)],
        "reset": [c[0] for c in link.reset()],
    }
    assert names == {
        "start": ["DriveCommand", "StageCommand"],
        "stop": ["DriveCommand", "StageCommand"],
        "emergency": ["DriveCommand", "StageCommand", "EmergencyStop"],
        "reset": ["DriveCommand", "StageCommand"],
    }
    assert link.stop(12.0)[0][1]["Enable"] == 0 and link.start(5.0, 80.0)[0][1]["Enable"] == 1
    assert link.reset()[1][1]["Reset"] == 1
    for seq in (
        link.start(5.0, 80.0),
        link.emergency_stop(math.nan, EstopReason.SUPERVISOR),
        link.reset(),
    ):
        for command in seq:
            codec.encode(*command)  # strict: exactly the DBC's signals, within range


# --------------------------------------------------------------------------- events


def test_a_failing_event_sink_never_raises(caplog: pytest.LogCaptureFixture) -> None:
    def broken(name: str, fields: dict[str, object]) -> None:
        raise OSError("disk full")

    events = Events(broken)
    with caplog.at_level(logging.ERROR):
        events.emit("safe_stop", {"reason": "x"})
        events.can_fault("bad_crc", "DriveStatus")
    assert "event sink failed on safe_stop" in caplog.text


def test_an_internal_error_without_a_sink_goes_to_the_log_with_its_traceback(
    caplog: pytest.LogCaptureFixture,
) -> None:
    try:
        raise ZeroDivisionError("in the estimator")
    except ZeroDivisionError as err:
        with caplog.at_level(logging.ERROR):
            Events(None).internal_error("estimator", "internal error: ZeroDivisionError", err)
    assert "Traceback" in caplog.text and "in the estimator" in caplog.text
    got: list[tuple[str, dict[str, object]]] = []
    Events(lambda n, f: got.append((n, f))).internal_error("x", "why", ValueError("v"))
    assert got[0][0] == "internal_error" and "ValueError: v" in str(got[0][1]["traceback"])


# --------------------------------------------------------------------------- supervisor


def test_the_supervisors_limits_come_from_the_config(short_cfg: HilctlConfig) -> None:
    lim = supervisor_limits(short_cfg)
    cfg = short_cfg
    assert lim.depth_limit_mm == cfg.insertion.depth_mm + cfg.loop.depth_margin_mm
    assert lim.force_limit_n == cfg.plan.max_force_n + cfg.loop.force_margin_n
    assert lim.status_timeout_ticks == cfg.can.status_timeout_ms * cfg.drive.tick_hz / 1000.0
    assert lim.fbg_silence_cycles == cfg.loop.fbg_silence_cycles


def test_the_named_inputs_fill_the_fields_they_name() -> None:
    assert Inputs.tick(3, 4, "f") == Inputs(
        "tick", ticks_since_status=3, ticks_since_frame=4, drive_fault="f"
    )
    assert Inputs.frame("nan", 7, 2, 3.5, 1.25) == Inputs(
        "frame",
        frame_fault="nan",
        frame_sequence=7,
        bad_frames_in_row=2,
        depth_mm=3.5,
        force_n=1.25,
    )


def test_a_loop_on_a_closed_bus_stops_safely_with_the_bus_error() -> None:
    """The loop with its parts: a send that fails is a safe stop, recorded once."""
    from hilctl.control.loop import ControlLoop, LoopState
    from hilctl.experiments.simulate import nominal_plan

    cfg = HilctlConfig()
    bus, other = lockstep_pair()
    loop = ControlLoop(cfg, bus, make_controller(cfg, "pid"), nominal_plan(cfg))
    loop.state = LoopState.ACTIVE  # as if configured and activated
    bus.shutdown()
    loop.deactivate()  # its sends fail on the closed bus
    other.shutdown()
    assert loop.state == LoopState.SAFE_STOP and loop.stop_reason.startswith("bus error on send")
    assert loop.faults == [loop.stop_reason]


# --------------------------------------------------------------------------- strategies


def test_the_papers_reverse_solve_puts_the_modelled_tip_on_the_target(
    short_cfg: HilctlConfig,
) -> None:
    """Eq 18–19: under the F* that reverse_to returns, the forward model's tip at the next
    depth is the target."""
    from hilctl.core.needle import CutPath, RitzModel

    model = RitzModel(short_cfg.needle_params())
    l0 = short_cfg.geometry.guide_to_tissue_mm
    cut = CutPath(l0, 0.0)
    for i, u in enumerate((0.0, -0.02, -0.05, -0.09, -0.12), start=1):
        cut.append(l0 + 0.25 * i, u)
    for target in (-0.3, 0.0, 0.4):
        f_star = model.reverse_to(l0 + 1.75, cut, target)
        g = model.solve_forward(model.system(l0 + 1.75, cut), f_star)
        assert float(np.sum(g)) == pytest.approx(target, abs=1e-9)


def test_the_paper_strategy_aims_at_the_plan_without_replans_or_slew(
    short_cfg: HilctlConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = with_overrides(short_cfg, loop={"strategy": "paper"})
    plan = nominal_plan(cfg)
    pipe = Pipeline(cfg, plan)
    assert not pipe.first_replan(Recorder(10)) and not pipe.start_replan(5.0, Recorder(10))
    asked: list[float] = []

    def reverse_to(free_length_mm: float, cut: object, target: float) -> float:
        asked.append(target)
        return 2.0

    monkeypatch.setattr(pipe.model, "reverse_to", reverse_to)
    ref = pipe.reference(1.0, elapsed_s=1e-3)
    assert asked == [plan.tip_at(1.0 + cfg.loop.lookahead_mm)]
    assert ref.force_n == 2.0  # at once: no slew
    monkeypatch.setattr(pipe.model, "reverse_to", lambda *a: 10.0 * cfg.plan.max_force_n)
    assert pipe.reference(1.0, elapsed_s=1e-3).removal == "over_max_force"


def test_a_paper_strategy_run_completes_without_replanning(short_cfg: HilctlConfig) -> None:
    from hilctl.experiments.simulate import simulate

    out = simulate(with_overrides(short_cfg, loop={"strategy": "paper"}), "rl-apid", seed=0)
    assert out["state"] == "done" and out["replans"] == 0
    assert np.isfinite(out["tip_path_rms_mm"]) and np.isfinite(out["tip_deflection_final_mm"])
