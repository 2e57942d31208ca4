"""The lab PC on one machine, for the tests and benches that use the service as a lab does:
``python -m firmware_sim --clock realtime`` and ``hilctl daemon``, separate processes over
udp_multicast (the ff11 group), FBG frames on firmware_sim's Hyperion stream, each with its
own UDP port, TCP port, control socket and output directory under ``work``.

::

    with Lab(work) as lab:                       # both up, the daemon idle
        reply = lab.submit(lab.session("demo"))
        status = lab.wait_session_end(reply)
    lab.sim_report                               # firmware_sim's exit report

Each process's output goes to a log file in ``work`` (a pipe nobody reads would stop a
process that logs for a night). The daemon runs at the config's real-time priority and
memory lock (``privileged``) or without either (the default: the tests run as anybody).
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hilctl.config import HilctlConfig
from hilctl.errors import HilctlError
from hilctl.service.control_socket import request, submit

#: The longest a process may take to come up, and a session of the lab's size to end.
START_S = 60.0


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def lab_config(
    work: Path,
    *,
    depth_mm: float = 4.0,
    speed_mm_s: float = 2.0,
    stall_tolerant: bool = True,
    privileged: bool = False,
    **sections: dict[str, Any],
) -> HilctlConfig:
    """The lab's config: a short insertion, its own ports, socket and out dir under ``work``.
    ``stall_tolerant``: the silence timeouts at 100–200 ms (both ends), so that a stall of
    this VM does not stop a run that a test needs to last. ``sections`` are merged in."""
    data = HilctlConfig().model_dump()
    data["insertion"].update(depth_mm=depth_mm, speed_mm_s=speed_mm_s)
    data["seeds"].update(depths_mm=[depth_mm / 2, depth_mm])
    data["plan"].update(force_stop_depth_mm=depth_mm * 0.75)
    data["can"].update(interface="udp_multicast", udp_port=random.randint(40000, 60000))
    data["demodulator"].update(kind="hyperion", host="127.0.0.1", tcp_port=free_tcp_port())
    data["daemon"].update(
        socket_path=str(work / "sock" / "hilctl.sock"),
        out_dir=str(work / "runs"),
        demodulator_retry_ms=100.0,
    )
    if not privileged:
        data["daemon"].update(realtime_priority=0, lock_memory=False)
    if stall_tolerant:
        data["loop"].update(fbg_silence_cycles=100, overrun_budget_ms=100.0)
        data["end_effector"].update(watchdog_ms=200.0)
        data["can"].update(status_timeout_ms=200.0)
    for name, values in sections.items():
        data[name].update(values)
    return HilctlConfig.model_validate(data)


class Lab:
    def __init__(
        self,
        work: str | Path,
        cfg: HilctlConfig | None = None,
        *,
        sim_cfg: HilctlConfig | None = None,
        sim_prefix: Sequence[str] = (),
    ) -> None:
        """``sim_cfg``: firmware_sim's own config (its ``[faults]``, its DBC), else ``cfg``;
        ``sim_prefix``: a command firmware_sim runs under (``chrt -f 60``)."""
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg or lab_config(self.work)
        self.cfg_path = self._write("daemon.json", self.cfg)
        self.sim_cfg_path = self._write("fwsim.json", sim_cfg or self.cfg)
        self.sim_prefix = list(sim_prefix)
        self.sock = self.cfg.daemon.socket_path
        self.sim: subprocess.Popen[str] | None = None
        self.daemon: subprocess.Popen[str] | None = None
        self.sim_report: dict[str, Any] = {}
        self._sims = 0

    def _write(self, name: str, cfg: HilctlConfig) -> Path:
        path = self.work / name
        path.write_text(cfg.model_dump_json(), encoding="utf-8")
        return path

    # ------------------------------------------------------------------ processes
    def __enter__(self) -> Lab:
        try:
            self.start_sim()
            self.start_daemon()
            self.wait_state("idle")
            # Ready as an operator sees it: the daemon knows who the end effector is (it may
            # have missed the boot frame, and asks every second).
            self.wait(self._end_effector_known, "the end effector's identity")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start_sim(self, sim_cfg: HilctlConfig | None = None) -> None:
        """firmware_sim (again, after :meth:`kill_sim`: a reboot), once it says it is ready."""
        if sim_cfg is not None:
            self.sim_cfg_path = self._write("fwsim.json", sim_cfg)
        self._sims += 1
        log = self.work / f"fwsim-{self._sims}.log"
        cmd = [*self.sim_prefix, sys.executable, "-m", "firmware_sim"]
        cmd += ["--config", str(self.sim_cfg_path), "--clock", "realtime"]
        with log.open("w", encoding="utf-8") as err:
            self.sim = subprocess.Popen(
                cmd, stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True
            )
        self.wait(lambda: "firmware_sim ready" in log.read_text(encoding="utf-8"), "firmware_sim")

    def kill_sim(self) -> float:
        """SIGKILL firmware_sim (the end effector loses power); CLOCK_MONOTONIC of the kill."""
        sim, self.sim = self.sim, None
        assert sim is not None
        os.kill(sim.pid, signal.SIGKILL)
        at = time.monotonic()
        sim.communicate(timeout=30)
        self.sim_report = {}
        return at

    def stop_sim(self) -> dict[str, Any]:
        """SIGTERM firmware_sim; its exit report (also in :attr:`sim_report`)."""
        sim, self.sim = self.sim, None
        if sim is None:
            return self.sim_report
        if sim.poll() is None:
            sim.terminate()
        try:
            out, _ = sim.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            sim.kill()
            out, _ = sim.communicate()
        lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
        self.sim_report = json.loads(lines[-1]) if lines else {}
        return self.sim_report

    def start_daemon(self) -> None:
        log = (self.work / "daemon.log").open("a", encoding="utf-8")
        with log:
            self.daemon = subprocess.Popen(
                [sys.executable, "-m", "hilctl", "daemon", "--config", str(self.cfg_path)],
                stdout=log, stderr=log, text=True, start_new_session=True,
            )  # fmt: skip

    def stop_daemon(self) -> int:
        """SIGTERM the daemon; its exit status."""
        daemon, self.daemon = self.daemon, None
        if daemon is None:
            return 0
        if daemon.poll() is None:
            daemon.terminate()
        try:
            return daemon.wait(timeout=60)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
            return -9

    def close(self) -> None:
        self.stop_daemon()
        self.stop_sim()

    def daemon_log(self) -> str:
        path = self.work / "daemon.log"
        return path.read_text(encoding="utf-8") if path.exists() else ""

    # ------------------------------------------------------------------ the socket
    def status(self) -> dict[str, Any]:
        return request(self.sock, {"cmd": "status"})

    def ask(self, cmd: str, **fields: Any) -> dict[str, Any]:
        return request(self.sock, {"cmd": cmd, **fields})

    def fault_reset(self) -> dict[str, Any]:
        """The operator's fault reset, and a wait until the daemon has sent it and the end
        effector says nothing is latched (the reply comes before the main thread sends)."""
        reply = self.ask("fault_reset")
        if reply.get("ok"):

            def clear() -> bool:
                ee = self.status()["end_effector"]
                return not ee["latched_faults"] and not ee["rebooted"]

            self.wait(clear, "the end effector's latches to clear", 10.0)
        return reply

    def submit(self, session: Path, out: Path | None = None) -> dict[str, Any]:
        return submit(self.sock, session, out)

    def session(
        self,
        name: str,
        *,
        repetitions: int = 1,
        clock: str = "realtime",
        controller: str = "rl-apid",
        cfg: HilctlConfig | None = None,
    ) -> Path:
        """A session file of ``repetitions`` runs of ``controller`` on ``cfg`` (the lab's)."""
        scenario = self._write(f"{name}-scenario.json", cfg) if cfg else self.cfg_path
        path = self.work / f"{name}.toml"
        path.write_text(
            f'[session]\nname = "{name}"\nconfig = "{scenario}"\n'
            f'repetitions = {repetitions}\nclock = "{clock}"\n'
            f'[[groups]]\nname = "{controller}"\ncontroller = "{controller}"\n',
            encoding="utf-8",
        )
        return path

    def wait(self, cond: Callable[[], object], what: str, timeout_s: float = START_S) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                if cond():
                    return
            except (OSError, ValueError, HilctlError):  # no socket yet, a half-written file
                pass
            for proc, name in ((self.sim, "firmware_sim"), (self.daemon, "the daemon")):
                if proc is not None and proc.poll() is not None:
                    raise RuntimeError(f"{name} exited ({proc.returncode}) waiting for {what}")
            time.sleep(0.05)
        raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")

    def _end_effector_known(self) -> bool:
        return bool((self.status().get("end_effector") or {}).get("identity"))

    def wait_state(self, state: str, timeout_s: float = START_S) -> dict[str, Any]:
        got: dict[str, Any] = {}

        def there() -> bool:
            got.update(self.status())
            return got.get("state") == state

        self.wait(there, f"the daemon {state}", timeout_s)
        return got

    def wait_session_end(self, reply: dict[str, Any], timeout_s: float = 300.0) -> dict[str, Any]:
        """The daemon's status once the session of ``reply`` (a submit's) is its last."""
        got: dict[str, Any] = {}

        def ended() -> bool:
            got.update(self.status())
            return (got.get("last_session") or {}).get("number") == reply["number"]

        self.wait(ended, f"the session in {reply['dir']} to end", timeout_s)
        return got
