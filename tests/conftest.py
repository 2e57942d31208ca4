"""Shared fixtures, and the hypothesis profiles.

CI (``CI=true``) runs hypothesis derandomized: the same examples on every run, so that a
green CI does not depend on luck. A case that a random run finds is kept in its test as an
``@example``. Locally the default profile explores new examples each run.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from hilctl.config import HilctlConfig, load_config
from hilctl.simulate import with_overrides

ROOT = Path(__file__).resolve().parents[1]

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")


@pytest.fixture
def nominal_config_path() -> Path:
    return ROOT / "config" / "nominal.toml"


@pytest.fixture(scope="session")
def short_cfg() -> HilctlConfig:
    """The nominal scenario cut to 6 mm (1 200 cycles at 5 mm/s; replans, with the tissue
    identification, at 2 and 4 mm), seeds at 3 and 6 mm."""
    return with_overrides(
        load_config(ROOT / "config" / "nominal.toml"),
        insertion={"depth_mm": 6.0},
        seeds={"depths_mm": [3.0, 6.0]},
        plan={"force_stop_depth_mm": 5.0},
    )
