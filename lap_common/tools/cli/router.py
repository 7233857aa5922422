"""``lap router``: an embedded Zenoh router (router mode, listening on 127.0.0.1)."""

from __future__ import annotations

import argparse
import logging
import resource

import zenoh

from lap_common.bus.messages import is_name
from lap_common.bus.runtime import Service
from lap_common.bus.zenoh_config import DEFAULT_ENDPOINT, ConfigError, get_json, router_config
from lap_common.tools.cli.common import CommandError, SubParsers, add_cell_argument, use_cell
from lap_common.tools.cli.up import SECURE_PEERING
from lap_common.tools.supervisor import busy_endpoints

log = logging.getLogger(__name__)


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "router",
        help="run the Zenoh router (router mode) until Ctrl-C",
        description=(
            "An embedded Zenoh router using config/zenoh-router.json5 (the file zenohd uses "
            "in compose). Multicast scouting is off. --peer: routers on other hosts to join "
            "(explicit endpoints; services on any host then reach each other). It routes "
            "every cell; its own session is "
            "in --cell's: it holds the liveliness token lap/<cell>/alive/router and answers "
            "lap/<cell>/status/router. --secure: sessions must "
            "authenticate with a user/password of the dictionary file and LAP's access "
            "control applies (default deny; `lap secure policy`), for every cell with users in "
            "the dictionary."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default from the config, {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--peer",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another host's router to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; "
        "retried until it answers and after the link is lost; no scouting)",
    )
    p.add_argument(
        "--name",
        default="router",
        help="the name of its token and status, lap/<cell>/alive/NAME (default router; with "
        "a router per host give each its own, e.g. router-a, or `lap status` sees their "
        "replies conflict)",
    )
    p.add_argument("--config", metavar="FILE", help="router config file (json5)")
    add_cell_argument(p, "the cell of the router's own token and status")
    p.add_argument(
        "--secure",
        action="store_true",
        help="require user/password authentication and apply LAP's access control "
        "(roles in lap_common.bus.security)",
    )
    p.add_argument(
        "--dictionary",
        metavar="FILE",
        help="with --secure: the user:password file (mode 0600; default "
        "LAP_ZENOH_DICTIONARY_FILE, else $LAP_DATA_DIR/secrets/users.txt)",
    )
    p.set_defaults(handler=run)


#: Open files the router needs beyond its pending handshakes: sessions, logs, libraries.
FILES_MARGIN = 1024


def raise_open_files(accept_pending: int) -> int:
    """Raise this process's soft RLIMIT_NOFILE to its hard limit; the soft limit now.

    The router keeps up to ``accept_pending`` links in the handshake (config/zenoh-router
    .json5); with fewer descriptors than that an idle flood exhausts them before the
    pending bound, and accept() fails for everyone, logins included (issue 17, V5). A
    warning says so when the hard limit is too low.
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError) as exc:
            log.warning("cannot raise the open-files limit from %d to %d: %s", soft, target, exc)
    need = accept_pending + FILES_MARGIN
    if soft < need:
        log.warning(
            "open-files limit %d < %d (transport/unicast/accept_pending %d + %d): an idle "
            "connection flood can exhaust descriptors before the pending bound; raise it "
            "(ulimit -n)",
            soft, need, accept_pending, FILES_MARGIN,
        )  # fmt: skip
    return soft


def run(args: argparse.Namespace) -> int:
    if not args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    use_cell(args)
    try:
        if args.dictionary and not args.secure:
            raise CommandError("--dictionary needs --secure")
        if args.secure and args.peer:
            raise CommandError(SECURE_PEERING)
        if not is_name(args.name):
            raise CommandError(
                f"--name {args.name!r}: not a name (letters, digits, _ . -, at most 64)"
            )
        cfg = router_config(
            args.listen,
            file=args.config,
            secure=args.secure,
            dictionary_file=args.dictionary,
            peers=args.peer,
        )
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    listen = get_json(cfg, "listen/endpoints")
    busy = busy_endpoints([str(ep) for ep in listen] if isinstance(listen, list) else [])
    if busy:
        raise CommandError(
            f"{', '.join(busy)} is already in use by another process (another router?): "
            "stop it or listen elsewhere (--listen); this router does not start"
        )
    pending = get_json(cfg, "transport/unicast/accept_pending")
    raise_open_files(int(pending) if isinstance(pending, int) else 0)
    service = Service(args.name, config=cfg)
    try:
        service.open()
        log.info(
            "%s %s listening on %s%s%s",
            args.name,
            service.session.zid(),
            listen,
            f", peering with {args.peer}" if args.peer else "",
            " (secure: user/password + access control)" if args.secure else "",
        )
        service.run()
    except zenoh.ZError as exc:
        raise CommandError(f"cannot start the router on {listen}: {exc}") from None
    except KeyboardInterrupt:  # SIGINT before run() took over the signal: same clean stop
        pass
    finally:
        service.close()
    return 0
