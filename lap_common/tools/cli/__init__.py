"""The ``lap`` command line: one sub-command per module, registered below."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence

from lap_common import __version__
from lap_common.tools.cli.common import CommandError

#: The sub-commands: one module each in lap_common.tools.cli, with ``register(sub)``.
COMMANDS = (
    "adapt",
    "bench",
    "commands",
    "compose",
    "demo",
    "example",
    "health",
    "look",
    "mic",
    "router",
    "schemas",
    "secure",
    "session",
    "skills",
    "speaker",
    "status",
    "transcribe",
    "up",
)

Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lap",
        description="LAP: teach a robot by demonstration, correct it by hand and voice, produce.",
    )
    parser.add_argument("--version", action="version", version=f"lap {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"lap_common.tools.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    handler: Handler = args.handler
    try:
        return handler(args)
    except CommandError as exc:
        print(f"lap {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"lap {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (e.g. `| head`); nothing left to say.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
