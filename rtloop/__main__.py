"""``python -m rtloop`` is the same as the ``rtloop`` console script."""

import sys

from rtloop.cli import main

sys.exit(main())
