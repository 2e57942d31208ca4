"""Configuration: TOML files validated by pydantic (spec §7, style.md §7).

- :mod:`.models`: the sections and :class:`HilctlConfig`, every key with its nominal default;
- :mod:`.checks`: the rules that span keys, and the DBC's ranges;
- :mod:`.load`: reading a file, and the one-line errors.
"""

from hilctl.config.load import (
    config_from_text,
    describe_error,
    first_error,
    load_config,
    parse_config,
    parse_toml,
    read_text,
    read_toml,
    validated,
)
from hilctl.config.models import (
    CONTROLLER_NAMES,
    SIMULATOR_SECTIONS,
    CanConfig,
    ControllerName,
    DaemonConfig,
    HilctlConfig,
    Strategy,
)

__all__ = [
    "CONTROLLER_NAMES",
    "SIMULATOR_SECTIONS",
    "CanConfig",
    "ControllerName",
    "DaemonConfig",
    "HilctlConfig",
    "Strategy",
    "config_from_text",
    "describe_error",
    "first_error",
    "load_config",
    "parse_config",
    "parse_toml",
    "read_text",
    "read_toml",
    "validated",
]
