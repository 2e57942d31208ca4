"""hilctl: hardware-in-the-loop control of corrective-force needle steering."""

from hilctl.provenance import version

__version__ = version()
