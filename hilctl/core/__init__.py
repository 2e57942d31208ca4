"""The numerical core: needle model, reverse model, planner.

Modules here import numpy and scipy and nothing that does I/O (no can, serial, socket,
structlog, matplotlib); ``tests/unit/test_layering.py`` checks it.
"""
