"""``python -m core``: the CVR command line (see :mod:`core.cli`)."""

import sys

from .cli.commands import main

sys.exit(main())
