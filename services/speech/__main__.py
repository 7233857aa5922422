"""The speech service: ``python -m services.speech`` (see lap_common.speech.service)."""

from __future__ import annotations

import sys

from lap_common.speech.service import main

if __name__ == "__main__":
    sys.exit(main())
