"""``python -m mreg``: the ``mreg`` command (``mreg.cli``)."""

import sys

from mreg.cli import main

sys.exit(main())
