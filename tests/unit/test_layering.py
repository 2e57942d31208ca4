"""The floors of the tree (style.md §1), held: each package imports only the floors below
it, the numerical core nothing that does I/O, no module is part of an import cycle, and an
import inside a function says why on its line (``# lazy: <reason>``: an optional or heavy
dependency, or a command loaded only when it runs).

The check reads the source (the imports of every module, module-level and in functions)
and is tested on a small tree made to break each rule."""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("hilctl", "firmware_sim")

#: Each floor of the product, lowest first; a module may import its own floor and those
#: below. firmware_sim sits beside control, above the shared floors only (it speaks the
#: protocol and reads the config; it knows nothing of the loop).
FLOORS: tuple[tuple[str, ...], ...] = (
    ("hilctl", "hilctl.errors", "hilctl.provenance"),
    ("hilctl.core", "hilctl.dbc", "hilctl.jsonout"),
    ("hilctl.config",),
    ("hilctl.io",),
    ("hilctl.control",),
    ("firmware_sim",),
    ("hilctl.recording",),
    ("hilctl.experiments",),
    ("hilctl.service",),
    ("hilctl.devtools",),
    ("hilctl.cli", "hilctl.__main__"),
)
#: What the numerical core may not import: anything that does I/O, or the layers above.
CORE_FORBIDDEN = (
    "can", "cantools", "serial", "socket", "selectors", "asyncio", "structlog", "matplotlib",
    "rich", "pydantic", "subprocess", "threading", "tty", "os",
)  # fmt: skip
#: The simulator's modules that must stay as pure as the core (its physics).
PURE_SIMULATOR = (
    "firmware_sim.needle_fe", "firmware_sim.drive", "firmware_sim.fbg_emulator",
    "firmware_sim.plant",
)  # fmt: skip
LAZY_MARK = "# lazy:"


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # what it imports (a module, resolved where the tree has it)
    line: int
    in_function: bool
    reason: bool  # the line says why (LAZY_MARK)


def modules(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """Every module of ``packages`` under ``root``, by dotted name."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports(root: Path, packages: tuple[str, ...] = PACKAGES) -> list[Import]:
    """Every import of every module (those under ``if TYPE_CHECKING:`` left out)."""
    known = modules(root, packages)
    out: list[Import] = []
    for name, path in known.items():
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        tree = ast.parse(text)
        _walk(tree, name, known, lines, out, in_function=False)
    return out


def _walk(node: ast.AST, name: str, known: dict[str, Path], lines: list[str],
          out: list[Import], in_function: bool) -> None:  # fmt: skip
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
            continue
        inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
        if isinstance(child, ast.Import | ast.ImportFrom):
            reason = LAZY_MARK in lines[child.lineno - 1]
            for target in _targets(child, known):
                out.append(Import(name, target, child.lineno, in_function, reason))
        _walk(child, name, known, lines, out, inner)


def _targets(node: ast.Import | ast.ImportFrom, known: dict[str, Path]) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def floor(module: str) -> int | None:
    """The floor of a module of the tree (the most specific prefix of FLOORS)."""
    best: tuple[int, int] | None = None
    for k, names in enumerate(FLOORS):
        for prefix in names:
            if _within(module, prefix) and (best is None or len(prefix) > best[1]):
                best = (k, len(prefix))
    return None if best is None else best[0]


def floor_violations(found: list[Import], known: dict[str, Path]) -> list[str]:
    out = []
    for imp in found:
        if imp.target not in known and not any(_within(imp.target, p) for p in PACKAGES):
            continue  # a third-party or standard module
        here, there = floor(imp.module), floor(imp.target)
        if here is not None and there is not None and there > here:
            out.append(f"{imp.module}:{imp.line} imports {imp.target} (a floor above)")
    return out


def core_violations(found: list[Import]) -> list[str]:
    out = []
    for imp in found:
        pure = _within(imp.module, "hilctl.core") or imp.module in PURE_SIMULATOR
        if not pure:
            continue
        if any(_within(imp.target, f) for f in CORE_FORBIDDEN):
            out.append(f"{imp.module}:{imp.line} imports {imp.target} (I/O in the core)")
        ours = any(_within(imp.target, p) for p in PACKAGES)
        allowed = ("hilctl.core", "hilctl.errors", "firmware_sim")
        if ours and not any(_within(imp.target, a) for a in allowed):
            out.append(f"{imp.module}:{imp.line} imports {imp.target} (the core stands alone)")
    return out


def simulator_violations(found: list[Import]) -> list[str]:
    """firmware_sim uses only hilctl's shared floors (the protocol, the config)."""
    shared = ("hilctl.core", "hilctl.io", "hilctl.config", "hilctl.errors", "hilctl.dbc")
    return [
        f"{imp.module}:{imp.line} imports {imp.target} (the simulator knows no controller)"
        for imp in found
        if _within(imp.module, "firmware_sim")
        and _within(imp.target, "hilctl")
        and not any(_within(imp.target, s) for s in shared)
    ]


def unexplained_lazy_imports(found: list[Import]) -> list[str]:
    return [
        f"{imp.module}:{imp.line} imports {imp.target} in a function without '{LAZY_MARK}'"
        for imp in found
        if imp.in_function and not imp.reason
    ]


def cycles(found: list[Import], known: dict[str, Path]) -> list[list[str]]:
    """The import cycles among the tree's modules (Tarjan's strongly connected components
    of more than one module, and modules that import themselves)."""
    graph: dict[str, set[str]] = {m: set() for m in known}
    for imp in found:
        if imp.target in known:
            graph[imp.module].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1 or v in graph[v]:
                out.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


# ----------------------------------------------------------------------------- the tree
FOUND = imports(ROOT)
KNOWN = modules(ROOT)


def test_each_floor_imports_only_the_floors_below_it() -> None:
    assert floor_violations(FOUND, KNOWN) == []


def test_every_module_of_the_tree_has_a_floor() -> None:
    assert [m for m in KNOWN if floor(m) is None] == []


def test_the_numerical_core_imports_nothing_that_does_io() -> None:
    assert core_violations(FOUND) == []


def test_the_simulator_uses_only_hilctls_shared_floors() -> None:
    assert simulator_violations(FOUND) == []


def test_no_module_is_part_of_an_import_cycle() -> None:
    assert cycles(FOUND, KNOWN) == []


def test_an_import_inside_a_function_says_why() -> None:
    assert unexplained_lazy_imports(FOUND) == []


# ----------------------------------------------------------------------------- the check
def test_the_check_finds_each_violation_in_a_tree_made_to_break_them(tmp_path: Path) -> None:
    files = {
        "hilctl/__init__.py": "",
        "hilctl/errors.py": "",
        "hilctl/core/__init__.py": "",
        "hilctl/core/needle.py": "import can\nfrom hilctl.config import models\n",
        "hilctl/config/__init__.py": "",
        "hilctl/config/models.py": "from hilctl.io import bus\n",
        "hilctl/io/__init__.py": "",
        "hilctl/io/bus.py": "from hilctl.config import models\n",
        "hilctl/control/__init__.py": "",
        "hilctl/control/loop.py": textwrap.dedent("""\
            def run():
                import numpy
                import scipy  # lazy: heavy, and only this path needs it
            """),
        "firmware_sim/__init__.py": "",
        "firmware_sim/node.py": "from hilctl.control import loop\n",
    }
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    found, known = imports(tmp_path), modules(tmp_path)
    assert floor_violations(found, known) == [
        "hilctl.config.models:1 imports hilctl.io.bus (a floor above)",
        "hilctl.core.needle:2 imports hilctl.config.models (a floor above)",
    ]
    assert core_violations(found) == [
        "hilctl.core.needle:1 imports can (I/O in the core)",
        "hilctl.core.needle:2 imports hilctl.config.models (the core stands alone)",
    ]
    assert simulator_violations(found) == [
        "firmware_sim.node:1 imports hilctl.control.loop (the simulator knows no controller)"
    ]
    assert cycles(found, known) == [["hilctl.config.models", "hilctl.io.bus"]]
    assert unexplained_lazy_imports(found) == [
        "hilctl.control.loop:2 imports numpy in a function without '# lazy:'"
    ]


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
