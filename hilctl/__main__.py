import sys

from hilctl.cli import main

sys.exit(main())
