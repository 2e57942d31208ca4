"""style.md §1: the numerical core imports nothing that does I/O."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "can",
    "cantools",
    "serial",
    "socket",
    "selectors",
    "asyncio",
    "structlog",
    "matplotlib",
    "rich",
    "pydantic",
    "subprocess",
    "threading",
    "tty",
    "os",
    "hilctl.config",
    "hilctl.cli",
    "firmware_sim.demodulator",
    "firmware_sim.node",
}
CORE_FILES = [
    *sorted((ROOT / "hilctl" / "core").glob("*.py")),
    ROOT / "firmware_sim" / "needle_fe.py",
    ROOT / "firmware_sim" / "drive.py",
    ROOT / "firmware_sim" / "fbg_emulator.py",
    ROOT / "firmware_sim" / "plant.py",
]


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: p.name)
def test_core_module_has_no_io_imports(path: Path) -> None:
    bad = {n for n in _imports(path) for f in FORBIDDEN if n == f or n.startswith(f + ".")}
    assert not bad, f"{path.name} imports {sorted(bad)}"


@pytest.mark.parametrize(
    "path", sorted((ROOT / "hilctl" / "core").glob("*.py")), ids=lambda p: p.name
)
def test_core_imports_nothing_of_hilctl_outside_core_and_errors(path: Path) -> None:
    """The numerical core stands alone: of hilctl it may import only hilctl.core and
    hilctl.errors (not the loop, the config models, the protocol...)."""
    ours = {n for n in _imports(path) if n == "hilctl" or n.startswith("hilctl.")}
    bad = {n for n in ours if not (n.startswith("hilctl.core") or n == "hilctl.errors")}
    assert not bad, f"{path.name} imports {sorted(bad)}"


def test_the_layering_check_sees_a_violation(tmp_path: Path) -> None:
    """The two checks above, on a module that breaks both."""
    bad = tmp_path / "bad.py"
    bad.write_text("import can\nfrom hilctl.control.loop import ControlLoop\n", encoding="utf-8")
    assert _imports(bad) == {"can", "hilctl.control.loop"}


def test_the_leak_guard_fails_a_test_that_leaks(
    pytester: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    """conftest.py's no_leaks: a test that leaves a bus open, a thread running or a child
    process alive errors; one that cleans up passes."""
    monkeypatch.setenv("HILCTL_LEAK_GRACE_S", "0.5")
    pytester.makeconftest((ROOT / "tests" / "conftest.py").read_text(encoding="utf-8"))
    pytester.makepyfile(
        test_leaks="""
import subprocess, threading
import can

KEPT = []

def test_bus():  # still referenced, never shut down (a dropped one is shut by its __del__)
    KEPT.append(can.Bus(interface="virtual", channel="leak"))

def test_thread():
    threading.Thread(target=threading.Event().wait, args=(3.0,), daemon=True).start()

def test_process():
    subprocess.Popen(["sleep", "3"])

def test_clean():
    bus = can.Bus(interface="virtual", channel="clean")
    bus.shutdown()
    p = subprocess.Popen(["true"])
    p.wait()
"""
    )
    run = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rE")
    errors = {ln.split("::")[1].split()[0] for ln in run.outlines if ln.startswith("ERROR")}
    assert errors == {"test_bus", "test_thread", "test_process"}, run.outlines
    assert run.parseoutcomes().get("passed") == 4


def _package_imports(where: str) -> dict[str, set[str]]:
    """Every module under ``where`` (a folder of the tree) → the modules it imports."""
    return {str(p.relative_to(ROOT)): _imports(p) for p in sorted((ROOT / where).rglob("*.py"))}


def _of(names: set[str], *prefixes: str) -> set[str]:
    return {n for n in names for f in prefixes if n == f or n.startswith(f + ".")}


#: The product that runs on the lab PC's control path: it never reaches into the harness.
PRODUCT = ("hilctl/core", "hilctl/io", "hilctl/control")
HARNESS = ("firmware_sim", "hilctl.experiments", "hilctl.devtools", "hilctl.service", "hilctl.cli")


@pytest.mark.parametrize("where", PRODUCT)
def test_the_control_path_imports_no_harness(where: str) -> None:
    bad = {m: _of(i, *HARNESS) for m, i in _package_imports(where).items()}
    bad = {m: sorted(i) for m, i in bad.items() if i}
    assert not bad, bad
    for name in ("config.py", "errors.py"):
        assert not _of(_imports(ROOT / "hilctl" / name), *HARNESS), name


def test_firmware_sim_uses_only_hilctls_shared_layers() -> None:
    """The simulator speaks the protocol and reads the shared config sections; it knows
    nothing of the controller (its loop, service, experiments)."""
    allowed = ("hilctl.core", "hilctl.io", "hilctl.config", "hilctl.errors")
    for module, names in _package_imports("firmware_sim").items():
        ours = _of(names, "hilctl")
        assert ours <= _of(ours, *allowed), (module, sorted(ours - _of(ours, *allowed)))


def test_experiments_never_import_the_service_or_the_cli() -> None:
    for module, names in _package_imports("hilctl/experiments").items():
        assert not _of(names, "hilctl.service", "hilctl.cli", "hilctl.devtools"), module
