"""Shared fixtures, the hypothesis profiles, and a guard against leaks.

CI (``CI=true``) runs hypothesis derandomized: the same examples on every run, so that a
green CI does not depend on luck. A case that a random run finds is kept in its test as an
``@example``. Locally the default profile explores new examples each run.
"""

from __future__ import annotations

import os
import threading
import time
import weakref
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from hypothesis import settings

from hilctl.config import HilctlConfig, load_config
from hilctl.experiments.simulate import with_overrides

ROOT = Path(__file__).resolve().parents[1]
pytest_plugins = ["pytester"]  # tests/unit/test_layering.py runs the leak guard on a leaking test

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")


@pytest.fixture
def nominal_config_path() -> Path:
    return ROOT / "config" / "scenarios" / "nominal.toml"


@pytest.fixture(scope="session")
def short_cfg() -> HilctlConfig:
    """The nominal scenario cut to 6 mm (1 200 cycles at 5 mm/s; replans, with the tissue
    identification, at 2 and 4 mm), seeds at 3 and 6 mm."""
    return with_overrides(
        load_config(ROOT / "config" / "scenarios" / "nominal.toml"),
        insertion={"depth_mm": 6.0},
        seeds={"depths_mm": [3.0, 6.0]},
        plan={"force_stop_depth_mm": 5.0},
    )


# ----------------------------------------------------------------------------- leaks
#: How long a test's threads and child processes may take to end after it (s).
LEAK_GRACE_S = float(os.environ.get("HILCTL_LEAK_GRACE_S", "5"))
_buses: weakref.WeakSet[can.BusABC] = weakref.WeakSet()
_bus_init = can.BusABC.__init__


def _tracking_init(self: can.BusABC, *args: object, **kwargs: object) -> None:
    _bus_init(self, *args, **kwargs)  # type: ignore[arg-type]
    _buses.add(self)


can.BusABC.__init__ = _tracking_init  # type: ignore[method-assign]


def _children() -> set[int]:
    """This process's live (not zombie) child processes, from /proc."""
    me, out = os.getpid(), set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[1]) == me:
            out.add(int(entry))
    return out


@pytest.fixture(autouse=True)
def no_leaks(request: pytest.FixtureRequest) -> Iterator[None]:
    """Fail a test that leaves a CAN bus open, a thread running or a child process alive
    (style.md §9). What a module- or session-scoped fixture holds was there before the
    test began and is not counted."""
    threads = set(threading.enumerate())
    buses = set(_buses)
    children = _children()
    yield
    end = time.monotonic() + LEAK_GRACE_S
    while True:
        extra_threads = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        extra_children = _children() - children
        if not (extra_threads or extra_children) or time.monotonic() > end:
            break
        time.sleep(0.05)
    open_buses = [b for b in _buses if b not in buses and not getattr(b, "_is_shutdown", True)]
    problems = []
    if open_buses:
        problems.append(f"{len(open_buses)} CAN bus(es) not shut down: {open_buses}")
    if extra_threads:
        problems.append(f"threads still running: {[t.name for t in extra_threads]}")
    if extra_children:
        problems.append(f"child processes still alive: {sorted(extra_children)}")
    for b in open_buses:  # do not let one test's leak fail the next
        b.shutdown()
    if problems:
        pytest.fail("leaked: " + "; ".join(problems))
