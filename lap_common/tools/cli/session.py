"""``lap session``: a fresh session id, printed or written to a file (compose's start)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lap_common.bus import session as sessions
from lap_common.tools.cli.common import CommandError, SubParsers


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "session",
        help="print (or --write) a new session id: one recording per run of the stack",
        description=(
            "Prints a new session id (20261213T011500Z-3fa2c1), or LAP_SESSION if it is set "
            "(an explicit id). --write FILE also writes it there atomically: compose's "
            "one-shot `session` service does that at every `docker compose up`, and the "
            "services, started after it, read it from LAP_SESSION_FILE. While a process "
            "that read FILE still runs (it holds FILE.lock), --write keeps FILE's id and "
            "prints it: one session per lifetime of the stack."
        ),
    )
    p.add_argument("--write", metavar="FILE", help="also write the id to FILE")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    sid = os.environ.get(sessions.SESSION_VAR)
    if not sid and args.write and sessions.session_in_use(Path(args.write)):
        try:
            running = sessions.read_session_file(Path(args.write))
        except (OSError, ValueError):
            running = None
        if running:
            print(f"lap session: {running} is still in use by running services: kept",
                  file=sys.stderr)  # fmt: skip
            print(running, flush=True)
            return 0
    sid = sid or sessions.new_session_id()
    try:
        sessions.check_session_id(sid)
        if args.write:
            sessions.write_session_file(Path(args.write), sid)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    except OSError as exc:
        raise CommandError(f"cannot write {args.write}: {exc.strerror}") from None
    print(sid, flush=True)
    return 0
