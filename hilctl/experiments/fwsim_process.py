"""``python -m firmware_sim`` as a child process: the one way hilctl starts it (``simulate``
over udp_multicast or socketcan, ``bench realtime``, the fault suite).

::

    with FirmwareSim(cfg, clock="realtime") as sim:   # ready once the block runs
        ...
    sim.report                                          # its exit report (one JSON line)
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hilctl.config import HilctlConfig
from hilctl.errors import DeviceLostError

#: How long firmware_sim may take to start (s). On an emulated machine (tools/vcan-vm sets
#: HILCTL_TIMEOUT_SCALE=20) it is scaled, as is ``simulate``'s Sync answer time.
TIMEOUT_SCALE = float(os.environ.get("HILCTL_TIMEOUT_SCALE", "1") or 1)
PROCESS_START_S = 60.0 * TIMEOUT_SCALE


def wait_ready(proc: Any, timeout_s: float) -> None:
    """Wait for firmware_sim's "ready" line on stderr; DeviceLostError (one line for the user)
    if it exits or is late."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                text = proc.stderr.read().strip().splitlines()
                raise DeviceLostError(
                    f"firmware_sim exited: {text[-1] if text else f'status {proc.returncode}'}"
                )
            if sel.select(timeout=0.2):
                line = proc.stderr.readline()
                if "firmware_sim ready" in line:
                    return
        raise DeviceLostError(f"firmware_sim did not start within {timeout_s:g} s")
    finally:
        sel.close()


class FirmwareSim:
    """firmware_sim for ``cfg`` (written to a temporary file), started on ``__enter__`` and
    waited for; stopped with SIGTERM (SIGKILL after 30 s) on ``__exit__``, which leaves its
    exit report in :attr:`report` ({} if it printed none, e.g. after :meth:`kill`)."""

    def __init__(self, cfg: HilctlConfig, clock: str = "lockstep", seed: int = 0) -> None:
        self.cfg, self.clock, self.seed = cfg, clock, seed
        self.report: dict[str, Any] = {}
        self.proc: subprocess.Popen[str] | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def __enter__(self) -> FirmwareSim:
        self._tmp = tempfile.TemporaryDirectory()
        path = Path(self._tmp.name) / "resolved.json"
        path.write_text(self.cfg.model_dump_json(), encoding="utf-8")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim", "--config", str(path),
             "--seed", str(self.seed), "--clock", self.clock],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        try:
            wait_ready(self.proc, PROCESS_START_S)
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def kill(self) -> None:
        """SIGKILL now (a fault of the suite)."""
        os.kill(self.pid, signal.SIGKILL)

    def stop(self) -> dict[str, Any]:
        """SIGTERM, wait, and read the exit report; idempotent."""
        proc = self.proc
        if proc is not None and proc.returncode is None:
            if proc.poll() is None:
                proc.terminate()
            try:
                out, _ = proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
            lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
            self.report = json.loads(lines[-1]) if lines else {}
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        return self.report
