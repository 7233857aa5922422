"""``python -m lap_common.tools.cli``: the ``lap`` command with this interpreter."""

import sys

from lap_common.tools.cli import main

sys.exit(main())
