"""Installed as the lab does (issue 12): a wheel built from this tree, installed into a
fresh venv outside the checkout, used from another directory. ``hilctl simulate`` on a
short config, a one-group ``session run`` whose config path is relative to the session
file, and ``hilctl daemon`` beside ``python -m firmware_sim`` until READY=1. The systemd
unit is checked with ``systemd-analyze verify`` against that install.

Slow (a venv and its dependencies: about a minute with pip's cache warm).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _clean_env() -> dict[str, str]:
    """No PYTHONPATH and no virtualenv of the test run: the venv sees only what it has."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A venv with the wheel built from this tree installed into it."""
    base = tmp_path_factory.mktemp("install")
    # Built from a copy of the tree: an in-tree build leaves build/ behind, whose stale
    # files a later wheel would carry. Its .git goes along: the build takes the version and
    # the revision from it, as a build from the lab's clone does.
    source = base / "source"
    # symlinks=True: config/can/hilctl.dbc is a link in git, and a copy that followed it
    # would be a type change, which makes the build's revision "dirty".
    shutil.copytree(
        ROOT,
        source,
        symlinks=True,
        ignore=shutil.ignore_patterns(".venv", "build", "dist", "*.egg-info", "runs",
                                      "__pycache__", ".*_cache", ".hypothesis"),
    )  # fmt: skip
    wheels = base / "wheels"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(source)],
        capture_output=True, text=True, timeout=600, cwd=base, env=_clean_env(),
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("hilctl-*.whl")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = subprocess.run(
        [str(venv / "bin" / "pip"), "install", "-q", str(wheel)],
        capture_output=True, text=True, timeout=1200, cwd=base, env=_clean_env(),
    )  # fmt: skip
    assert pip.returncode == 0, pip.stderr
    yield venv


def _run(
    venv: Path, *args: str, cwd: Path, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    exe = args[0] if args[0].startswith("/") else str(venv / "bin" / args[0])
    return subprocess.run(
        [exe, *args[1:]], capture_output=True, text=True, timeout=timeout, cwd=cwd,
        env=_clean_env(),
    )  # fmt: skip


def _short_config(where: Path, extra: str = "") -> Path:
    path = where / "short.toml"
    path.write_text(
        "[insertion]\ndepth_mm = 4.0\n[seeds]\ndepths_mm = [2.0, 4.0]\n"
        "[plan]\nforce_stop_depth_mm = 3.0\n" + extra,
        encoding="utf-8",
    )
    return path


def test_the_wheel_holds_the_package_and_its_dbc(installed: Path, tmp_path: Path) -> None:
    code = "import hilctl, hilctl.dbc as p; print(hilctl.__file__); print(len(p.dbc_text()))"
    out = _run(installed, "python", "-c", code, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    where, size = out.stdout.split()
    assert where.startswith(str(installed)) and int(size) > 1000  # not this checkout's copy


def test_simulate_and_a_session_from_another_directory(installed: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "lab"
    (elsewhere / "scenarios").mkdir(parents=True)
    _short_config(elsewhere / "scenarios")
    out = _run(installed, "hilctl", "simulate", "scenarios/short.toml", "--json", cwd=elsewhere)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["state"] == "done" and result["cycles"] == 800
    # A session whose config path is relative to the session file, run from elsewhere.
    sessions = elsewhere / "sessions"
    sessions.mkdir()
    (sessions / "one.toml").write_text(
        '[session]\nname = "one"\nconfig = "../scenarios/short.toml"\nrepetitions = 1\n'
        '[[groups]]\nname = "RL-APID"\ncontroller = "rl-apid"\n',
        encoding="utf-8",
    )
    out = _run(
        installed, "hilctl", "session", "run", str(sessions / "one.toml"), "--out", "runs",
        "--jobs", "1", cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    (root,) = (tmp_path / "runs").iterdir()
    summary = json.loads((root / "summary.json").read_text(encoding="utf-8"))
    assert summary["complete_runs"] == 1 and (root / "report.md").exists()
    meta = json.loads((root / "rl-apid-01" / "meta.json").read_text(encoding="utf-8"))
    # Installed, far from any checkout: the revision the wheel was built from, from its
    # metadata (dirty if the tree had uncommitted changes to tracked files).
    head = _git("rev-parse", "HEAD")
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no"))
    revision, _, mark = meta["git_revision"].partition("-")
    assert len(revision) >= 7 and head.startswith(revision), (meta["git_revision"], head)
    assert mark == ("dirty" if dirty else ""), meta["git_revision"]
    assert meta["hilctl_version"] != "0.0.0"


def _git(*args: str) -> str:
    out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
    return out.stdout.strip()


def test_the_daemon_beside_firmware_sim_reaches_ready(installed: Path, tmp_path: Path) -> None:
    etc = tmp_path / "etc"
    etc.mkdir()
    cfg = _short_config(
        etc,
        f'[can]\ninterface = "udp_multicast"\nudp_port = {random.randint(40000, 60000)}\n'
        f'[demodulator]\nkind = "hyperion"\ntcp_port = {_free_tcp_port()}\n'
        # Relative to this config file: etc/run/hilctl.sock, runs/.
        '[daemon]\nsocket_path = "run/hilctl.sock"\nout_dir = "../runs"\n'
        "realtime_priority = 0\nlock_memory = false\n",
    )
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.settimeout(0.5)
    env = {**_clean_env(), "NOTIFY_SOCKET": str(tmp_path / "notify.sock")}
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [
                    str(installed / "bin" / "python"),
                    "-m",
                    "firmware_sim",
                    "--config",
                    str(cfg),
                    "--clock",
                    "realtime",
                ],
                cwd=tmp_path,
                env=_clean_env(),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
        procs.append(
            subprocess.Popen(
                [str(installed / "bin" / "hilctl"), "daemon", "--config", "etc/short.toml"],
                cwd=tmp_path,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
        messages: list[str] = []
        end = time.monotonic() + 120
        while time.monotonic() < end and not any("READY=1" in m for m in messages):
            with contextlib.suppress(TimeoutError):
                messages.append(notify.recv(4096).decode())
            for p in procs:
                assert p.poll() is None, p.communicate()[1]
        assert any("READY=1" in m for m in messages), messages
        assert (etc / "run" / "hilctl.sock").exists()
        status = _run(installed, "hilctl", "session", "status", "--config", str(cfg), cwd=tmp_path)
        assert json.loads(status.stdout)["state"] == "idle", status
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
        notify.close()
    assert procs[1].returncode == 0


def test_the_systemd_unit_verifies_against_the_install(installed: Path, tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        if os.environ.get("CI"):
            pytest.fail("CI: systemd-analyze is missing (.ci/run installs Debian's systemd)")
        pytest.skip("systemd-analyze is not installed here")
    unit = (ROOT / "config" / "systemd" / "hilctl.service").read_text(encoding="utf-8")
    assert "ExecStart=/opt/hilctl/.venv/bin/hilctl " in unit  # the documented install path
    unit = unit.replace("/opt/hilctl/.venv/bin/hilctl", str(installed / "bin" / "hilctl"))
    (tmp_path / "hilctl.service").write_text(unit, encoding="utf-8")
    out = subprocess.run(
        [analyze, "verify", str(tmp_path / "hilctl.service")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "hilctl.service" not in out.stderr, out.stderr  # no warning about the unit
    # Locked down: a dedicated user with two capabilities, the filesystem read-only but its
    # state, the system calls of a service, its address families, and the rest that does
    # not break it. systemd's own score of the unit (0 best, 10 worst).
    score = subprocess.run(
        [analyze, "security", "--offline=yes", str(tmp_path / "hilctl.service")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    overall = re.search(r"Overall exposure level for hilctl\.service: ([0-9.]+)", score.stdout)
    assert overall is not None, score.stdout[-2000:] + score.stderr
    print(f"systemd-analyze security: {overall.group(1)}")
    assert float(overall.group(1)) <= 2.5, score.stdout
