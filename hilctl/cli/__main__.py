"""``python -m hilctl.cli``: the same as ``hilctl``."""

import sys

from hilctl.cli import main

sys.exit(main())
