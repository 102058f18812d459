"""``python -m aoa_rescue.cli``: the ``aoa-rescue`` command."""

import sys

from aoa_rescue.cli import main

sys.exit(main())
