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
