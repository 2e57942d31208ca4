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

ROOT = Path(__file__).resolve().parents[1]

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")


@pytest.fixture
def nominal_config_path() -> Path:
    return ROOT / "config" / "nominal.toml"
