"""A full disk (issue: days on the lab PC), on a real 3 MB tmpfs as the output directory:
a run stops safely with the reason "disk full" before anything it writes fails, the session
ends there with one line, every run's meta.json and INCOMPLETE say why, the recording is
closed whole (the seeking MCAP reader opens it), and no run starts on a disk without room.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hilctl.cli import main
from hilctl.devtools import labfaults


@contextlib.contextmanager
def small_disk(where: Path, size_mb: float) -> Iterator[Path]:
    """A tmpfs of ``size_mb`` at ``where`` for the block; skipped where none can be mounted
    (it needs root)."""
    with contextlib.ExitStack() as stack:
        try:  # only the mount may skip: a RuntimeError of the test's own is its failure
            disk = stack.enter_context(labfaults.small_disk(where, size_mb))
        except RuntimeError as err:
            pytest.skip(str(err))
        yield disk


def _session(tmp_path: Path, reps: int = 2) -> Path:
    (tmp_path / "scenario.toml").write_text(
        "[insertion]\ndepth_mm = 40.0\n[seeds]\ndepths_mm = [20.0, 40.0]\n"
        "[plan]\nforce_stop_depth_mm = 30.0\n"
        "[output]\nmin_free_mb = 1.5\nreserve_mb = 0.6\n",
        encoding="utf-8",
    )
    path = tmp_path / "session.toml"
    path.write_text(
        f'[session]\nname = "full"\nconfig = "scenario.toml"\nrepetitions = {reps}\n'
        '[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    return path


def test_a_disk_that_fills_mid_run_stops_it_safely_and_keeps_what_it_wrote(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with small_disk(tmp_path / "disk", 3) as out:
        rc = main(["session", "run", str(_session(tmp_path)), "--out", str(out), "--jobs", "1"])
        err = capsys.readouterr().err.splitlines()  # the progress lines, then the error
        assert rc == 1 and err[-1].startswith("hilctl: error: the session ended at "), err
        assert "disk full" in err[-1] and not any("Traceback" in line for line in err)
        (root,) = out.iterdir()
        runs = sorted(p for p in root.iterdir() if p.is_dir())
        assert [p.name for p in runs] == ["rl-apid-01"]  # no run started after it
        run = runs[0]
        meta = json.loads((run / "meta.json").read_text(encoding="utf-8"))
        assert meta["result"]["state"] == "safe_stop" and meta["complete"] is False
        assert meta["result"]["stop_reason"].startswith("disk full"), meta["result"]
        assert 0 < meta["rows"] < 8000  # stopped mid-insertion, every row kept
        assert "disk full" in (run / "INCOMPLETE").read_text(encoding="utf-8")
        assert len((run / "cycles.csv").read_text().splitlines()) == meta["rows"] + 1
        with (run / "run.mcap").open("rb") as f:  # whole: its summary is there
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count > 0
        assert not (root / ".reserve").exists()  # given up for the run's last files


def test_no_run_starts_on_a_disk_without_room(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with small_disk(tmp_path / "disk", 1) as out:
        rc = main(["session", "run", str(_session(tmp_path)), "--out", str(out)])
        err = capsys.readouterr().err.splitlines()
        assert rc == 1 and err[-1].startswith("hilctl: error: disk full: "), err
        assert "under output.min_free_mb = 1.5 MB" in err[-1]
        (root,) = out.iterdir()
        assert not [p for p in root.iterdir() if p.is_dir()]  # no run directory made


def test_a_recorder_behind_the_run_when_the_disk_fills_writes_the_rest_at_its_end(
    tmp_path: Path,
) -> None:
    """The recorder runs at the lowest priority and may be seconds behind the run when the
    disk fills. It then holds its writes (the run's columns keep everything) and, at the
    run's end, once the session gave up its reserve, writes the rest and closes the file
    whole: the recording reaches the stop, not where the recorder happened to be."""
    import os
    import signal

    from hilctl.config import HilctlConfig
    from hilctl.experiments.simulate import nominal_plan, run_lockstep, with_overrides
    from hilctl.recording import RecorderProcess, Recording, topics

    cfg = with_overrides(HilctlConfig(), insertion={"depth_mm": 4.0},
                         output={"min_free_mb": 6.0, "reserve_mb": 2.0})  # fmt: skip
    plan = nominal_plan(cfg)
    with small_disk(tmp_path / "disk", 24) as disk, RecorderProcess() as process:
        rec = Recording.start(process, disk, cfg, plan, {"seed": "1"}, lockstep=True)
        assert process.sync(), process.error
        os.kill(process.proc.pid, signal.SIGSTOP)  # behind the run: it wrote nothing yet
        try:
            out = run_lockstep(cfg, "rl-apid", seed=1, plan=plan, observer=rec).figures
            filler = disk / "filler"  # the disk fills: 2 MB left, under the recorder's 3 MB
            st = os.statvfs(disk)
            with filler.open("wb") as f:
                os.posix_fallocate(f.fileno(), 0, st.f_bavail * st.f_frsize - 2_000_000)
        finally:
            os.kill(process.proc.pid, signal.SIGCONT)
        assert process.sync(), process.error  # it looked, and held: nothing written
        assert process.failure(rec.run) == ""
        closed = rec.close()  # 2 MB free: enough for the rest and the summary
        assert closed["complete"], closed
        with (disk / "run.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[i].topic: n
                  for i, n in summary.statistics.channel_message_counts.items()}  # fmt: skip
        assert counts[topics.CYCLE] == out["cycles"] > 0
