#!/usr/bin/env python3
"""The share of a recorded lockstep insertion that the recording's own lines take, from a
py-spy profile of the run's process.

Each share is a ratio of samples within the same runs, which the host's speed moves much
less than it moves wall times (this VM: ±30 % from one run to the next in some hours, where
the recording costs ~5 %). What it counts, under ``simulate``:

- ``publish_cycles``: the per-cycle mark and the batches into the shared file;
- ``LockstepBus.send`` tap lines: each CAN frame taken as it is sent;
- ``on_fbg`` tap lines: each FBG frame handed to the recording;
- ``Recorder.add`` shared lines: the row's count published.

What it cannot count: the recorder process's work on the other core, and what the
recording's memory does to the rest of the run's code (caches). ``hilctl bench lockstep
--recording`` measures all of it, in wall time.

Needs py-spy (``pip install py-spy``; it reads the child's memory: root, or ptrace allowed).

Usage: python tools/recording_share.py [--runs 8] [--rate 250] [--batch-cycles N]
"""

from __future__ import annotations

import argparse
import collections
import inspect
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: The child: recorded insertions as the bench runs them, after one warm-up run.
CHILD = """
import pathlib, sys, tempfile
import hilctl.recording as recording
if sys.argv[2]:
    recording.LOCKSTEP_BATCH_CYCLES = int(sys.argv[2])
from hilctl.config import HilctlConfig
from hilctl.devtools.bench import _recorded_run
from hilctl.experiments.simulate import nominal_plan
cfg = HilctlConfig(); plan = nominal_plan(cfg)
tmp = pathlib.Path(tempfile.mkdtemp())
for seed in range(int(sys.argv[1])):
    _recorded_run(cfg, "rl-apid", seed, plan, tmp / f"r{seed}")
recording.recorder().close()
"""


def _lines(function: object, first: str, last: str) -> range:
    """The line numbers of ``function``'s source from the line holding ``first`` to the
    one holding ``last``, as the profile names them."""
    source, start = inspect.getsourcelines(function)  # type: ignore[arg-type]
    at = next(k for k, text in enumerate(source) if first in text)
    to = next(k for k, text in enumerate(source) if last in text and k >= at)
    return range(start + at, start + to + 1)


def _recording_lines() -> dict[str, tuple[str, str, range]]:
    """A sample whose innermost frame is on these lines of these functions is the
    recording's: (the profile's function name, its file's name, the lines)."""
    from hilctl.control.loop import ControlLoop
    from hilctl.control.recorder import Recorder
    from hilctl.io.lockstep_bus import LockstepBus

    return {
        "LockstepBus.send tap lines": (
            "LockstepBus.send", "lockstep_bus.py",
            _lines(LockstepBus.send, "tap = self.tap", "tap.lens.append"),
        ),
        "on_fbg tap lines": (
            "ControlLoop.on_fbg", "loop.py",
            _lines(ControlLoop.on_fbg, "if self.fbg_tap is not None", "self.fbg_tap(frame)"),
        ),
        "Recorder.add shared lines": (
            "Recorder.add", "recorder.py",
            _lines(Recorder.add, "if self.shared is not None", "publish_cycles"),
        ),
    }  # fmt: skip


def _part(frames: list[str], lines: dict[str, tuple[str, str, range]]) -> str | None:
    if any("Recording.publish_cycles" in f for f in frames):
        return "publish_cycles"
    leaf = frames[-1]
    for name, (function, file, numbers) in lines.items():
        if leaf.startswith(function + " ") and any(f"{file}:{n})" in leaf for n in numbers):
            return name
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--rate", type=int, default=250, help="py-spy's samples per second")
    ap.add_argument(
        "--batch-cycles", type=int, default=0, help="LOCKSTEP_BATCH_CYCLES (default: as is)"
    )
    args = ap.parse_args()
    spy = shutil.which("py-spy")
    if spy is None:
        sys.exit("recording_share: py-spy is not installed (pip install py-spy)")
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "profile.txt"
        batch = [str(args.batch_cycles) if args.batch_cycles else ""]
        cmd = [spy, "record", "-r", str(args.rate), "-f", "raw", "-o", str(raw), "--"]
        cmd += [sys.executable, "-c", CHILD, str(args.runs), *batch]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0 or not raw.exists():
            sys.exit(f"recording_share: py-spy failed: {done.stderr.strip()[-300:]}")
        lines = raw.read_text(encoding="utf-8").splitlines()
    recording_lines = _recording_lines()
    in_run, parts = 0, collections.Counter[str]()
    for line in lines:
        stack, count = line.rsplit(" ", 1)
        if "simulate (hilctl/experiments/simulate.py" not in stack:
            continue
        in_run += int(count)
        if (part := _part(stack.split(";"), recording_lines)) is not None:
            parts[part] += int(count)
    if not in_run:
        sys.exit("recording_share: no sample inside simulate")
    print(f"{in_run} samples inside simulate ({args.runs} recorded runs)")
    for name, count in parts.most_common():
        print(f"{100 * count / in_run:6.2f} %  {name}")
    print(f"{100 * sum(parts.values()) / in_run:6.2f} %  the recording's lines in all")


if __name__ == "__main__":
    main()
