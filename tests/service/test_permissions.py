"""Who may command the end effector: the control socket is 0660 with the operators' group
(``[daemon] socket_group``) in a 0750 directory of that group, so that the kernel refuses a
client outside it; each request reaches the daemon with the peer's credentials
(SO_PEERCRED). The clients here are forked children that drop to ``nobody`` (with or without
the group), so that the kernel, not this code, does the refusing. Root only."""

from __future__ import annotations

import grp
import json
import os
import socket
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hilctl.service.control_socket import ControlServer, Peer
from hilctl.service.logs import get as get_log

NOBODY = 65534
GROUP = "users"

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="dropping to another uid needs root")


@pytest.fixture
def open_dir() -> Iterator[Path]:
    """A directory every user may pass through (pytest's own tmp is its owner's alone)."""
    path = Path(tempfile.mkdtemp(prefix="hilctl-perm-", dir="/tmp"))
    path.chmod(0o755)
    yield path
    for p in sorted(path.rglob("*"), reverse=True):
        p.rmdir() if p.is_dir() else p.unlink()
    path.rmdir()


def _as_nobody(sock: str, groups: list[int]) -> dict[str, Any]:
    """Connect to ``sock`` and ask for the status from a forked child running as nobody
    with ``groups``: what it got, or the errno of its refusal."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: drop, ask, say, and leave without pytest's teardown
        try:
            os.close(r)
            os.setgroups(groups)
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            try:
                c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                c.settimeout(5.0)
                c.connect(sock)
                c.sendall(b'{"cmd": "status"}\n')
                out = {"reply": json.loads(c.makefile().readline())}
            except OSError as err:
                out = {"errno": err.errno}
            os.write(w, json.dumps(out).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r) as f:
        text = f.read()
    os.waitpid(pid, 0)
    return json.loads(text)  # type: ignore[no-any-return]


def test_only_the_operators_group_reaches_the_socket_and_each_peer_is_known(
    open_dir: Path,
) -> None:
    try:
        gid = grp.getgrnam(GROUP).gr_gid
    except KeyError:
        pytest.skip(f"no group {GROUP!r} here")
    peers: list[Peer] = []

    def handler(line: bytes, peer: Peer) -> dict[str, Any]:
        peers.append(peer)
        return {"ok": True}

    path = open_dir / "run" / "hilctl.sock"
    server = ControlServer(path, handler, get_log("test"), group=GROUP)
    server.start()
    try:
        d, s = path.parent.stat(), path.stat()
        assert stat.S_IMODE(d.st_mode) == 0o750 and d.st_gid == gid
        assert stat.S_ISSOCK(s.st_mode) and stat.S_IMODE(s.st_mode) == 0o660
        assert s.st_gid == gid
        outsider = _as_nobody(str(path), groups=[])
        assert outsider == {"errno": 13}, outsider  # EACCES, from the kernel
        operator = _as_nobody(str(path), groups=[gid])
        assert operator == {"reply": {"ok": True}}, operator
        (peer,) = peers  # the outsider never reached the handler
        assert peer.uid == NOBODY and peer.pid > 0 and peer.pid != os.getpid()
    finally:
        server.close()
    assert not path.exists()


def test_an_unknown_socket_group_is_one_line(open_dir: Path) -> None:
    from hilctl.errors import HilctlError

    server = ControlServer(open_dir / "s.sock", lambda line, peer: {}, get_log("t"), group="nö")
    with pytest.raises(HilctlError, match="socket_group"):
        server.start()
