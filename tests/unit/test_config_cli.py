"""Config validation and the CLI contract (spec §7)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hilctl.cli import main
from hilctl.config import SIMULATOR_SECTIONS
from hilctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
NOMINAL = ROOT / "config" / "scenarios" / "nominal.toml"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    return p


BAD = [
    (
        "[tissue]\nstifness_n_per_mm2 = 0.05\n",
        "tissue.stifness_n_per_mm2: unknown key (did you mean 'stiffness_n_per_mm2'?)",
    ),
    ("[model]\nn_modes = 'eight'\n", "model.n_modes: Input should be a valid integer"),
    (
        "[tissue]\nstiffness_n_per_mm2 = -0.05\n",
        "tissue.stiffness_n_per_mm2: Input should be greater than 0",
    ),
    ("[insertion]\ndepth_mm = 170.0\n", "insertion.depth_mm: 170.0 mm is beyond the needle"),
    (
        "[geometry]\nguide_to_force_mm = 40.0\n",
        "geometry.guide_to_force_mm: 40.0 mm must be below guide_to_tissue_mm",
    ),
    (
        "[geometry]\nguide_to_force_mm = 55.0\nguide_to_tissue_mm = 40.0\n",
        "geometry.guide_to_force_mm",
    ),
    ("[tisue]\n", "tisue: unknown key (did you mean 'tissue'?)"),
    ("[model\nn_modes = 8\n", "TOML syntax"),
    ("[model]\nn_modes = 31\n", "model.n_modes: Input should be less than or equal to 30"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_bad_config_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    path = _write(tmp_path, text)
    assert main(["plan", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"hilctl: error: {path}: ")
    assert message in err


def test_missing_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "insert", "/nonexistent/x.toml"]) == 2
    assert capsys.readouterr().err == "hilctl: error: /nonexistent/x.toml: no such file\n"


def test_entry_point_prints_no_traceback(tmp_path: Path) -> None:
    path = _write(tmp_path, "[needle]\nlength_mm = -1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "hilctl", "plan", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "needle.length_mm: Input should be greater than 0" in proc.stderr


def test_plan_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", str(NOMINAL), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "force_n",
        "start_depth_mm",
        "stop_depth_mm",
        "cost_mm3",
        "depth_mm",
        "tip_deflection_mm",
    ):
        assert key in out
    assert len(out["depth_mm"]) == len(out["tip_deflection_mm"]) == 160
    assert out["force_n"] < 0 < out["cost_mm3"]


def test_model_insert_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "insert", str(NOMINAL), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["depth_mm"]) == len(out["tip_deflection_mm"]) == 160
    assert out["depth_mm"][-1] == pytest.approx(80.0)


def test_human_readable_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "insert", str(NOMINAL)]) == 0
    assert "tip deflection (mm)" in capsys.readouterr().out


def test_bench_model_json(capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.perf_counter()
    assert main(["bench", "model", "--solves", "500", "--json"]) == 0
    wall_us = (time.perf_counter() - t0) * 1e6
    out = json.loads(capsys.readouterr().out)
    assert out["solves"] == 500 and out["n_modes"] == 8 and out["insertion_depth_mm"] == 80.0
    # Against a clock of its own: 500 timed solves and 21 insertions fit in the call's wall
    # time (a bench that mis-scaled its units, or timed nothing, fails this).
    assert 0 < out["reverse_solve_us_p50"] <= out["reverse_solve_us_p99"]
    assert out["reverse_solve_us_p99"] <= out["reverse_solve_us_max"] < wall_us
    assert 500 * out["reverse_solve_us_p50"] + 20e3 * out["insertion_ms_median"] < wall_us


def test_empty_config_is_the_nominal_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, "")
    assert main(["model", "insert", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tip_deflection_mm"][-1] == pytest.approx(
        3.6035, abs=1e-3
    )


def test_bench_controller_json(capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.perf_counter()
    assert main(["bench", "controller", "--cycles", "2000", "--json"]) == 0
    wall_us = (time.perf_counter() - t0) * 1e6
    out = json.loads(capsys.readouterr().out)
    assert out["cycles"] == 2000
    for key in ("pid", "rl_apid"):
        assert 0 < out[f"{key}_update_us_p50"] <= out[f"{key}_update_us_p99"]
        assert out[f"{key}_update_us_max"] < wall_us
    # 2000 timed updates of each controller fit in the call's wall time.
    assert 2000 * (out["pid_update_us_p50"] + out["rl_apid_update_us_p50"]) < wall_us


def test_unknown_controller_name_in_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, '[controller]\nname = "rl_apid"\n')
    assert main(["plan", str(path)]) == 2
    assert "controller.name: Input should be 'none', 'feedforward'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[fbg]\nfibre_angles_deg = [0.0, 180.0]\ncenter_wavelengths_nm = [[1530.0]] \n"
            "grating_positions_from_tip_mm = [10.0]\n",
            "fbg.fibre_angles_deg: 2 fibres",
        ),
        (
            "[fbg]\ncenter_wavelengths_nm = [[1530.0, 1535.0]]\n",
            "fbg.center_wavelengths_nm: needs 3 lists",
        ),
        ('[demodulator]\nkind = "replay"\n', "demodulator.replay_path: is needed"),
        ('[demodulator]\nkind = "usb"\n', "demodulator.kind: Input should be 'serial'"),
    ],
)
def test_bad_fbg_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    path = _write(tmp_path, text)
    assert main(["fbg", "decode", "x.bin", "--config", str(path), "--depth-mm", "10"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_bench_fbg_decodes_every_frame_it_made(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "fbg", "--frames", "500", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 500 and set(out) == {"frames", "seconds", "decode_frames_per_s"}


#: Each value the DBC cannot carry, or that would hide a safety stop: (TOML, the key named,
#: what the message says).
REFUSED = [
    ("[insertion]\nspeed_mm_s = 60\n", "insertion.speed_mm_s", "StageCommand.SpeedMmS range"),
    ("[controller]\ncommand_limit_mm = 90\n", "controller.command_limit_mm", "[-80, 80]"),
    (
        "[needle]\nlength_mm = 400\n[insertion]\ndepth_mm = 170\n",
        "insertion.depth_mm",
        "TargetDepthMm",
    ),
    ("[insertion]\ndepth_mm = 159.5\n[needle]\nlength_mm = 300\n", "loop.depth_margin_mm", "160"),
    ("[plan]\nmax_force_n = 40\n", "plan.max_force_n", "DriveStatus.ForceN"),
    ("[loop]\nforce_margin_n = 29\n", "loop.force_margin_n", "DriveStatus.ForceN"),
    ("[loop]\nforce_margin_n = inf\n", "loop.force_margin_n", "finite number"),
    ("[tissue]\ncutting_force_n = nan\n", "tissue.cutting_force_n", "finite number"),
    ("[controller]\nsimc_tau_c_ms = inf\n", "controller.simc_tau_c_ms", "finite number"),
    (
        "[fbg]\ncenter_wavelengths_nm = [[1530.0, 1535.0, 1540.0, 1545.0, 1550.0, -inf]]\n",
        "fbg.center_wavelengths_nm[0][5]",
        "finite number",
    ),
    ("[end_effector]\nheartbeat_timeout_ms = 150\n", "end_effector.heartbeat_timeout_ms", "twice"),
]


@pytest.mark.parametrize("command", ["plan", "simulate"])
@pytest.mark.parametrize(("text", "key", "says"), REFUSED)
def test_values_outside_the_dbc_or_not_finite_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, text: str, key: str, says: str
) -> None:
    path = _write(tmp_path, text)
    assert main([command, str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"hilctl: error: {path}: {key}: "), err
    assert says in err, err


def test_the_dbc_limits_are_read_from_the_dbc() -> None:
    from hilctl.dbc import signal_limits
    from hilctl.io.protocol import Codec

    sig = Codec.load().message("StageCommand").get_signal_by_name("SpeedMmS")
    assert signal_limits("StageCommand", "SpeedMmS") == (sig.minimum, sig.maximum) == (0, 50)


def test_a_relative_path_in_a_config_resolves_against_the_file(tmp_path: Path) -> None:
    from hilctl.config import load_config

    sub = tmp_path / "etc"
    sub.mkdir()
    path = _write(sub, '[daemon]\nsocket_path = "run/d.sock"\nout_dir = "../runs"\n'
                       '[demodulator]\nreplay_path = "frames.bin"\n')  # fmt: skip
    cfg = load_config(path)
    assert cfg.daemon.socket_path == str(sub / "run" / "d.sock")
    assert cfg.daemon.out_dir == str(tmp_path / "runs")
    assert cfg.demodulator.replay_path == str(sub / "frames.bin")
    assert load_config(_write(sub, '[daemon]\nout_dir = "/abs"\n')).daemon.out_dir == "/abs"


CONFIG = ROOT / "config"
#: Every shipped config: the scenarios and the daemon's; each kind of file in its folder.
SHIPPED = sorted([*(CONFIG / "scenarios").glob("*.toml"), CONFIG / "daemon.toml"])
STUDIES = sorted((CONFIG / "studies").glob("*.toml"))
SESSIONS = sorted((CONFIG / "sessions").glob("*.toml"))


def test_each_kind_of_config_file_is_in_its_own_folder() -> None:
    """A session file holds [session], a study [study], a scenario neither."""
    for p in SESSIONS:
        assert "[session]" in p.read_text(encoding="utf-8"), p
    for p in STUDIES:
        assert "[study]" in p.read_text(encoding="utf-8"), p
    for p in (CONFIG / "scenarios").glob("*.toml"):
        text = p.read_text(encoding="utf-8")
        assert "[session]" not in text and "[study]" not in text, p


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.name)
def test_every_shipped_study_loads(path: Path) -> None:
    """Every value each distribution can give is a valid scenario (load_study checks)."""
    from hilctl.experiments.study import load_study

    study = load_study(path)
    assert study.file.study.patients >= 200 and study.keys


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_config_show_prints_the_resolved_config_that_loads_back_the_same(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], path: Path
) -> None:
    from firmware_sim.config import load_scenario

    assert main(["config", "show", str(path)]) == 0
    shown = capsys.readouterr().out
    # Every section of both sides is printed, the simulator's with its defaults.
    for section in ("[loop]", "[plant]", "[scenario]", "[faults]", "[end_effector]"):
        assert section in shown, section
    assert "heartbeat_timeout_ms = 300.0" in shown
    back = tmp_path / "shown.toml"
    back.write_text(shown, encoding="utf-8")
    cfg_back, sim_back = load_scenario(back)
    cfg, sim = load_scenario(path)
    assert sim_back == sim
    assert cfg_back.model_dump(exclude=set(SIMULATOR_SECTIONS)) == cfg.model_dump(
        exclude=set(SIMULATOR_SECTIONS)
    )


def test_each_side_validates_its_own_sections_and_an_unknown_section_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """hilctl carries the simulator's sections unread; firmware_sim validates them, with the
    same one-line errors; a section neither side knows is an error on hilctl's side."""
    from firmware_sim.config import sim_config
    from hilctl.config import load_config

    typo = _write(tmp_path, "[plant]\nstifness_n_per_mm2 = 0.06\n")
    cfg = load_config(typo)  # hilctl's side: not its section to judge
    assert cfg.plant == {"stifness_n_per_mm2": 0.06}
    with pytest.raises(ConfigError, match=r"plant\.stifness_n_per_mm2: unknown key \(did you"):
        sim_config(cfg, str(typo))
    for command in (["simulate", str(typo)], ["plan", str(typo)], ["config", "show", str(typo)]):
        assert main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "plant.stifness_n_per_mm2: unknown key" in err, err
    bad_value = _write(tmp_path, '[faults]\nkind = "gremlins"\n')
    with pytest.raises(ConfigError, match=r"faults\.kind"):
        sim_config(load_config(bad_value))
    unknown = _write(tmp_path, "[plnt]\nstiffness_n_per_mm2 = 0.06\n")
    with pytest.raises(ConfigError, match=r"plnt: unknown key \(did you mean 'plant'\?\)"):
        load_config(unknown)
    old_place = _write(tmp_path, "[loop]\nwatchdog_ms = 20.0\n")  # now [end_effector]'s
    with pytest.raises(ConfigError, match=r"loop\.watchdog_ms: unknown key"):
        load_config(old_place)


def test_firmware_sim_refuses_a_bad_scenario_in_one_line(tmp_path: Path) -> None:
    path = _write(tmp_path, "[end_effector]\nwatchdog_ms = -1\n")
    out = subprocess.run(
        [sys.executable, "-m", "firmware_sim", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "end_effector.watchdog_ms" in out.stderr, out.stderr


def test_config_show_of_a_bad_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["config", "show", str(_write(tmp_path, "[loop]\nreplan = 1\n"))]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "loop.replan: unknown key" in err


def _uncommented(text: str) -> str:
    """config/scenarios/nominal.toml with its reference lines (``# key = value`` and the lines of a
    multi-line array) made active."""
    return "\n".join(
        re.sub(r"^# (?=\w+ = |\s+\[|\]\s*(#.*)?$)", "", line) for line in text.split("\n")
    )


def test_nominal_toml_lists_every_key_with_the_codes_default() -> None:
    """The shipped nominal scenario sets only [force_profile]; every other key is there,
    commented out, at its default. Uncommented, it is exactly the defaults: the reference
    cannot drift from the code."""
    import tomllib

    from firmware_sim.config import load_scenario, resolved_dump
    from hilctl.config import HilctlConfig, parse_config

    text = NOMINAL.read_text(encoding="utf-8")
    shipped = resolved_dump(load_scenario(NOMINAL)[0])
    defaults = resolved_dump(HilctlConfig())
    differs = {
        s: {k: v for k, v in keys.items() if defaults[s][k] != v} for s, keys in shipped.items()
    }
    assert {s: d for s, d in differs.items() if d} == {
        "force_profile": {"force_n": -3.0, "start_depth_mm": 10.0}
    }
    data = tomllib.loads(_uncommented(text))
    missing = [
        f"{s}.{k}"
        for s, keys in defaults.items()
        for k, v in keys.items()
        if v is not None and k not in data.get(s, {})
    ]
    assert not missing, f"config/scenarios/nominal.toml does not list {missing}"
    data["force_profile"] = {}
    assert resolved_dump(parse_config(data)) == defaults


def test_a_study_without_a_terminal_prints_a_line_every_few_percent(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from hilctl.cli.study import PROGRESS_LINE_EVERY, _progress_lines

    progress = _progress_lines("small", arms=4)
    for done in range(401):  # 100 patients × 4 arms
        progress(done, 400, 60.0)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == round(1 / PROGRESS_LINE_EVERY) + 1  # 0 %, every 5 %, 100 %
    assert lines[-1] == "[400/400] small: 100 of 100 patients, 100.0 patients/min"


def test_a_horizon_shorter_than_the_drives_lag_is_refused() -> None:
    from hilctl.config import parse_config
    from hilctl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"rl_apid.horizon_ms: 10 ms must be at least"):
        parse_config({"rl_apid": {"horizon_ms": 10.0}})


def test_the_plan_keeps_its_force_within_the_fraction_of_f_max() -> None:
    from hilctl.config import parse_config
    from hilctl.experiments.simulate import nominal_plan

    full = nominal_plan(parse_config({}))
    paper = nominal_plan(parse_config({"plan": {"force_fraction": 0.7}}))
    assert abs(full.force_n) == pytest.approx(4.0)
    assert abs(paper.force_n) <= 2.8 + 1e-9 and paper.start_depth_mm < full.start_depth_mm
