"""``lap health``: exit 0 when the named services answer their status query (a healthcheck).

compose.yaml's healthchecks run it in each container: a service is healthy when it answers
``lap/<cell>/status/<name>`` (its cell: ``LAP_CELL``; through the router, with the
container's credentials), not merely when its process runs. ``library``, the skill library
shared by every cell, is in no cell: it is asked ``lap/library/status/library``.
``--listener PORT`` is the router's own check: healthy only when a process of this
container holds the socket listening on PORT (with host networking, a router that another
stack started first on the same port would otherwise answer for ours).
"""

from __future__ import annotations

import argparse
import sys
import time

from lap_common.bus import keys
from lap_common.tools.cli.common import CommandError, SubParsers, open_client
from lap_common.tools.supervisor import listener_pids, port_open, unanswered


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "health",
        help="exit 0 when the named services answer their status query (healthchecks)",
        description=(
            "Asks each NAME's lap/<cell>/status/<NAME> (the cell: LAP_CELL; the skill library, "
            "NAME library, is in no cell: lap/library/status/library) through the router "
            "(LAP_ZENOH_CONNECT or --connect) and exits 0 when every one answered within "
            "--timeout, 1 naming those that did not. --listener PORT: also require that a "
            "process of this container (PID namespace) listens on PORT: the router "
            "container's check."
        ),
    )
    p.add_argument("names", nargs="*", metavar="NAME", help="services that must answer")
    p.add_argument("--connect", metavar="ENDPOINT", help="router endpoint (default from env)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="default: 5 s")
    p.add_argument("--listener", type=int, metavar="PORT", help="PORT must be ours")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.listener is not None:
        if not 0 < args.listener < 65536:
            raise CommandError(f"--listener {args.listener}: not a TCP port")
        if not listener_pids(args.listener):
            why = (
                "another process, not this container's, listens there"
                if port_open(args.listener)
                else "nothing listens there"
            )
            raise CommandError(f"port {args.listener} is not this container's: {why}")
    if not args.names:
        return 0
    names = list(args.names)
    # the library's status is in its own space, lap/library: a session of that namespace
    spaces = [(None, [n for n in names if n != keys.LIBRARY]),
              (keys.LIBRARY, [n for n in names if n == keys.LIBRARY])]  # fmt: skip
    deadline = time.monotonic() + args.timeout
    bad: dict[str, str] = {}
    for cell, group in spaces:
        if not group:
            continue
        session = open_client(args.connect, cell=cell)
        try:
            bad |= unanswered(session, group, max(deadline - time.monotonic(), 0.1))
        finally:
            session.close()  # type: ignore[no-untyped-call]
    if bad:
        raise CommandError("; ".join(f"{n}: {why}" for n, why in bad.items()))
    print("healthy: " + ", ".join(args.names), file=sys.stderr)
    return 0
