"""``python -m lap_common.cli``: the ``lap`` command with this interpreter."""

import sys

from lap_common.cli import main

sys.exit(main())
