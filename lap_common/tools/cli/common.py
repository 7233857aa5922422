"""Pieces shared by the sub-commands."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any


class CommandError(Exception):
    """A user-facing error: printed as one line on stderr, exit status 1."""


def print_json(obj: Any) -> None:
    """Write one JSON object on stdout (NaN/inf are not JSON: refuse them)."""
    json.dump(obj, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")


if TYPE_CHECKING:
    SubParsers = argparse._SubParsersAction[argparse.ArgumentParser]
else:
    SubParsers = argparse._SubParsersAction
