"""``python -m ground``: the same as ``edge-ground``."""

import sys

from ground.cli import main

sys.exit(main())
