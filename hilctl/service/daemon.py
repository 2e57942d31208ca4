"""``hilctl daemon --config C``: the service on the lab PC.

The main thread runs one event loop (selectors) on the CAN bus, the demodulator and a
self-pipe for signals, and runs the sessions. Two small threads beside it never touch the
loop: the control socket (:mod:`hilctl.service.control_socket`) and the CAN heartbeat
(:mod:`hilctl.service.heartbeat`). States::

    starting → waiting (bus up, no demodulator yet) → idle ⇄ running → stopping

* READY=1 once the bus and the demodulator are up; STATUS= on every state change;
  WATCHDOG=1 at half of ``$WATCHDOG_USEC`` from the main thread (and from inside a run,
  every 10 ms); STOPPING=1 on the way out. See :mod:`hilctl.service.notify`.
* Requests arrive on a UNIX stream socket (``[daemon] socket_path``, mode 0660), one JSON
  object per line, one JSON reply per line (``hilctl session submit|status|abort``,
  ``hilctl fault-reset``; :mod:`hilctl.service.requests`). A malformed request gets
  ``{"ok": false, "error": "..."}`` and the connection stays usable. There is no TCP
  listener.
* The end effector's DriveStatus is followed while idle: ``status`` reports it, and a
  realtime session is not started on an end effector with latched faults (an e-stop, a
  command timeout, a lost heartbeat). Only the operator's ``fault_reset`` clears them.
* SIGTERM / SIGINT: a running insertion stops safely at once (zero force, drive disabled, e-stop
  raised), what it recorded is written and marked incomplete, then the daemon exits 0.
* SIGHUP: the config file is read again, between sessions only (a bad file is logged and the
  old config kept). ``[can]`` and ``daemon.socket_path`` apply at the next start.
* A fault, or an internal error, ends the running session (recorded, marked incomplete),
  never the daemon.
* Either start order with firmware_sim: the demodulator is retried every
  ``[daemon] demodulator_retry_ms`` until it answers, and again whenever it goes away.

The daemon holds the states, the requests' effects and the order of things; its parts hold
the rest: :mod:`~hilctl.service.devices` (bus, heartbeat, demodulator, selector),
:mod:`~hilctl.service.end_effector` (the idle view), :mod:`~hilctl.service.requests` (the
protocol), :mod:`~hilctl.service.runners` (one insertion by clock) and
:mod:`~hilctl.service.privileges`.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

from hilctl.config import HilctlConfig, load_config
from hilctl.control.observer import Observers, RunObserver
from hilctl.control.run import Runner, RunResult
from hilctl.core.planner import Plan
from hilctl.errors import ConfigError, DiskFullError
from hilctl.experiments.session import lockstep_runner
from hilctl.experiments.session.disk import check_room
from hilctl.io.protocol import Codec, HeartbeatState
from hilctl.recording import RecorderProcess
from hilctl.service import logs, privileges, requests, runners
from hilctl.service.control_socket import ControlServer, Peer
from hilctl.service.devices import Devices
from hilctl.service.end_effector import EndEffectorView
from hilctl.service.notify import Notifier
from hilctl.service.queue import SessionQueue
from hilctl.service.requests import Reply, refused
from hilctl.service.run_view import RunView
from hilctl.service.states import STATES_TO_START, DaemonEvent, DaemonState, next_state

#: How often a lockstep session in the daemon reads the devices meanwhile (s).
DEVICES_EVERY_S = 0.05
#: What ``status`` says of the last realtime run's lateness (realtime.Overruns).
LATENESS_KEYS = (
    "overruns", "late_ticks", "late_frames", "longest_overrun_ms", "longest_overrun_cpu_ms"
)  # fmt: skip


class Daemon:
    def __init__(self, config_path: str | Path, notifier: Notifier | None = None) -> None:
        self.config_path = Path(config_path)
        self.cfg: HilctlConfig = load_config(self.config_path)
        self.notifier = notifier or Notifier()
        self.log = logs.get("hilctl.service.daemon")
        self.state, self.detail = DaemonState.STARTING, ""
        self.control: ControlServer | None = None
        #: One codec for every run: the alive counters run on from run to run.
        self.codec = Codec.load()
        self.devices = Devices(self.codec, self.log)
        self._terminate, self._abort = "", ""
        self._view: RunView | None = None  # the running or last run, as status shows it
        self._watched: RunObserver | None = None  # the running run's observers
        self._abort_by: dict[str, int] | None = None  # the abort's peer, until recorded
        self._lateness: dict[str, Any] | None = None  # the last realtime run's overruns
        self._reload = self._fault_reset = False
        self._devices_read_at = 0.0
        self.sessions = SessionQueue(self.log, self.notifier)
        self.privileges: dict[str, str] = {}
        #: The recorder process of every run, serving the live view when [live] asks.
        self.recorder: RecorderProcess | None = None

    @property
    def end_effector(self) -> EndEffectorView:
        return self.devices.end_effector

    # ------------------------------------------------------------------ lifecycle
    def serve(self) -> int:
        """Run until SIGTERM/SIGINT; returns the exit status (0)."""
        try:
            self.devices.install_signals(self._on_signal)
            d = self.cfg.daemon
            self.control = ControlServer(
                d.socket_path, self.handle_request, self.log, group=d.socket_group
            )
            self.control.start()
            self.devices.open_bus(self.cfg, self._heartbeat_state)
            self._start_recorder()
            self._event(DaemonEvent.BUS_UP, "for the demodulator")
            self.privileges = privileges.acquire(self.cfg.daemon, self.log)
            while not self._terminate:
                try:
                    self._turn()
                except Exception:  # a bug must not take the service down: log, go on
                    self.log.exception("internal error in the daemon's loop")
                    time.sleep(0.1)
        finally:
            self.shutdown()
        return 0

    def _turn(self) -> None:
        self.notifier.watchdog()
        self.devices.ask_identity()
        lost = self.devices.service(0.1)
        if lost:
            self._lose_demodulator(lost)
        self._keep_demodulator()
        if self._fault_reset:
            self._fault_reset = False
            if self.devices.send_fault_reset():
                latched = self.end_effector.latched()
                self.log.warning("fault reset sent on the operator's request", was=latched)
        clock = self.sessions.waiting_clock()
        if clock is not None and self.state in STATES_TO_START[clock]:
            self._run_pending()
        if self._reload and self.state in (DaemonState.IDLE, DaemonState.WAITING):
            self._do_reload()

    def shutdown(self) -> None:
        self.notifier.stopping(f"stopping: {self._terminate or 'shutdown'}")
        self._event(DaemonEvent.STOP, self._terminate)
        if self.control is not None:
            self.control.close()  # unlinks the socket it bound, whatever a reload changed
            self.control = None
        self.devices.close()
        if self.recorder is not None:
            self.recorder.close()  # the last run.mcap finished
        self.log.info("stopped", reason=self._terminate or "shutdown")

    def _start_recorder(self) -> None:
        """The recorder process of every run, serving the live view when [live] asks; a
        port it cannot have is logged and the daemon goes on without the view (runs are
        still recorded)."""
        live = self.cfg.live
        if not live.enabled:
            self.recorder = RecorderProcess()
            return
        self.recorder = RecorderProcess(
            {"host": live.host, "port": live.port, "rate_hz": live.rate_hz}
        )
        if self.recorder.live_port is None:
            self.log.error("live view not started", error=self.recorder.error)
            self.recorder.close()
            self.recorder = RecorderProcess()
            return
        self.log.info("live view", url=f"ws://{live.host}:{self.recorder.live_port}")

    def _on_signal(self, signum: int) -> None:
        if signum == signal.SIGHUP:
            self._reload = True  # acted on between sessions
        else:
            self._terminate = signal.Signals(signum).name

    def _heartbeat_state(self) -> HeartbeatState:
        running = self.state == DaemonState.RUNNING
        return HeartbeatState.RUNNING if running else HeartbeatState.IDLE

    def _keep_demodulator(self) -> None:
        """Connect the demodulator when it is away, at most every retry period."""
        why = self.devices.connect_demodulator(self.cfg)
        if why:
            if self.detail != f"for the demodulator: {why}":
                self._event(DaemonEvent.DEMODULATOR_LOST, f"for the demodulator: {why}")
        elif why == "":
            self._event(DaemonEvent.DEMODULATOR_UP, "")
            self.notifier.ready("idle")

    def _lose_demodulator(self, why: str) -> None:
        self.devices.drop_demodulator()
        self.log.warning("demodulator lost", detail=why)
        self._event(DaemonEvent.DEMODULATOR_LOST, f"for the demodulator: {why}")

    def _event(self, event: DaemonEvent, detail: str) -> None:
        """The state after ``event`` (:mod:`hilctl.service.states`), said where it changed."""
        state = next_state(self.state, event)
        if (state, detail) == (self.state, self.detail):
            return
        self.state, self.detail = state, detail
        self.notifier.status(f"{state}: {detail}" if detail else state)
        self.log.info("state", state=state, detail=detail)

    def _do_reload(self) -> None:
        self._reload = False
        try:
            cfg = load_config(self.config_path)
        except ConfigError as err:
            self.log.error("reload refused, the old config stays", error=str(err))
            return
        self.cfg, deferred = reloaded(self.cfg, cfg)
        if deferred:
            self.log.warning("reload: [can] and daemon.socket_path apply at the next start")
        if self.devices.demod is not None:
            self._lose_demodulator("reconnecting with the reloaded config")
        self.log.info("reloaded", config=str(self.config_path))

    # ------------------------------------------------------------------ requests
    def handle_request(self, line: bytes, peer: Peer | None = None) -> Reply:
        """One request line from ``peer`` → one reply (never raises). Runs in the control
        thread. Every request that moves or resets anything is logged with the peer's uid
        and pid, refused or not."""
        parsed = requests.parse(line)
        if isinstance(parsed, dict):
            return parsed
        cmd, req = parsed
        if cmd == "status":
            return {"ok": True, **self.status()}
        who = peer.as_dict() if peer is not None else {"uid": -1, "pid": 0}
        reply = self._act(cmd, req, who)
        log = self.log.info if reply.get("ok") else self.log.warning
        log("request", cmd=cmd, ok=bool(reply.get("ok")), error=reply.get("error", ""), **who)
        return reply

    def _act(self, cmd: str, req: dict[str, Any], who: dict[str, int]) -> Reply:
        if cmd == "submit":
            got = requests.submission(req, self.cfg.daemon.out_dir)
            if isinstance(got, dict):
                return got
            return self.sessions.submit(*got, self._refusal, by=who, output=self.cfg.output)
        if cmd == "fault_reset":
            if self.state == DaemonState.RUNNING:
                return refused("a session is running: abort it first")
            self._fault_reset = True
            return {"ok": True, "latched_faults": self.end_effector.latched()}
        if self.state != DaemonState.RUNNING:  # cmd == "abort"
            return refused(f"nothing to abort (state {self.state})")
        self._abort_by = who
        self._abort = f"aborted by the operator (uid {who['uid']}, pid {who['pid']})"
        return {"ok": True, "aborting": str(self.sessions.session_dir)}

    def _refusal(self, clock: str) -> str:
        """Why a session of ``clock`` cannot be accepted now ("" if it can): a realtime
        one on a rig that is not ready, either on a disk without room for a run."""
        try:
            check_room(Path(self.cfg.daemon.out_dir), self.cfg.output)
        except DiskFullError as err:
            return str(err)
        return self._not_ready_for_realtime() if clock == "realtime" else ""

    def _not_ready_for_realtime(self) -> str:
        """Why a realtime run cannot start now ("" if it can)."""
        if self.state != DaemonState.IDLE:
            return f"not ready: {self.state} {self.detail}".strip()
        return self.end_effector.refusal(time.monotonic())

    def status(self) -> dict[str, Any]:
        control, sessions = self.control, self.sessions
        return {
            "state": str(self.state),
            "detail": self.detail,
            "session_dir": str(sessions.session_dir) if sessions.session_dir else None,
            "pending": str(pending) if (pending := sessions.pending_dir()) else None,
            "run": sessions.run_label,
            "last_session": sessions.last_session,
            "end_effector": self.end_effector.as_dict(time.monotonic()),
            "control_socket": {
                "clients": control.clients if control else 0,
                "dropped": control.dropped if control else 0,
            },
            "privileges": {**self.privileges, "heartbeat": self._heartbeat_sched()},
            "realtime": self._realtime_counts(),
            "run_now": self._run_now(),
            "live": self._live_status(),
            "recorder": self._recorder_status(),
            "pid": os.getpid(),
        }

    def _heartbeat_sched(self) -> str:
        heartbeat = self.devices.heartbeat
        return heartbeat.sched if heartbeat is not None else ""

    def _recorder_status(self) -> dict[str, Any]:
        """The recorder process (it is started again before the next session if gone)."""
        rec = self.recorder
        if rec is None:
            return {"alive": False, "pid": None}
        return {"alive": rec.alive, "pid": rec.proc.pid}

    def _live_status(self) -> dict[str, Any]:
        live, rec = self.cfg.live, self.recorder
        if not live.enabled:
            return {"enabled": False}
        port = rec.live_port if rec is not None and rec.alive else None
        return {
            "enabled": True,
            "url": f"ws://{live.host}:{port}" if port is not None else None,
            "rate_hz": live.rate_hz,
        }

    def _run_now(self) -> dict[str, Any] | None:
        """The running (or last) run of this session as its loop last told it: what
        ``session status --follow`` shows (None before the session's first run)."""
        view = self._view
        return view.as_dict() if view is not None else None

    def _realtime_counts(self) -> dict[str, Any] | None:
        """The last realtime run's overruns and late frames; None before one."""
        return self._lateness

    # ------------------------------------------------------------------ sessions
    def _run_pending(self) -> None:
        if self.recorder is not None and not self.recorder.alive:
            self.log.error("the recorder process was gone: started again")
            self.recorder.close()
            self._start_recorder()

        def start(session: Any) -> str:  # under the queue's lock
            clock = session.session.clock
            why = self._refusal(clock)
            if not why:
                self._abort = ""
                self._view = None  # run_now: this session's run, not the last one's
                self._event(DaemonEvent.SESSION_STARTED, f"{session.session.name} ({clock})")
            return why

        self.sessions.run(
            start,
            self._runner_for,
            self.recorder,
            lambda: self._terminate or self._abort,
            service=self._lockstep_poll,
        )
        up = self.devices.demod is not None
        self._event(DaemonEvent.SESSION_ENDED if up else DaemonEvent.SESSION_ENDED_WAITING, "")

    def _runner_for(self, clock: str) -> Runner:
        # The poll, every 20 ticks: systemd's watchdog (the control socket and the
        # heartbeat have threads of their own).
        inner = (
            self._realtime_runner
            if clock == "realtime"
            else lockstep_runner(self._stop_reason, self._lockstep_poll)
        )

        def run(
            cfg: HilctlConfig, controller: str, seed: int, plan: Plan, observer: RunObserver | None
        ) -> RunResult:
            self._view = view = RunView()  # the status reads the run from it
            watched = Observers(view, observer) if observer is not None else view
            self._watched = watched
            try:
                return inner(cfg, controller, seed, plan, watched)
            finally:
                self._watched = None

        return run

    def _lockstep_poll(self) -> None:
        """A lockstep run's poll (and the session report's wait): systemd's watchdog, and,
        every :data:`DEVICES_EVERY_S`, the devices read as when idle. The end effector goes
        on streaming its FBG frames and statuses while the daemon simulates: unread, they
        fill the sockets, and an end effector held up by its own full stream cannot keep
        its time."""
        self.notifier.watchdog()
        now = time.monotonic()
        if now - self._devices_read_at >= DEVICES_EVERY_S:
            self._devices_read_at = now
            lost = self.devices.service(0.0)
            if lost:
                self._lose_demodulator(lost)

    def _stop_reason(self) -> str:
        """Why the running insertion is to stop ("" if it is not); the first time an
        operator's abort is seen, it goes into the run's recording with who asked."""
        if self._terminate:
            return f"{self._terminate} received: the daemon is stopping"
        if self._abort and self._abort_by is not None and self._watched is not None:
            by, self._abort_by = self._abort_by, None
            t_s = self._view.row[0] if self._view is not None and self._view.row else 0.0
            self._watched.on_event(t_s, "operator_request", {"request": "abort", **by})
        return self._abort

    def _realtime_runner(
        self,
        cfg: HilctlConfig,
        controller: str,
        seed: int,
        plan: Plan,
        observer: RunObserver | None,
    ) -> RunResult:
        # SCHED_FIFO for the insertion alone (hilctl.service.privileges).
        fifo = self.privileges.get("sched", "").startswith("SCHED_FIFO")
        with privileges.realtime(self.cfg.daemon.realtime_priority if fifo else 0):
            result = runners.realtime(
                cfg,
                controller,
                plan,
                observer,
                devices=self.devices,
                log=self.log,
                poll=self.notifier.watchdog,
                stop=self._stop_reason,
            )
        self._lateness = {k: result.figures.get(k) for k in LATENESS_KEYS}
        demod = self.devices.demod
        if demod is not None and not demod.is_open:
            self._lose_demodulator(str(result.figures.get("stop_reason", "closed")))
        return result


def reloaded(running: HilctlConfig, read: HilctlConfig) -> tuple[HilctlConfig, bool]:
    """SIGHUP's config: the file as ``read``, except the bus and the control socket, which
    the running daemon keeps until its next start; and whether the file changed those."""
    deferred = read.daemon.socket_path != running.daemon.socket_path or read.can != running.can
    daemon = read.daemon.model_copy(update={"socket_path": running.daemon.socket_path})
    return read.model_copy(update={"can": running.can, "daemon": daemon}), deferred
