"""``hilctl study run`` (issue 17): a Monte-Carlo study on Dask. A small study on the
in-process cluster, the same through a real ``dask scheduler`` and two ``dask worker``
processes, resume after SIGINT, bad study files, and one patient re-run alone."""

from __future__ import annotations

import csv
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hilctl.cli import main
from hilctl.errors import ConfigError
from hilctl.experiments.study import draw_patient, load_study, patient_seed

pytestmark = pytest.mark.slow

SCENARIO = (
    "[insertion]\ndepth_mm = 8.0\n[seeds]\ndepths_mm = [4.0, 8.0]\n"
    "[plan]\nforce_stop_depth_mm = 6.0\n"
)
STUDY = """[study]
name = "small"
scenario = "short.toml"
patients = {patients}
seed = 3

[[arms]]
name = "replan, RL-APID"
strategy = "replan"
controller = "rl-apid"

[[arms]]
name = "paper, PID"
strategy = "paper"
controller = "pid"

[[arms]]
name = "paper, PID, headroom"
strategy = "paper"
controller = "pid"
overrides = {{ "plan.force_fraction" = 0.7 }}

[distributions]
"plant.stiffness_n_per_mm2" = {{ kind = "uniform", low = 0.025, high = 0.075 }}
"plant.cutting_force_n" = {{ kind = "normal", mean = 0.3, sd = 0.06, low = 0.1, high = 0.6 }}
"plant.stiffening_mm" = {{ kind = "lognormal", median = 3.0, sigma = 0.5 }}
"plant.fbg_position_error_sd_mm" = {{ kind = "choice", values = [0.0, 0.5] }}
"""


def _study(tmp: Path, patients: int = 4) -> Path:
    (tmp / "short.toml").write_text(SCENARIO, encoding="utf-8")
    path = tmp / "study.toml"
    path.write_text(STUDY.format(patients=patients), encoding="utf-8")
    return path


def _results(root: Path) -> list[dict[str, str]]:
    with (root / "results.csv").open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The small study on the in-process local cluster: (study file, its directory)."""
    tmp = tmp_path_factory.mktemp("study")
    path = _study(tmp)
    assert main(["study", "run", str(path), "--out", str(tmp / "out"), "--workers", "2"]) == 0
    (root,) = (tmp / "out").iterdir()
    return path, root


def test_a_small_study_on_the_local_cluster_writes_every_output(local: tuple[Path, Path]) -> None:
    path, root = local
    rows = _results(root)
    assert len(rows) == 4 * 4  # patients × (none + 3 arms)
    assert [r["arm"] for r in rows[:4]] == [
        "none",
        "replan, RL-APID",
        "paper, PID",
        "paper, PID, headroom",
    ]
    assert {"plant.stiffness_n_per_mm2", "reduction_pct", "final_tip_none_mm"} <= rows[0].keys()
    study = load_study(path)
    for r in rows:
        drawn = draw_patient(study, int(r["patient"]))
        assert float(r["plant.stiffness_n_per_mm2"]) == pytest.approx(
            drawn["plant.stiffness_n_per_mm2"]
        )
        assert r["state"] == "done"
        none = float(r["final_tip_none_mm"])
        red = 100 * (1 - abs(float(r["final_tip_mm"])) / abs(none))
        assert float(r["reduction_pct"]) == pytest.approx(red)
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    assert summary["patients"] == 4 and summary["workers"] == 2
    assert summary["patient_runs_per_min"] > 0
    arm = summary["arms"][0]
    for key in (
        "name",
        "strategy",
        "controller",
        "runs_complete",
        "reduction_pct_p5",
        "reduction_pct_p50",
        "fraction_reduction_ge_90",
        "seed_error_mean_mm_p50",
        "seed_error_mean_mm_p95",
        "fraction_seed_error_le_1",
        "path_rms_mm_p50",
        "path_rms_mm_p95",
    ):
        assert key in arm
    # How much the reference swings: per run, and its median per arm.
    tv = [float(r["force_reference_tv_n"]) for r in rows if r["arm"] == arm["name"]]
    assert all(t > 0 for t in tv) and arm["force_reference_tv_n_p50"] == pytest.approx(
        float(np.median(tv))
    )
    assert arm["runs_complete"] == 4
    assert sorted(p.name for p in (root / "patients").iterdir()) == [
        f"{i:04d}.toml" for i in range(4)
    ]
    report = (root / "report.md").read_text(encoding="utf-8")
    assert "worst patients" in report and "hilctl simulate patients/0" in report
    assert (root / "cdf.png").stat().st_size > 10_000 and (root / "scatter.png").exists()


def test_an_arm_sets_its_own_keys_for_every_patient(local: tuple[Path, Path]) -> None:
    _, root = local
    rows = _results(root)
    plain = {r["patient"]: r["final_tip_mm"] for r in rows if r["arm"] == "paper, PID"}
    headroom = {r["patient"]: r["final_tip_mm"] for r in rows if r["arm"] == "paper, PID, headroom"}
    assert plain.keys() == headroom.keys() and plain != headroom  # the plan at 0.7 F_max
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    assert summary["arms"][2]["overrides"] == {"plan.force_fraction": 0.7}
    report = (root / "report.md").read_text(encoding="utf-8")
    assert "with plan.force_fraction = 0.7 in the file" in report


def test_an_override_of_no_key_is_one_line(tmp_path: Path) -> None:
    path = _study(tmp_path)
    text = path.read_text(encoding="utf-8").replace(
        '"plan.force_fraction" = 0.7', '"plan.force_fractoin" = 0.7'
    )
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=r'overrides."plan.force_fractoin": not a key'):
        load_study(path)


def test_the_study_carries_each_patients_oracle(local: tuple[Path, Path]) -> None:
    path, root = local
    rows = _results(root)
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    for r in rows:
        red, best = float(r["reduction_pct"]), float(r["reduction_oracle_pct"])
        assert float(r["efficiency_pct"]) == pytest.approx(100 * red / best)
        gap = abs(float(r["final_tip_mm"])) - abs(float(r["final_tip_oracle_mm"]))
        assert float(r["gap_to_oracle_mm"]) == pytest.approx(gap)
        # The limit is a limit: no run of the loop lands closer than its patient's oracle.
        assert gap >= -0.01
    for arm in summary["arms"]:
        rs = [r for r in rows if r["arm"] == arm["name"]]
        eff = [float(r["efficiency_pct"]) for r in rs]
        assert arm["efficiency_pct_p50"] == pytest.approx(float(np.median(eff)))
        within = np.mean([float(r["gap_to_oracle_mm"]) <= 0.1 for r in rs])
        assert arm["fraction_within_0p1mm_of_oracle"] == pytest.approx(within)
        assert arm["efficiency_pct_p5"] <= arm["efficiency_pct_p50"]
    reach = [float(r["reduction_oracle_pct"]) >= 90 for r in rows if r["arm"] == "none"]
    assert summary["fraction_90pct_reachable"] == pytest.approx(np.mean(reach))
    report = (root / "report.md").read_text(encoding="utf-8")
    assert "physical limit" in report and "hilctl oracle patients/0" in report
    assert (root / "efficiency.png").stat().st_size > 10_000
    # A patient's oracle alone, by the report's command, is its row's.
    seed = patient_seed(load_study(path).file.study.seed, 1)
    out = subprocess.run(
        [sys.executable, "-m", "hilctl", "oracle", str(root / "patients" / "0001.toml"),
         "--seed", str(seed), "--json"],
        capture_output=True, text=True, check=True, timeout=300,
    )  # fmt: skip
    alone = json.loads(out.stdout)["final_tip_oracle_mm"]
    assert float(next(r for r in rows if r["patient"] == "1")["final_tip_oracle_mm"]) == alone


def test_one_patient_rerun_alone_with_simulate_reproduces_its_row(
    local: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    _, root = local
    row = next(r for r in _results(root) if r["patient"] == "2" and r["arm"] == "paper, PID")
    seed = patient_seed(3, 2)
    args = ["simulate", str(root / "patients" / "0002.toml"), "--strategy", "paper"]
    assert main([*args, "--controller", "pid", "--seed", str(seed), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tip_deflection_final_mm"] == float(row["final_tip_mm"])
    assert out["tip_path_rms_mm"] == float(row["path_rms_mm"])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def scheduler() -> Iterator[str]:
    """A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1."""
    dask = str(Path(sys.executable).parent / "dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    time.sleep(1.0)
    for _ in range(2):
        procs.append(
            subprocess.Popen(
                [dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--host", "127.0.0.1", "--no-dashboard"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )  # fmt: skip
    try:
        from dask.distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_the_same_study_through_a_real_scheduler_gives_identical_results(
    local: tuple[Path, Path], scheduler: str, tmp_path: Path
) -> None:
    path, root = local
    out = tmp_path / "out"
    assert main(["study", "run", str(path), "--out", str(out), "--scheduler", scheduler]) == 0
    (other,) = out.iterdir()
    assert _results(other) == _results(root)
    summary = json.loads((other / "summary.json").read_text(encoding="utf-8"))
    assert summary["workers"] == 2


def test_sigint_stops_cleanly_and_resume_gives_identical_results(
    local: tuple[Path, Path], tmp_path: Path
) -> None:
    path, root = local
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hilctl", "study", "run", str(path), "--out", str(out),
         "--workers", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    log = None
    while time.monotonic() < deadline:
        found = list(out.glob("*/runs.jsonl"))
        if found and len(found[0].read_text(encoding="utf-8").splitlines()) >= 3:
            log = found[0]
            break
        time.sleep(0.1)
    assert log is not None, "no run finished in time"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    partial = len(log.read_text(encoding="utf-8").splitlines())
    assert 3 <= partial < 12
    study_dir = log.parent
    assert main(["study", "run", str(path), "--resume", str(study_dir), "--workers", "1"]) == 0
    assert _results(study_dir) == _results(root)


@pytest.mark.parametrize(
    ("distributions", "says"),
    [
        ('"plant.stiffness_n_per_mm2" = { kind = "uniform", low = 0.07, high = 0.03 }',
         'distributions."plant.stiffness_n_per_mm2": low (0.07) must be below high (0.03)'),
        ('"plant.stifness_n_per_mm2" = { kind = "uniform", low = 0.03, high = 0.07 }',
         'distributions."plant.stifness_n_per_mm2": not a key of the scenario'),
        ('"plant.cutting_force_n" = { kind = "gauss", mean = 0.3, sd = 0.1 }',
         'distributions."plant.cutting_force_n"'),
        ('"plant.stiffness_n_per_mm2" = { kind = "normal", mean = 0.05, sd = -1.0 }',
         'distributions."plant.stiffness_n_per_mm2".sd'),
        ('"plant.stiffness_n_per_mm2" = { kind = "uniform", low = -0.01, high = 0.07 }',
         'distributions."plant.stiffness_n_per_mm2": -0.01 gives: Input should be greater than 0'),
        ('"plant.fbg_position_error_sd_mm" = { kind = "choice", values = [] }',
         'distributions."plant.fbg_position_error_sd_mm".values'),
    ],
)  # fmt: skip
def test_a_bad_distribution_is_one_line_naming_its_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], distributions: str, says: str
) -> None:
    (tmp_path / "short.toml").write_text(SCENARIO, encoding="utf-8")
    path = tmp_path / "bad.toml"
    path.write_text(
        '[study]\nname = "bad"\nscenario = "short.toml"\npatients = 2\n'
        '[[arms]]\nname = "a"\n[distributions]\n' + distributions + "\n",
        encoding="utf-8",
    )
    assert main(["study", "run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"hilctl: error: {path}: "), err
    assert says in err, err
    assert not (tmp_path / "out").exists()  # nothing started


def test_the_parameters_that_matter_are_ranked_by_their_correlation(
    local: tuple[Path, Path],
) -> None:
    from hilctl.experiments.study.report import parameters_that_matter

    path, _ = local
    study = load_study(path)
    table = [
        {"arm": "a", "plant.stiffness_n_per_mm2": k, "plant.cutting_force_n": c,
         "reduction_pct": 100.0 - 1000.0 * k}
        for k, c in ((0.03, 0.3), (0.05, 0.1), (0.07, 0.2), (0.04, 0.5))
    ]  # fmt: skip
    ranked = parameters_that_matter(study, table, "a")
    assert ranked[0] == ("plant.stiffness_n_per_mm2", pytest.approx(-1.0))
    assert [k for k, _ in ranked] == ["plant.stiffness_n_per_mm2", "plant.cutting_force_n"]


def test_an_unreachable_scheduler_is_one_line_and_starts_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _study(tmp_path, patients=1)
    address = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    out = tmp_path / "out"
    t0 = time.monotonic()
    assert main(["study", "run", str(path), "--out", str(out), "--scheduler", address]) == 2
    assert time.monotonic() - t0 < 60  # no wait without end
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot reach the dask scheduler" in err, err
    assert not out.exists()


def test_a_run_is_lockstep_in_process_whatever_the_scenarios_bus(local: tuple[Path, Path]) -> None:
    """A study drawn from a daemon's scenario (udp_multicast) still runs each patient in
    this worker's process, on a virtual bus."""
    from hilctl.experiments.study import patient_scenario, run_one

    path, _ = local
    scenario = patient_scenario(load_study(path), 0)
    scenario["can"] = {**scenario["can"], "interface": "udp_multicast"}
    row = run_one(scenario, "replan", "pid", patient_seed(3, 0))
    assert row["state"] == "done" and np.isfinite(row["final_tip_mm"])


def test_at_a_terminal_a_progress_bar_shows_patients_per_minute(tmp_path: Path) -> None:
    import os
    import pty

    path = _study(tmp_path, patients=2)
    leader, follower = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "hilctl", "study", "run", str(path), "--out",
         str(tmp_path / "out"), "--workers", "1"],
        stdin=follower, stdout=follower, stderr=follower, close_fds=True,
        env={**os.environ, "COLUMNS": "160", "TERM": "xterm"},
    )  # fmt: skip
    os.close(follower)
    seen = b""
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    assert proc.wait(timeout=120) == 0
    os.close(leader)
    text = seen.decode("utf-8", "replace")
    assert "patients/min" in text and "patients" in text, text[-2000:]
    assert "study written to" in text
