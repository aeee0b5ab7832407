"""``python -m vispos.cli``: the same as the ``vispos`` command."""

import sys

from vispos.cli import main

sys.exit(main())
