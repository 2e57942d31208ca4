"""The daemon's control socket: a UNIX stream socket served from a thread of its own, so that
it never blocks the control loop and answers at any moment (a session's start included).

One JSON object per line in, one JSON reply per line out (:meth:`Daemon.handle_request`).
Every socket is non-blocking. Each client has an input and an output buffer, with limits; a
client is dropped when it

* sends a line longer than ``max_request_bytes`` (the line is not read to its end),
* lets more than ``max_reply_bytes`` of replies pile up unread,
* sends part of a line and nothing more for ``client_timeout_s``, or
* is the longest idle of ``max_clients`` connections when another one arrives, or, when
  none is idle, the one that has sat longest on part of a line: a new connection is never
  refused, so that a crowd of connections, held open or half-written, cannot lock the
  operator out.

A new connection's request is read as it is accepted, so that a client that connects and
asks at once is answered even while a crowd of connections churns.

Limits are per connection, so one misbehaving client cannot hold another's reply back, and
nothing here waits on a client. The socket file is created 0660 and given ``group`` (the
operators': a client outside it is refused by the kernel); a directory made for it is 0750,
of the same group. Each request reaches the handler with its peer's credentials
(SO_PEERCRED: pid, uid, gid), which the daemon logs for every request that moves or resets
anything. :meth:`close` unlinks the path this server bound, whatever the config says by
then.
"""

from __future__ import annotations

import contextlib
import grp
import json
import os
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hilctl.errors import HilctlError
from hilctl.experiments.session import Submission

MAX_REQUEST_BYTES = 65_536
MAX_REPLY_BYTES = 1 << 20
MAX_CLIENTS = 16
#: Connections the kernel holds before this thread accepts them. A full backlog turns a
#: connect away with EAGAIN (a UNIX socket never queues beyond it): a crowd of connections
#: must not do that to the operator's client, so it is far above MAX_CLIENTS.
LISTEN_BACKLOG = 256
#: A client that sends part of a line and then nothing for this long is dropped.
CLIENT_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class Peer:
    """Who is at the other end of a connection, as the kernel says (SO_PEERCRED)."""

    pid: int
    uid: int
    gid: int

    @classmethod
    def of(cls, sock: socket.socket) -> Peer:
        creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        return cls(*struct.unpack("3i", creds))

    def as_dict(self) -> dict[str, int]:
        return {"uid": self.uid, "pid": self.pid}


Handler = Callable[[bytes, Peer], dict[str, Any]]


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        try:
            self.peer = Peer.of(sock)
        except OSError:
            self.peer = Peer(0, -1, -1)
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.since = time.monotonic()
        self.active = self.since  # the last request or reply
        self.closing = False  # drop once the output is flushed

    def idle(self) -> bool:
        return not self.inbuf and not self.outbuf and not self.closing


class ControlServer:
    """Serve ``handler`` on the UNIX socket ``path`` from a thread (:meth:`start`)."""

    def __init__(
        self,
        path: str | Path,
        handler: Handler,
        log: Any,
        max_clients: int = MAX_CLIENTS,
        max_request_bytes: int = MAX_REQUEST_BYTES,
        max_reply_bytes: int = MAX_REPLY_BYTES,
        client_timeout_s: float = CLIENT_TIMEOUT_S,
        group: str = "",
    ) -> None:
        self.path = Path(path)
        self.group = group
        self.handler = handler
        self.log = log
        self.max_clients = max_clients
        self.max_request_bytes = max_request_bytes
        self.max_reply_bytes = max_reply_bytes
        self.client_timeout_s = client_timeout_s
        self.dropped = 0  # clients dropped for a limit
        self._listener: socket.socket | None = None
        self._clients: dict[int, _Client] = {}
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bound = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Bind (HilctlError, one line, if it cannot) and serve from a daemon thread."""
        path = self.path
        gid = _group_id(self.group)
        try:
            if not path.parent.exists():  # an existing one is left as it is (/run/hilctl, /tmp)
                path.parent.mkdir(parents=True, mode=0o750)
                os.chmod(path.parent, 0o750)
                if gid >= 0:
                    os.chown(path.parent, -1, gid)
            if path.exists() or path.is_symlink():
                _refuse_if_live(path)
                path.unlink()
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
            old = os.umask(0o117)  # the socket is created 0660
            try:
                sock.bind(str(path))
            finally:
                os.umask(old)
            self._bound = True
            os.chmod(path, 0o660)
            if gid >= 0:
                os.chown(path, -1, gid)
            sock.listen(LISTEN_BACKLOG)
            sock.setblocking(False)
        except OSError as err:
            raise HilctlError(f"daemon.socket_path: cannot listen on {path}: {err}") from None
        self._listener = sock
        self._wake_r.setblocking(False)
        self._sel.register(sock, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="hilctl-control", daemon=True)
        self._thread.start()
        self.log.info("listening", socket=str(path))

    def close(self) -> None:
        """Stop the thread, drop every client, unlink the socket this server bound.
        Idempotent."""
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for c in list(self._clients.values()):
            self._drop(c)
        if self._listener is not None:
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._sel.unregister(self._listener)
            self._listener.close()
            self._listener = None
        if self._bound:
            self._bound = False
            with contextlib.suppress(OSError):
                self.path.unlink()
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    @property
    def clients(self) -> int:
        return len(self._clients)

    # ------------------------------------------------------------------ thread
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                self._turn()
            except Exception:  # never lose the socket to a bug: log it and go on
                self.log.exception("control socket error")
                time.sleep(0.05)

    def _turn(self) -> None:
        for key, events in self._sel.select(0.25):
            if key.data == "wake":
                with contextlib.suppress(OSError):
                    self._wake_r.recv(64)
            elif key.data is None:
                self._accept()
            else:
                c: _Client = key.data
                if events & selectors.EVENT_READ:
                    self._read(c)
                if events & selectors.EVENT_WRITE and c.sock.fileno() >= 0:
                    self._write(c)
        now = time.monotonic()
        for c in list(self._clients.values()):
            if c.inbuf and now - c.since > self.client_timeout_s:
                self._queue(c, {"ok": False, "error": "incomplete request (no newline)"})
                c.closing = True
                self._write(c)
                self._drop(c)

    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # EMFILE and the like: try again next turn
                self.log.warning("control socket accept failed", error=str(err))
                return
            conn.setblocking(False)
            if len(self._clients) >= self.max_clients:
                self.dropped += 1
                self._drop(self._evictee())
            c = _Client(conn)
            self._clients[conn.fileno()] = c
            self._sel.register(conn, selectors.EVENT_READ, c)
            self._read(c)  # a request sent with the connect is answered now

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65_536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not data:
            self._drop(c)
            return
        if not c.inbuf:
            c.since = time.monotonic()
        c.inbuf += data
        while not c.closing and b"\n" in c.inbuf:
            line, _, rest = bytes(c.inbuf).partition(b"\n")
            c.inbuf = bytearray(rest)
            c.since = time.monotonic()
            c.active = time.monotonic()
            try:
                reply = self.handler(line, c.peer)
            except Exception as err:  # a bug in a request's handling: that request fails
                self.log.exception("control request failed")
                reply = {"ok": False, "error": f"internal error: {type(err).__name__}: {err}"}
            self._queue(c, reply)
        if len(c.inbuf) > self.max_request_bytes:
            self.dropped += 1
            c.inbuf.clear()
            self._queue(
                c, {"ok": False, "error": f"request longer than {self.max_request_bytes} bytes"}
            )
            c.closing = True
        if c.outbuf:
            self._write(c)
        elif c.closing:
            self._drop(c)

    def _evictee(self) -> _Client:
        """The connection that makes room for a new one: the longest idle, else the one
        longest on part of a line, else the one whose replies have waited longest."""
        clients = list(self._clients.values())
        idle = [c for c in clients if c.idle()]
        if idle:
            return min(idle, key=lambda c: c.active)
        partial = [c for c in clients if c.inbuf]
        if partial:
            return min(partial, key=lambda c: c.since)
        return min(clients, key=lambda c: c.active)

    def _queue(self, c: _Client, reply: dict[str, Any]) -> None:
        c.outbuf += _line(reply)
        if len(c.outbuf) > self.max_reply_bytes:  # it does not read its replies
            self.dropped += 1
            c.outbuf.clear()
            c.closing = True

    def _write(self, c: _Client) -> None:
        if c.sock.fileno() < 0:
            return
        try:
            sent = c.sock.send(c.outbuf) if c.outbuf else 0
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(c)
            return
        del c.outbuf[:sent]
        if not c.outbuf and c.closing:
            self._drop(c)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.outbuf else 0)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.modify(c.sock, events, c)

    def _drop(self, c: _Client) -> None:
        fd = c.sock.fileno()
        if fd >= 0:
            self._clients.pop(fd, None)
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._sel.unregister(c.sock)
        c.sock.close()


def _line(obj: dict[str, Any]) -> bytes:
    return (json.dumps(obj, default=str) + "\n").encode()


def _group_id(group: str) -> int:
    """The gid of ``group`` (a name or a number; "": none, -1); HilctlError if unknown."""
    if not group:
        return -1
    if group.isdigit():
        return int(group)
    try:
        return grp.getgrnam(group).gr_gid
    except KeyError:
        raise HilctlError(f"daemon.socket_group: no group {group!r} on this machine") from None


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


#: A connection refused for the client limit is tried again this often, this far apart (s).
BUSY_RETRIES, BUSY_BACKOFF_S = 10, 0.1


def request(socket_path: str, obj: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to a daemon and return its reply; HilctlError if there is none. A
    connection turned away because the daemon has its ``MAX_CLIENTS`` is tried again, up to
    ``BUSY_RETRIES`` times."""
    for _ in range(BUSY_RETRIES):
        try:
            reply = _request_once(socket_path, obj, timeout_s)
        except (BrokenPipeError, ConnectionResetError, BlockingIOError):
            # Turned away: evicted, or the listen backlog full (EAGAIN on connect).
            reply = {"ok": False, "error": "too many connections"}
        if reply.get("error") != "too many connections":
            return reply
        time.sleep(BUSY_BACKOFF_S)
    raise HilctlError(f"{socket_path}: the daemon has too many connections; try again")


def _request_once(socket_path: str, obj: dict[str, Any], timeout_s: float) -> dict[str, Any]:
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
    except (BrokenPipeError, ConnectionResetError, BlockingIOError):
        raise  # turned away (the client limit, a full backlog): request() tries again
    except TimeoutError:
        raise HilctlError(
            f"{socket_path}: the daemon did not answer within {timeout_s:g} s"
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


def submit(socket_path: str, session: str | Path, out: str | Path | None = None) -> dict[str, Any]:
    """``session submit``: the session file and its scenario read here, their texts sent
    (the daemon opens no path a client names); the daemon's reply. ConfigError (one line)
    for a mistake in either file."""
    req: dict[str, Any] = {"cmd": "submit", **Submission.read(session).as_request()}
    if out is not None:
        req["out"] = os.path.abspath(out)
    return request(socket_path, req)
