"""The speech service: ``python -m services.speech`` (see services.speech.service)."""

from __future__ import annotations

import sys

from services.speech.service import main

if __name__ == "__main__":
    sys.exit(main())
