"""A warmed worker process that runs lockstep insertions on one revision of hilctl's source,
one per request: what ``hilctl bench lockstep --against REV`` pairs with a worker on this
tree, so that both run in the same minutes of a machine whose speed moves.

The other revision is ``git archive``'d from the checkout this hilctl runs from into a
temporary directory (no worktree left behind if the bench is killed), and imported from
there (``PYTHONPATH``) with this interpreter and its packages. It compiles its own numba
kernels on its first run, before the timing.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from hilctl.errors import HilctlError

#: The source checkout this hilctl runs from.
ROOT = Path(__file__).resolve().parents[2]

#: The worker: warm (JIT caches, imports, one insertion), then one insertion per seed read,
#: answered with its wall time. Only the API every revision has (simulate, nominal_plan).
SCRIPT = """
import json, sys
from hilctl.experiments.simulate import nominal_plan, simulate
controller, path = sys.argv[1], sys.argv[2]
if path:
    from firmware_sim.config import load_scenario
    cfg = load_scenario(path)[0]
else:
    from hilctl.config import HilctlConfig
    cfg = HilctlConfig()
plan = nominal_plan(cfg)
simulate(cfg, controller, seed=0, plan=plan)
print("ready", flush=True)
for line in sys.stdin:
    print(json.dumps(simulate(cfg, controller, seed=int(line), plan=plan)["wall_s"]), flush=True)
"""


class Worker:
    """One worker process; a context manager that ends it (and removes its source)."""

    def __init__(self, root: Path, revision: str, controller: str, config: str | None,
                 scratch: tempfile.TemporaryDirectory[str] | None = None) -> None:  # fmt: skip
        self.root, self.revision, self._scratch = root, revision, scratch
        env = dict(os.environ, PYTHONPATH=str(root))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SCRIPT, controller, os.path.abspath(config) if config else ""],
            cwd=root, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            self.close()
            raise HilctlError(f"bench: the worker on {revision} did not start")

    @classmethod
    def on_this_tree(cls, controller: str, config: str | None) -> Worker:
        return cls(ROOT, "this tree", controller, config)

    @classmethod
    def on_revision(cls, rev: str, controller: str, config: str | None) -> Worker:
        """A worker on ``rev`` of the checkout; HilctlError (one line) if there is no
        checkout or no such revision."""
        if not (ROOT / ".git").exists():
            raise HilctlError("bench --against: hilctl does not run from a git checkout")
        found = _git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
        if found.returncode != 0:
            raise HilctlError(f"bench --against: {rev!r} is not a revision of {ROOT}")
        commit = found.stdout.decode().strip()
        scratch = tempfile.TemporaryDirectory(prefix="hilctl-against-")
        archive = _git("archive", "--format=tar", commit)
        if archive.returncode != 0:
            scratch.cleanup()
            raise HilctlError(f"bench --against: git archive {rev}: {archive.stderr.decode()}")
        with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
            tar.extractall(scratch.name, filter="data")
        return cls(Path(scratch.name), commit[:12], controller, config, scratch)

    def run(self, seed: int) -> float:
        """One insertion of ``seed``; its wall time (s)."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{seed}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise HilctlError(f"bench: the worker on {self.revision} ended")
        return float(json.loads(line))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()
        if self._scratch is not None:
            self._scratch.cleanup()
            self._scratch = None

    def __enter__(self) -> Worker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _git(*args: str) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, timeout=120)
