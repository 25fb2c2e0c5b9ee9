"""``python -m server.cli``: the ``tweezers`` command."""

import sys

from . import main

sys.exit(main())
