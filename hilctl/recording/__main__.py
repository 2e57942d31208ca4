"""``python -m hilctl.recording FD [LIVE_JSON]``: the recorder process (:mod:`.writer`)."""

import sys

from hilctl.recording.writer import main

sys.exit(main())
