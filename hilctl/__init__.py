"""hilctl: hardware-in-the-loop control of corrective-force needle steering."""

__version__ = "0.1.0"
