"""``python -m cospace.server.cli``."""

import sys

from cospace.server.cli import main

sys.exit(main())
