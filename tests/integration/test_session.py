"""Experiment sessions: recording, report, bad session files, SIGTERM mid-run."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hilctl.cli import main
from hilctl.io.protocol import Codec

ROOT = Path(__file__).resolve().parents[2]


def _scenario(tmp_path: Path, depth_mm: float, speed_mm_s: float = 5.0) -> Path:
    """The nominal scenario cut short: overrides, the rest the defaults."""
    seeds = [depth_mm / 2, depth_mm]
    text = (
        f"[insertion]\ndepth_mm = {depth_mm}\nspeed_mm_s = {speed_mm_s}\n"
        f"[seeds]\ndepths_mm = {seeds}\n[plan]\nforce_stop_depth_mm = {depth_mm - 2}\n"
    )
    path = tmp_path / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _session(
    tmp_path: Path,
    depth_mm: float = 10.0,
    reps: int = 2,
    extra: str = "",
    speed_mm_s: float = 5.0,
) -> Path:
    scenario = _scenario(tmp_path, depth_mm, speed_mm_s)
    path = tmp_path / "session.toml"
    path.write_text(
        f'[session]\nname = "test run"\nconfig = "{scenario.name}"\nrepetitions = {reps}\n'
        '[[groups]]\nname = "No correction"\ncontroller = "none"\n'
        f'[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n{extra}',
        encoding="utf-8",
    )
    return path


def test_session_records_every_run_and_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["session", "run", str(_session(tmp_path)), "--out", str(tmp_path / "out")]) == 0
    (root,) = (tmp_path / "out").iterdir()
    assert root.name.startswith("test-run-")
    runs = sorted(p for p in root.iterdir() if p.is_dir())
    assert [p.name for p in runs] == [
        "no-correction-01",
        "no-correction-02",
        "rl-apid-01",
        "rl-apid-02",
    ]
    for run in runs:
        assert not (run / "INCOMPLETE").exists()
        meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
        assert meta["complete"] and meta["hilctl_version"] and meta["git_revision"]
        data = np.genfromtxt(run / "cycles.csv", delimiter=",", names=True)
        assert data.size == meta["rows"] == 2000
        assert {
            "time_s",
            "depth_mm",
            "tip_estimate_mm",
            "tip_true_mm",
            "f_star_n",
            "force_measured_n",
            "command_mm",
            "k_i",
        } <= set(data.dtype.names or ())
        frames = list(can.ASCReader(str(run / "can.asc")))
        assert len(frames) > 4 * 2000
        cfg = json.loads((run / "config.json").read_text(encoding="utf-8"))
        assert cfg["insertion"]["depth_mm"] == 10.0
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    assert summary["complete_runs"] == 4
    rl = summary["groups"]["RL-APID"]
    assert len(rl["seed_error_mm_by_depth"]) == 2 and rl["reduction_vs_none_pct_mean"] > 50
    # The path RMS of a group: the mean of its runs' (each the RMS of its recorded track).
    tracks = []
    for run in sorted(root.glob("rl-apid-*")):
        c = np.genfromtxt(run / "cycles.csv", delimiter=",", names=True)
        tracks.append(float(np.sqrt(np.mean(c["tip_true_mm"] ** 2))))
    assert rl["tip_path_rms_mm_mean"] == pytest.approx(np.mean(tracks), rel=1e-4)
    assert "path RMS (mm)" in (root / "report.md").read_text(encoding="utf-8")
    report = (root / "report.md").read_text(encoding="utf-8")
    assert "cf. paper Table 2" in report and "fig14_tip_trajectories.png" in report
    for fig in (
        "fig14_tip_trajectories.png",
        "fig15_force.png",
        "fig16_tracking_error.png",
        "fig17_gains.png",
    ):
        assert (root / fig).stat().st_size > 10_000
    assert main(["report", str(root)]) == 0  # the report can be made again from the data


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            '[[groups]]\nname = "X"\ncontroler = "pid"\n',
            "groups[2].controler: unknown key (did you mean 'controller'?)",
        ),
        ('[[groups]]\nname = "X"\ncontroller = "pdi"\n', "groups[2].controller: Input should be"),
        ("[bogus]\n", "bogus: unknown key"),
    ],
)
def test_bad_session_file_names_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: str, message: str
) -> None:
    path = _session(tmp_path, extra=extra)
    assert main(["session", "run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [1, 2])
def test_sigterm_mid_run_leaves_a_marked_incomplete_recording_and_a_disabled_drive(
    tmp_path: Path, jobs: int
) -> None:
    # 60 mm at 2 mm/s: 30 000 cycles, several seconds even for the uncorrected run.
    path = _session(tmp_path, depth_mm=60.0, reps=1, speed_mm_s=2.0)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hilctl", "session", "run", str(path), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--jobs", str(jobs)],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    line = proc.stderr.readline()  # "[0/2] ...": the first run (or two) has started
    assert line.startswith("[0/2]"), line
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    (root,) = out.iterdir()
    run = root / "no-correction-01"
    assert "interrupted" in (run / "INCOMPLETE").read_text(encoding="utf-8")
    meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
    assert not meta["complete"] and 500 < meta["rows"] < 30_000
    data = np.genfromtxt(run / "cycles.csv", delimiter=",", names=True)
    assert data.size == meta["rows"]  # everything recorded up to the stop is on disk
    codec = Codec.load()
    commands = [f for f in can.ASCReader(str(run / "can.asc")) if f.arbitration_id == 0x100]
    last = codec.message("DriveCommand").decode(bytes(commands[-1].data))
    assert last["Enable"] == 0 and last["SetpointMm"] == 0.0  # the drive was disabled
    if jobs == 1:
        assert not (root / "rl-apid-01").exists()  # the session ended there
    else:  # both runs were under way: both stopped safely and are marked
        other = root / "rl-apid-01"
        assert "interrupted" in (other / "INCOMPLETE").read_text(encoding="utf-8")
        assert (other / "cycles.csv").exists()
    assert (root / "report.md").exists()


def test_unwritable_output_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory", encoding="utf-8")
    assert main(["session", "run", str(_session(tmp_path)), "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot create the session directory" in err


def test_a_realtime_session_is_for_the_daemon(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _session(tmp_path, extra="")
    path.write_text(
        path.read_text(encoding="utf-8").replace("[session]\n", '[session]\nclock = "realtime"\n'),
        encoding="utf-8",
    )
    assert main(["session", "run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "session.clock" in err and "session submit" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("rows", [0, 1, 3])
def test_the_report_reads_cycles_csv_as_genfromtxt_does(tmp_path: Path, rows: int) -> None:
    from hilctl.control.recorder import COLUMNS
    from hilctl.experiments.report import read_cycles

    data = np.arange(rows * len(COLUMNS), dtype=float).reshape(rows, len(COLUMNS)) / 7.0
    if rows:
        data[0, 3] = np.nan  # the truth where there is none
    path = tmp_path / "cycles.csv"
    np.savetxt(path, data, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.9g")
    got = read_cycles(path)
    assert got.dtype.names == tuple(COLUMNS) and got.shape == (rows,)
    if rows > 1:  # genfromtxt gives a 0-d array for one row, nothing usable for none
        expected = np.genfromtxt(path, delimiter=",", names=True)
        for name in COLUMNS:
            np.testing.assert_array_equal(got[name], expected[name])
    for i, name in enumerate(COLUMNS):
        np.testing.assert_allclose(got[name], data[:, i], rtol=1e-8)


def test_a_cycles_csv_cut_short_or_not_one_is_read_or_refused_in_one_line(
    tmp_path: Path,
) -> None:
    from hilctl.control.recorder import COLUMNS
    from hilctl.errors import HilctlError
    from hilctl.experiments.report import read_cycles

    header, row = ",".join(COLUMNS), ",".join(["1.5"] * len(COLUMNS))
    path = tmp_path / "cycles.csv"
    path.write_text(f"{header}\n{row}\n{row}\n1.5,2.5,3", encoding="utf-8")  # killed mid-row
    assert read_cycles(path).shape == (2,)
    for text, what in [
        ("garbage,x\n1,2\n", "its header lacks time_s"),
        (f"{header}\n{row.replace('1.5', 'x', 1)}\n{row}\n", "could not convert"),
        (f"{header}\n1.5,2.5\n{row}\n", "not a cycles.csv"),
    ]:
        path.write_text(text, encoding="utf-8")
        with pytest.raises(HilctlError, match=what) as info:
            read_cycles(path)
        assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_a_report_with_no_complete_run_names_each_groups_controller(tmp_path: Path) -> None:
    """Every run of the session stopped on a fault: the tables still say which controller
    each group had (not "None"), and the figures are left out."""
    from hilctl.experiments.report import write_report

    for group, controller in (("PID", "pid"), ("RL-APID", "rl-apid")):
        run = tmp_path / f"{controller}-01"
        run.mkdir()
        meta = {"group": group, "controller": controller, "repetition": 1, "complete": False,
                "result": {"state": "safe_stop", "stop_reason": "no drive status"}}  # fmt: skip
        (run / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
        (run / "INCOMPLETE").write_text("no drive status\n", encoding="utf-8")
    report = write_report(tmp_path).read_text(encoding="utf-8")
    summary = json.loads((tmp_path / "summary.json").read_text(encoding="utf-8"))
    assert summary["complete_runs"] == 0
    assert [g["controller"] for g in summary["groups"].values()] == ["pid", "rl-apid"]
    assert "None" not in report and "| PID | pid | 0 |" in report
