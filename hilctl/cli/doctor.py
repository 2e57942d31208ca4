"""``hilctl doctor``: the rig checked before a needle moves, one line a check."""

from __future__ import annotations

import argparse
from pathlib import Path

from hilctl.cli.common import load_config, print_json
from hilctl.errors import ConfigError

#: The service's config, where the unit installs it: the doctor's default.
INSTALLED_CONFIG = Path("/etc/hilctl/hilctl.toml")


def cmd_doctor(args: argparse.Namespace) -> int:
    from hilctl.service.doctor import doctor, passed  # lazy: loaded when the command runs

    cfg = load_config(config_path(args.config))
    checks = doctor(cfg)
    ok = passed(checks)
    if args.json:
        print_json({"ok": ok, "checks": [c.as_dict() for c in checks]})
    else:
        for c in checks:
            print(c.line())
        failed = [c for c in checks if c.required and not c.ok]
        print("all required checks pass" if ok else f"{len(failed)} required check(s) failed")
    return 0 if ok else 1


def config_path(path: str | None) -> Path:
    """The rig's config: ``--config``, else the installed one."""
    if path:
        return Path(path)
    if INSTALLED_CONFIG.exists():
        return INSTALLED_CONFIG
    raise ConfigError(f"no --config, and no {INSTALLED_CONFIG}: give the rig's config")
