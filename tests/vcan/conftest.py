"""The vcan lane: real SocketCAN on vcan0. Skipped, with the reason, where vcan0 is not
reachable; ``tools/vcan-vm -- .venv/bin/python -m pytest tests/vcan`` runs it in a QEMU
guest whose kernel has CAN (``.ci/run`` does)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest


def vcan_reason() -> str:
    """ "" if vcan0 is usable here, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as err:
        return f"no SocketCAN in this kernel ({err.strerror}); run: tools/vcan-vm -- {_cmd()}"
    try:
        s.bind(("vcan0",))
    except OSError as err:
        return f"vcan0 not up ({err.strerror}); run: tools/vcan-vm -- {_cmd()}"
    finally:
        s.close()
    return ""


def _cmd() -> str:
    return ".venv/bin/python -m pytest tests/vcan"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    reason = vcan_reason()
    if not reason:
        return
    if os.environ.get("VCAN_REQUIRED"):  # .ci/run's VM lane: a skip would hide a broken lane
        raise pytest.UsageError(f"VCAN_REQUIRED is set but vcan0 is not usable: {reason}")
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.skip(reason=reason))
