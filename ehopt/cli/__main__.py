"""``python -m ehopt.cli``: the same entry point as the ``ehopt`` command."""

import sys

from ehopt.cli import main

sys.exit(main())
