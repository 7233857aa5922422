"""Shared test set-up."""

from __future__ import annotations

import os

from hypothesis import settings

# CI runs the same examples every time (no flaky discoveries in a gate);
# locally hypothesis explores new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
