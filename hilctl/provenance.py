"""Which hilctl made a result: its version and the git revision of its source, for every
run's meta.json, a recording's metadata and the figure files in docs/.

The revision comes from the package's metadata, which the build writes
(setuptools-scm: the version's local part, ``+g<hash>``, and ``.d<date>`` for a tree with
uncommitted changes), so that a wheel installed far from any checkout still says where it
came from. A source checkout (an editable install, whose metadata is as old as its install)
asks git for its HEAD first.
"""

from __future__ import annotations

import functools
import importlib.metadata
import re
import subprocess
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


@functools.cache
def version() -> str:
    """The installed version ("0.0.0" where hilctl runs from a tree that is not installed)."""
    try:
        return importlib.metadata.version("hilctl")
    except importlib.metadata.PackageNotFoundError:
        return "0.0.0"


def revision() -> str:
    """The source's git revision: the checkout's HEAD (with "-dirty" for uncommitted
    changes to tracked files), else the one the installed version names, else "unknown"."""
    return _checkout_revision() or _metadata_revision(version()) or "unknown"


def _metadata_revision(text: str) -> str:
    """The revision in a setuptools-scm version: ``0.1.dev3+g1a2b3c4`` → ``1a2b3c4``."""
    m = re.search(r"\+g([0-9a-f]{7,40})(\.d\d{8})?", text)
    if m is None:
        return ""
    return m.group(1) + ("-dirty" if m.group(2) else "")


@functools.cache
def _checkout_revision() -> str:
    if not (_PACKAGE.parent / ".git").exists():
        return ""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=_PACKAGE,
        )  # fmt: skip
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, cwd=_PACKAGE,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    rev = head.stdout.strip()
    if not rev or head.returncode != 0:
        return ""
    return rev + ("-dirty" if dirty.stdout.strip() else "")
