"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def nominal_config_path() -> Path:
    return ROOT / "config" / "nominal.toml"
