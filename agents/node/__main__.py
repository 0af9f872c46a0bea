"""``python -m agents.node``: an agent process, the same as ``drhcc agent``."""

import sys

from agents.node.cli import main

sys.exit(main())
