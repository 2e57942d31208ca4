"""``hilctl daemon --config C``: the service on the lab PC.

One thread, one event loop (selectors) on: the control socket and its clients, the CAN bus,
the demodulator, and a self-pipe for signals. States::

    starting → waiting (bus up, no demodulator yet) → idle ⇄ running → stopping

* READY=1 once the bus and the demodulator are up; STATUS= on every state change;
  WATCHDOG=1 at half of ``$WATCHDOG_USEC`` from this loop (and from inside a run, every
  10 ms, never from a thread); STOPPING=1 on the way out. See :mod:`hilctl.notify`.
* Requests arrive on a UNIX stream socket (``[daemon] socket_path``, mode 0660), one JSON
  object per line, one JSON reply per line (``hilctl session submit|status|abort``)::

      {"cmd": "submit", "session": "/abs/path.toml", "out": "/abs/dir"}  (out optional)
      {"cmd": "status"}
      {"cmd": "abort"}

  A malformed request gets ``{"ok": false, "error": "..."}`` and the connection stays usable.
  There is no TCP listener.
* SIGTERM / SIGINT: a running insertion stops safely at once (zero force, drive disabled, e-stop
  raised), what it recorded is written and marked incomplete, then the daemon exits 0.
* SIGHUP: the config file is read again, between sessions only (a bad file is logged and the
  old config kept).
* A fault ends the running session (recorded, marked incomplete), never the daemon.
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
import time
from pathlib import Path
from typing import Any

import can

from hilctl import logs
from hilctl.bus import make_bus
from hilctl.can_protocol import Codec
from hilctl.config import HilctlConfig, load_config
from hilctl.demodulators import _StreamDemodulator, make_demodulator
from hilctl.errors import ConfigError, DeviceLostError, HilctlError
from hilctl.notify import Notifier

MAX_REQUEST_BYTES = 65536
#: A client that sends no complete line within this is answered with an error and dropped.
CLIENT_TIMEOUT_S = 2.0


class Daemon:
    def __init__(self, config_path: str | Path, notifier: Notifier | None = None) -> None:
        self.config_path = Path(config_path)
        self.cfg: HilctlConfig = load_config(self.config_path)
        self.notifier = notifier or Notifier()
        self.log = logs.get("hilctl.daemon")
        self.state = "starting"
        self.detail = ""
        self.sel = selectors.DefaultSelector()
        self.listener: socket.socket | None = None
        self.clients: dict[int, _Client] = {}
        self.bus: can.BusABC | None = None
        self.demod: _StreamDemodulator | None = None
        self._next_demod_try = 0.0
        self._signal_r, self._signal_w = socket.socketpair()
        self._terminate = ""
        self._reload = False
        self._abort = ""
        self._pending: tuple[Any, HilctlConfig, Path] | None = None
        self.session_dir: Path | None = None
        self.run_label = ""
        self.last_session: dict[str, Any] = {}
        self.privileges: dict[str, str] = {}
        #: One codec for every run: the alive counters run on from run to run.
        self.codec = Codec.load()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._install_signals()
        self._open_socket()
        self._open_bus()
        self._set_state("waiting", "for the demodulator")
        self.privileges = _realtime_privileges(self.cfg, self.log)

    def serve(self) -> int:
        """Run until SIGTERM/SIGINT; returns the exit status (0)."""
        try:
            self.start()
            while not self._terminate:
                self._service(0.1)
                self._keep_demodulator()
                if self._pending is not None and self._can_run(self._pending[0]):
                    self._run_pending()
                if self._reload and self.state in ("idle", "waiting"):
                    self._do_reload()
        finally:
            self.shutdown()
        return 0

    def _can_run(self, session: Any) -> bool:
        """A lockstep session needs no end effector; a realtime one waits until it is up."""
        if session.session.clock == "lockstep":
            return self.state in ("idle", "waiting")
        return self.state == "idle"

    def shutdown(self) -> None:
        self.notifier.stopping(f"stopping: {self._terminate or 'shutdown'}")
        self._set_state("stopping", self._terminate)
        for c in list(self.clients.values()):
            self._drop(c)
        if self.listener is not None:
            with contextlib.suppress(OSError):
                self.sel.unregister(self.listener)
            self.listener.close()
            self.listener = None
            with contextlib.suppress(OSError):
                os.unlink(self.cfg.daemon.socket_path)
        if self.demod is not None:
            self.demod.close()
        if self.bus is not None:
            self.bus.shutdown()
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
        self.sel.register(self._signal_r, selectors.EVENT_READ, ("signal", None))

    def _open_socket(self) -> None:
        path = Path(self.cfg.daemon.socket_path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.exists() or path.is_symlink():
                _refuse_if_live(path)
                path.unlink()
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
            old = os.umask(0o117)  # the socket is created 0660
            try:
                sock.bind(str(path))
            finally:
                os.umask(old)
            os.chmod(path, 0o660)
            sock.listen(8)
            sock.setblocking(False)
        except OSError as err:
            raise HilctlError(f"daemon.socket_path: cannot listen on {path}: {err}") from None
        self.listener = sock
        self.sel.register(sock, selectors.EVENT_READ, ("listen", None))
        self.log.info("listening", socket=str(path))

    def _open_bus(self) -> None:
        self.bus = make_bus(self.cfg.can)
        self.sel.register(self.bus.fileno(), selectors.EVENT_READ, ("bus", None))
        self.log.info("bus up", interface=self.cfg.can.interface, channel=self.cfg.can.channel)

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
            self.sel.register(demod.fileno(), selectors.EVENT_READ, ("demod", None))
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
        self.cfg = cfg.model_copy(update={"can": self.cfg.can, "daemon": cfg.daemon})
        if self.demod is not None:
            self._lose_demodulator("reconnecting with the reloaded config")
        self.log.info("reloaded", config=str(self.config_path))

    # ------------------------------------------------------------------ event loop
    def _service(self, timeout: float) -> None:
        """One turn of the idle loop (also called from inside a run with timeout 0)."""
        self.notifier.watchdog()
        for key, _ in self.sel.select(timeout):
            kind, client = key.data
            if kind == "signal":
                with contextlib.suppress(OSError):
                    self._signal_r.recv(64)
            elif kind == "listen":
                self._accept()
            elif kind == "client":
                self._read_client(client)
            elif kind == "bus" and self.state != "running":
                self._drain_bus()
            elif kind == "demod" and self.state != "running":
                self._drain_demod()
        now = time.monotonic()
        for c in list(self.clients.values()):
            if c.buf and now - c.since > CLIENT_TIMEOUT_S:
                self._reply(c, {"ok": False, "error": "incomplete request (no newline)"})
                self._drop(c)

    def _drain_bus(self) -> None:
        assert self.bus is not None
        try:
            while self.bus.recv(0.0) is not None:
                pass
        except (can.CanError, OSError) as err:
            self.log.error("bus error while idle", error=str(err))

    def _drain_demod(self) -> None:
        assert self.demod is not None
        try:
            self.demod.read_available()
        except DeviceLostError as err:
            self._lose_demodulator(str(err))

    def _accept(self) -> None:
        assert self.listener is not None
        try:
            conn, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setblocking(False)
        c = _Client(conn)
        self.clients[conn.fileno()] = c
        self.sel.register(conn, selectors.EVENT_READ, ("client", c))

    def _drop(self, c: _Client) -> None:
        self.clients.pop(c.sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self.sel.unregister(c.sock)
        c.sock.close()

    def _read_client(self, c: _Client) -> None:
        try:
            data = c.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not data:
            self._drop(c)
            return
        if not c.buf:
            c.since = time.monotonic()
        c.buf += data
        while b"\n" in c.buf:
            line, c.buf = c.buf.split(b"\n", 1)
            self._reply(c, self.handle_request(line))
        if len(c.buf) > MAX_REQUEST_BYTES:
            self._reply(c, {"ok": False, "error": f"request longer than {MAX_REQUEST_BYTES} bytes"})
            self._drop(c)

    def _reply(self, c: _Client, obj: dict[str, Any]) -> None:
        try:
            c.sock.setblocking(True)
            c.sock.settimeout(1.0)
            c.sock.sendall((json.dumps(obj, default=str) + "\n").encode())
            c.sock.setblocking(False)
        except OSError:
            self._drop(c)

    # ------------------------------------------------------------------ requests
    def handle_request(self, line: bytes) -> dict[str, Any]:
        """One request line → one reply (never raises)."""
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
        return {
            "ok": False,
            "error": f"unknown cmd {cmd!r}: expected one of submit, status, abort",
        }

    def _submit(self, req: dict[str, Any]) -> dict[str, Any]:
        from hilctl.session import create_session_dir

        path, out = req.get("session"), req.get("out") or self.cfg.daemon.out_dir
        if not isinstance(path, str) or not path:
            return {"ok": False, "error": 'submit needs "session": the session file\'s path'}
        if not isinstance(out, str):
            return {"ok": False, "error": '"out" must be a directory path'}
        if not os.path.isabs(path):
            return {"ok": False, "error": f"session path {path!r} must be absolute"}
        if self.state == "running" or self._pending is not None:
            return {"ok": False, "error": f"busy: a session is running ({self.session_dir})"}
        if self.state != "idle" and _session_clock(path) == "realtime":
            return {"ok": False, "error": f"not ready: {self.state} {self.detail}"}
        try:
            session, cfg, root = create_session_dir(path, out)
        except HilctlError as err:
            return {"ok": False, "error": str(err)}
        self._pending = (session, cfg, root)
        self.log.info("session accepted", session=path, dir=str(root))
        return {"ok": True, "dir": str(root)}

    def status(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "detail": self.detail,
            "session_dir": str(self.session_dir) if self.session_dir else None,
            "run": self.run_label,
            "last_session": self.last_session,
            "privileges": self.privileges,
            "pid": os.getpid(),
        }

    # ------------------------------------------------------------------ sessions
    def _run_pending(self) -> None:
        from hilctl.session import run_prepared

        assert self._pending is not None
        session, cfg, root = self._pending
        self._pending = None
        self.session_dir = root
        self._abort = ""
        clock = session.session.clock
        self._set_state("running", f"{session.session.name} ({clock})")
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
        except KeyboardInterrupt:
            result = f"interrupted: {self._terminate or self._abort}"
        except HilctlError as err:
            result = f"failed: {err}"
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
        self._service(0.0)

    def _lockstep_runner(
        self, cfg: HilctlConfig, controller: str, seed: int, plan: Any, trace: Any, keep: Any
    ) -> dict[str, Any]:
        from hilctl.simulate import simulate

        def poll() -> None:
            self._poll_in_run()
            if self._stop_reason():
                raise KeyboardInterrupt

        lock = cfg.model_copy(update={"can": cfg.can.model_copy(update={"interface": "virtual"})})
        return simulate(lock, controller, seed, plan, can_trace=trace, keep=keep, poll=poll)

    def _realtime_runner(
        self, cfg: HilctlConfig, controller: str, seed: int, plan: Any, trace: Any, keep: Any
    ) -> dict[str, Any]:
        from hilctl.realtime import run_insertion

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
            self.sel.register(self.bus.fileno(), selectors.EVENT_READ, ("bus", None))
            if self.demod is not None and self.demod.fileno() >= 0:
                self.sel.register(self.demod.fileno(), selectors.EVENT_READ, ("demod", None))
        if self.demod is not None and not self.demod._open:
            self._lose_demodulator(out.get("stop_reason", "closed"))
        if self._stop_reason():
            raise KeyboardInterrupt
        return out


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = b""
        self.since = time.monotonic()


def _session_clock(path: str) -> str:
    try:
        from hilctl.session import load_session

        return load_session(path)[0].session.clock
    except HilctlError:
        return ""


def _refuse_if_live(path: Path) -> None:
    """A socket file left by a crashed daemon is removed; a live daemon's is not."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(0.5)
        probe.connect(str(path))
    except OSError:
        return
    finally:
        probe.close()
    raise HilctlError(f"{path}: another hilctl daemon is listening there")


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


# ----------------------------------------------------------------------------- client
def request(socket_path: str, obj: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to a daemon and return its reply; HilctlError if there is none."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(socket_path)
        sock.sendall((json.dumps(obj) + "\n").encode())
        buf = b""
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                break
            buf += chunk
    except FileNotFoundError:
        raise HilctlError(f"{socket_path}: no daemon socket (is hilctl daemon running?)") from None
    except PermissionError:
        raise HilctlError(
            f"{socket_path}: permission denied (the socket is 0660: join the daemon's group)"
        ) from None
    except OSError as err:
        raise HilctlError(f"{socket_path}: {err.strerror or err}") from None
    finally:
        sock.close()
    try:
        reply = json.loads(buf.decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise HilctlError(f"{socket_path}: no valid reply from the daemon") from None
    if not isinstance(reply, dict):
        raise HilctlError(f"{socket_path}: no valid reply from the daemon")
    return reply
