"""CAN buses from config, through python-can (spec §5): ``socketcan``, ``udp_multicast``,
``virtual``. The one place that constructs a bus; services take a bus as an argument.

``udp_multicast`` defaults to the interface-local IPv6 group ff11:…, which never leaves the
host: python-can's own defaults (ff15:…, 239.74.163.2) reach the network and are refused.
"""

from __future__ import annotations

import can

from hilctl.config import CanConfig
from hilctl.errors import ConfigError, DeviceLostError

#: Interface-local (scope 1) IPv6 multicast group: frames stay on this host.
LOCAL_GROUP = "ff11:7079:7468:6f6e:6465:6d6f:6d63:6173"
_FORBIDDEN_GROUPS = ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", "239.74.163.2")


def make_bus(cfg: CanConfig) -> can.BusABC:
    """Open the configured bus; raises DeviceLostError if it cannot be opened."""
    try:
        if cfg.interface == "udp_multicast":
            group = cfg.channel or LOCAL_GROUP
            if group in _FORBIDDEN_GROUPS or not group.lower().startswith("ff11:"):
                raise ConfigError(
                    f"can.channel: {group} would leave this host; use an "
                    f"interface-local ff11: group such as {LOCAL_GROUP}"
                )
            return can.Bus(
                interface="udp_multicast", channel=group, port=cfg.udp_port, hop_limit=1, fd=False
            )
        if cfg.interface == "virtual":
            return can.Bus(
                interface="virtual", channel=cfg.channel or "hilctl", receive_own_messages=False
            )
        return can.Bus(
            interface="socketcan",
            channel=cfg.channel or "vcan0",
            bitrate=cfg.bitrate,
            receive_own_messages=False,
        )
    except (OSError, can.CanError, ValueError) as err:
        raise DeviceLostError(
            f"can: cannot open {cfg.interface} {cfg.channel or '(default)'}: {err}"
        ) from err
