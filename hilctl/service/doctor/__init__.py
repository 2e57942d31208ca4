"""``hilctl doctor``: what is wrong with the rig before a needle moves. One check a line,
each with what to do when it fails; required checks decide the exit status, warnings (a lab
could still run) do not.

- :mod:`.bus`: the CAN interface, the DBC's frames, the end effector's heartbeat, identity
  and latched faults;
- :mod:`.demodulator`: the demodulator's frames, their rate, every grating in its band, and
  the tip of the needle at rest;
- :mod:`.host`: the calibration, real time (FIFO, memory lock, the kernel, the CPUs), the
  disk.

The doctor listens; it sends nothing but an IdentityRequest, and no heartbeat (one it then
stopped would latch the end effector's heartbeat fault).
"""

from __future__ import annotations

from hilctl.config import HilctlConfig
from hilctl.service.doctor.bus import bus_checks
from hilctl.service.doctor.checks import Check, passed
from hilctl.service.doctor.demodulator import demodulator_checks
from hilctl.service.doctor.host import host_checks

__all__ = ["Check", "doctor", "passed"]


def doctor(cfg: HilctlConfig) -> list[Check]:
    """Every check, in the order a lab engineer goes through the rig."""
    heard = bus_checks(cfg)
    return [*heard.checks, *demodulator_checks(cfg, heard.depth_mm), *host_checks(cfg)]
