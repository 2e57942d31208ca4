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
  ``hilctl fault-reset``)::

      {"cmd": "submit", "session": "/abs/path.toml", "out": "/abs/dir"}  (out optional)
      {"cmd": "status"}
      {"cmd": "abort"}
      {"cmd": "fault_reset"}

  A malformed request gets ``{"ok": false, "error": "..."}`` and the connection stays usable.
  There is no TCP listener.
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
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import gc
import json
import os
import selectors
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from hilctl.config import HilctlConfig, load_config
from hilctl.errors import ConfigError, DeviceLostError, HilctlError, SessionInterrupted
from hilctl.io.bus import make_bus
from hilctl.io.can_protocol import Codec, DriveFault, DriveState, HeartbeatState
from hilctl.io.demodulators import Demodulator, make_demodulator
from hilctl.io.drive_link import DriveLink
from hilctl.service import logs
from hilctl.service.control_socket import ControlServer
from hilctl.service.heartbeat import HeartbeatProducer
from hilctl.service.notify import Notifier

#: A DriveStatus older than this: the end effector is silent (not ready for a realtime run).
END_EFFECTOR_SILENT_S = 1.0


@dataclass
class EndEffectorView:
    """What the end effector last reported while the daemon was idle."""

    drive_state: int | None = None
    faults: int = 0
    depth_mm: float | None = None
    seen_at: float | None = None  # time.monotonic() of the last DriveStatus

    def update(self, name: str, signals: dict[str, Any], now: float) -> None:
        if name == "DriveStatus":
            self.drive_state = int(signals["State"])
            self.faults = int(signals["Faults"])
            self.seen_at = now
        elif name == "StageStatus":
            self.depth_mm = float(signals["DepthMm"])

    def silent(self, now: float) -> bool:
        return self.seen_at is None or now - self.seen_at > END_EFFECTOR_SILENT_S

    def latched(self) -> list[str]:
        """The names of the latched faults (empty: none)."""
        return [f.name or str(int(f)) for f in DriveFault if self.faults & f]

    def as_dict(self, now: float) -> dict[str, Any]:
        return {
            "seen": not self.silent(now),
            "drive_state": DriveState(self.drive_state).name.lower()
            if self.drive_state is not None
            else None,
            "latched_faults": self.latched(),
            "depth_mm": self.depth_mm,
        }


class Daemon:
    def __init__(self, config_path: str | Path, notifier: Notifier | None = None) -> None:
        self.config_path = Path(config_path)
        self.cfg: HilctlConfig = load_config(self.config_path)
        self.notifier = notifier or Notifier()
        self.log = logs.get("hilctl.service.daemon")
        self.state = "starting"
        self.detail = ""
        self.sel = selectors.DefaultSelector()
        self.control: ControlServer | None = None
        self.heartbeat: HeartbeatProducer | None = None
        self.bus: can.BusABC | None = None
        self.demod: Demodulator | None = None
        self._next_demod_try = 0.0
        self._signal_r, self._signal_w = socket.socketpair()
        self._terminate = ""
        self._reload = False
        self._abort = ""
        self._fault_reset = False
        #: Guards what the control thread and the main thread both change (_pending).
        self._lock = threading.Lock()
        self._pending: tuple[Any, HilctlConfig, Path] | None = None
        self.session_dir: Path | None = None
        self.run_label = ""
        self.last_session: dict[str, Any] = {}
        self.privileges: dict[str, str] = {}
        self.end_effector = EndEffectorView()
        #: One codec for every run: the alive counters run on from run to run.
        self.codec = Codec.load()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._install_signals()
        self.control = ControlServer(self.cfg.daemon.socket_path, self.handle_request, self.log)
        self.control.start()
        self._open_bus()
        self._set_state("waiting", "for the demodulator")
        self.privileges = _realtime_privileges(self.cfg, self.log)

    def serve(self) -> int:
        """Run until SIGTERM/SIGINT; returns the exit status (0)."""
        try:
            self.start()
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
        self._service(0.1)
        self._keep_demodulator()
        if self._fault_reset:
            self._send_fault_reset()
        with self._lock:
            pending = self._pending
        if pending is not None and self._can_run(pending[0]):
            self._run_pending()
        if self._reload and self.state in ("idle", "waiting"):
            self._do_reload()

    def _can_run(self, session: Any) -> bool:
        """A lockstep session needs no end effector; a realtime one waits until it is up."""
        if session.session.clock == "lockstep":
            return self.state in ("idle", "waiting")
        return self.state == "idle"

    def shutdown(self) -> None:
        self.notifier.stopping(f"stopping: {self._terminate or 'shutdown'}")
        self._set_state("stopping", self._terminate)
        if self.control is not None:
            self.control.close()  # unlinks the socket it bound, whatever a reload changed
            self.control = None
        if self.heartbeat is not None:
            self.heartbeat.close()  # a last heartbeat STOPPED: a clean exit
            self.heartbeat = None
        if self.demod is not None:
            self.demod.close()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        self.sel.close()
        self.log.info("stopped", reason=self._terminate or "shutdown")

    # ------------------------------------------------------------------ set-up
    def _install_signals(self) -> None:
        self._signal_r.setblocking(False)
        self._signal_w.setblocking(False)
        signal.set_wakeup_fd(self._signal_w.fileno(), warn_on_full_buffer=False)

        def on_term(signum: int, frame: object) -> None:
            self._terminate = signal.Signals(signum).name

        def on_hup(signum: int, frame: object) -> None:
            self._reload = True

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)
        signal.signal(signal.SIGHUP, on_hup)
        self.sel.register(self._signal_r, selectors.EVENT_READ, "signal")

    def _open_bus(self) -> None:
        self.bus = make_bus(self.cfg.can)
        self.sel.register(self.bus.fileno(), selectors.EVENT_READ, "bus")
        self.log.info("bus up", interface=self.cfg.can.interface, channel=self.cfg.can.channel)
        self.heartbeat = HeartbeatProducer(
            self.bus, self.codec, self.cfg.can.heartbeat_period_ms / 1000.0, self._heartbeat_state
        )
        self.heartbeat.start()

    def _heartbeat_state(self) -> HeartbeatState:
        return HeartbeatState.RUNNING if self.state == "running" else HeartbeatState.IDLE

    def _keep_demodulator(self) -> None:
        """Connect the demodulator when it is away, at most every retry period."""
        if self.demod is not None or time.monotonic() < self._next_demod_try:
            return
        self._next_demod_try = time.monotonic() + self.cfg.daemon.demodulator_retry_ms / 1000.0
        demod = make_demodulator(self.cfg)
        try:
            demod.open()
        except DeviceLostError as err:
            if self.detail != f"for the demodulator: {err}":
                self._set_state("waiting", f"for the demodulator: {err}")
            return
        self.demod = demod
        if demod.fileno() >= 0:
            self.sel.register(demod.fileno(), selectors.EVENT_READ, "demod")
        self.log.info("demodulator up", kind=self.cfg.demodulator.kind)
        self._set_state("idle", "")
        self.notifier.ready("idle")

    def _lose_demodulator(self, why: str) -> None:
        demod, self.demod = self.demod, None
        if demod is not None:
            with contextlib.suppress(KeyError, ValueError, OSError):
                self.sel.unregister(demod.fileno())
            demod.close()
        self.log.warning("demodulator lost", detail=why)
        self._set_state("waiting", f"for the demodulator: {why}")

    def _set_state(self, state: str, detail: str) -> None:
        if (state, detail) == (self.state, self.detail):
            return
        self.state, self.detail = state, detail
        text = f"{state}: {detail}" if detail else state
        self.notifier.status(text)
        self.log.info("state", state=state, detail=detail)

    def _do_reload(self) -> None:
        self._reload = False
        try:
            cfg = load_config(self.config_path)
        except ConfigError as err:
            self.log.error("reload refused, the old config stays", error=str(err))
            return
        if cfg.daemon.socket_path != self.cfg.daemon.socket_path or cfg.can != self.cfg.can:
            self.log.warning("reload: [can] and daemon.socket_path apply at the next start")
        daemon = cfg.daemon.model_copy(update={"socket_path": self.cfg.daemon.socket_path})
        self.cfg = cfg.model_copy(update={"can": self.cfg.can, "daemon": daemon})
        if self.demod is not None:
            self._lose_demodulator("reconnecting with the reloaded config")
        self.log.info("reloaded", config=str(self.config_path))

    # ------------------------------------------------------------------ event loop
    def _service(self, timeout: float) -> None:
        """One turn of the idle loop."""
        self.notifier.watchdog()
        for key, _ in self.sel.select(timeout):
            if key.data == "signal":
                with contextlib.suppress(OSError):
                    self._signal_r.recv(64)
            elif key.data == "bus":
                self._drain_bus()
            elif key.data == "demod":
                self._drain_demod()

    def _drain_bus(self) -> None:
        """Follow the end effector's statuses (through the runs' codec, so that its alive
        counters stay in step); everything else on the bus is dropped."""
        assert self.bus is not None
        now = time.monotonic()
        try:
            while (frame := self.bus.recv(0.0)) is not None:
                name = self.codec.name_of(frame.arbitration_id)
                if name not in ("DriveStatus", "StageStatus"):
                    continue  # our own frames looped back, heartbeats, ...
                decoded = self.codec.receive(frame)
                if decoded is not None:
                    self.end_effector.update(*decoded, now)
        except (can.CanError, OSError) as err:
            self.log.error("bus error while idle", error=str(err))

    def _drain_demod(self) -> None:
        assert self.demod is not None
        try:
            self.demod.read_available()
        except DeviceLostError as err:
            self._lose_demodulator(str(err))

    def _send_fault_reset(self) -> None:
        """The operator's fault reset: DriveCommand with Enable 0 and FaultReset 1."""
        self._fault_reset = False
        if self.bus is None:
            return
        frame = self.codec.encode(*DriveLink().fault_reset())
        try:
            self.bus.send(frame)
        except (can.CanError, OSError) as err:
            self.log.error("fault reset not sent", error=str(err))
            return
        self.log.warning(
            "fault reset sent on the operator's request", was=self.end_effector.latched()
        )

    # ------------------------------------------------------------------ requests
    def handle_request(self, line: bytes) -> dict[str, Any]:
        """One request line → one reply (never raises). Runs in the control thread."""
        try:
            req = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            return {"ok": False, "error": f"malformed request: not JSON ({err})"}
        if not isinstance(req, dict):
            return {"ok": False, "error": "malformed request: expected a JSON object"}
        cmd = req.get("cmd")
        if cmd == "status":
            return {"ok": True, **self.status()}
        if cmd == "abort":
            if self.state != "running":
                return {"ok": False, "error": f"nothing to abort (state {self.state})"}
            self._abort = "aborted by the operator"
            return {"ok": True, "aborting": str(self.session_dir)}
        if cmd == "submit":
            return self._submit(req)
        if cmd == "fault_reset":
            if self.state == "running":
                return {"ok": False, "error": "a session is running: abort it first"}
            self._fault_reset = True
            return {"ok": True, "latched_faults": self.end_effector.latched()}
        return {
            "ok": False,
            "error": f"unknown cmd {cmd!r}: expected one of submit, status, abort, fault_reset",
        }

    def _submit(self, req: dict[str, Any]) -> dict[str, Any]:
        from hilctl.experiments.session import create_session_dir

        path, out = req.get("session"), req.get("out") or self.cfg.daemon.out_dir
        if not isinstance(path, str) or not path:
            return {"ok": False, "error": 'submit needs "session": the session file\'s path'}
        if not isinstance(out, str):
            return {"ok": False, "error": '"out" must be a directory path'}
        if not os.path.isabs(path):
            return {"ok": False, "error": f"session path {path!r} must be absolute"}
        with self._lock:
            if self.state == "running" or self._pending is not None:
                return {"ok": False, "error": f"busy: a session is running ({self.session_dir})"}
            if _session_clock(path) == "realtime":
                why = self._not_ready_for_realtime()
                if why:
                    return {"ok": False, "error": why}
            try:
                session, cfg, root = create_session_dir(path, out)
            except HilctlError as err:
                return {"ok": False, "error": str(err)}
            self._pending = (session, cfg, root)
        self.log.info("session accepted", session=path, dir=str(root))
        return {"ok": True, "dir": str(root)}

    def _not_ready_for_realtime(self) -> str:
        """Why a realtime run cannot start now ("" if it can)."""
        if self.state != "idle":
            return f"not ready: {self.state} {self.detail}".strip()
        ee = self.end_effector
        if ee.silent(time.monotonic()):
            return "not ready: no DriveStatus from the end effector (is it on the bus?)"
        if ee.latched():
            return (
                f"the end effector has latched faults ({', '.join(ee.latched())}): check the "
                "rig, then hilctl fault-reset"
            )
        return ""

    def status(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "detail": self.detail,
            "session_dir": str(self.session_dir) if self.session_dir else None,
            "run": self.run_label,
            "last_session": self.last_session,
            "end_effector": self.end_effector.as_dict(time.monotonic()),
            "control_socket": {
                "clients": self.control.clients if self.control else 0,
                "dropped": self.control.dropped if self.control else 0,
            },
            "privileges": self.privileges,
            "pid": os.getpid(),
        }

    # ------------------------------------------------------------------ sessions
    def _run_pending(self) -> None:
        from hilctl.experiments.session import run_prepared

        with self._lock:
            assert self._pending is not None
            session, cfg, root = self._pending
            self._pending = None
            self.session_dir = root
            self._abort = ""
            clock = session.session.clock
            why = self._not_ready_for_realtime() if clock == "realtime" else ""
            if not why:
                self._set_state("running", f"{session.session.name} ({clock})")
        if why:
            self.last_session = {"dir": str(root), "result": f"not started: {why}"}
            self.log.error("session not started", dir=str(root), reason=why)
            self.session_dir = None
            return
        self.log.info("session started", dir=str(root), clock=clock)
        runner = self._realtime_runner if clock == "realtime" else self._lockstep_runner

        def progress(label: str, done: int, total: int) -> None:
            self.run_label = f"{label} [{done}/{total}]"
            self.notifier.status(f"running: {self.run_label}")
            self.log.info("run", run=label, done=done, total=total)

        result = "complete"
        try:
            ok = run_prepared(session, cfg, root, runner, progress)
            result = "complete" if ok else "ended by a fault (see the runs' INCOMPLETE)"
        except SessionInterrupted:
            result = f"interrupted: {self._terminate or self._abort}"
        except HilctlError as err:
            result = f"failed: {err}"
        except Exception as err:  # a bug: the session ends, the daemon stays up
            self.log.exception("internal error in a session", dir=str(root))
            result = f"failed: internal error: {type(err).__name__}: {err}"
        self.last_session = {"dir": str(root), "result": result}
        self.log.info("session ended", dir=str(root), result=result)
        self.session_dir = None
        self.run_label = ""
        self._set_state("idle" if self.demod is not None else "waiting", "")

    def _stop_reason(self) -> str:
        if self._terminate:
            return f"{self._terminate} received: the daemon is stopping"
        return self._abort

    def _poll_in_run(self) -> None:
        """From inside a run (every 10 ms): systemd's watchdog. The control socket and the
        heartbeat have threads of their own."""
        self.notifier.watchdog()

    def _lockstep_runner(
        self, cfg: HilctlConfig, controller: str, seed: int, plan: Any, trace: Any, keep: Any
    ) -> dict[str, Any]:
        from hilctl.experiments.simulate import simulate

        def poll() -> None:
            self._poll_in_run()
            if self._stop_reason():
                raise SessionInterrupted(self._stop_reason())

        lock = cfg.model_copy(update={"can": cfg.can.model_copy(update={"interface": "virtual"})})
        return simulate(lock, controller, seed, plan, can_trace=trace, keep=keep, poll=poll)

    def _realtime_runner(
        self, cfg: HilctlConfig, controller: str, seed: int, plan: Any, trace: Any, keep: Any
    ) -> dict[str, Any]:
        from hilctl.control.realtime import run_insertion

        if self.demod is None or self.bus is None:
            raise HilctlError(f"not ready: {self.detail}")
        with contextlib.suppress(KeyError, ValueError):
            self.sel.unregister(self.bus.fileno())
        if self.demod.fileno() >= 0:
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(self.demod.fileno())
        limited = logs.RateLimited(self.log)

        def on_event(name: str, fields: dict[str, object]) -> None:
            if name == "can_fault":
                limited.warning(str(fields.get("kind")), "can fault", **fields)
            elif name == "internal_error":
                self.log.error(name, **fields)
            else:
                self.log.info(name, **fields)

        def stamp(msg: can.Message) -> None:
            if not msg.timestamp:
                msg.timestamp = time.time()
            trace.on_message_received(msg)

        try:
            out = run_insertion(
                cfg,
                self.bus,
                self.demod,
                controller,
                plan,
                stop=self._stop_reason,
                poll=self._poll_in_run,
                trace=stamp,
                keep=keep,
                on_event=on_event,
                codec=self.codec,
            )
        finally:
            self.codec.on_fault = None  # the run's loop reported its CAN faults; it is over
            self.sel.register(self.bus.fileno(), selectors.EVENT_READ, "bus")
            if self.demod is not None and self.demod.fileno() >= 0:
                self.sel.register(self.demod.fileno(), selectors.EVENT_READ, "demod")
        # The run's last DriveStatus is what the end effector is now (a safe stop latched it).
        loop = keep.get("loop")
        if loop is not None:
            self.end_effector.drive_state = int(loop.status.drive_state)
            self.end_effector.faults = int(loop.status.drive_faults)
        if self.demod is not None and not self.demod.is_open:
            self._lose_demodulator(out.get("stop_reason", "closed"))
        if self._stop_reason():
            raise SessionInterrupted(self._stop_reason())
        return out


def _session_clock(path: str) -> str:
    try:
        from hilctl.experiments.session import load_session

        return load_session(path)[0].session.clock
    except HilctlError:
        return ""


def _realtime_privileges(cfg: HilctlConfig, log: Any) -> dict[str, str]:
    """SCHED_FIFO, mlockall and gc.freeze where permitted; says once what it could not."""
    out: dict[str, str] = {}
    prio = cfg.daemon.realtime_priority
    if prio > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            out["sched"] = f"SCHED_FIFO {prio}"
        except (PermissionError, OSError) as err:
            out["sched"] = f"SCHED_OTHER (SCHED_FIFO refused: {err.strerror or err})"
    else:
        out["sched"] = "SCHED_OTHER (realtime_priority = 0)"
    if cfg.daemon.lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        mcl_current, mcl_future = 1, 2
        if libc.mlockall(mcl_current | mcl_future) == 0:
            out["memory"] = "locked (mlockall)"
        else:
            e = ctypes.get_errno()
            out["memory"] = f"not locked (mlockall: {errno.errorcode.get(e, e)})"
    gc.collect()
    gc.freeze()
    out["gc"] = "frozen after start-up"
    degraded = [v for v in out.values() if "refused" in v or "not locked" in v]
    if degraded:
        log.warning("running without real-time privileges", **out)
    else:
        log.info("real-time privileges", **out)
    return out
