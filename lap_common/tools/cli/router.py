"""``lap router``: an embedded Zenoh router (router mode, listening on 127.0.0.1)."""

from __future__ import annotations

import argparse
import logging

import zenoh

from lap_common.bus.runtime import Service
from lap_common.bus.zenoh_config import DEFAULT_ENDPOINT, ConfigError, get_json, router_config
from lap_common.tools.cli.common import CommandError, SubParsers

log = logging.getLogger(__name__)


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "router",
        help="run the Zenoh router (router mode) until Ctrl-C",
        description=(
            "An embedded Zenoh router using config/zenoh-router.json5 (the file zenohd uses "
            "in compose). Multicast scouting is off. It holds the liveliness token "
            "lap/alive/router and answers lap/status/router. --secure: sessions must "
            "authenticate with a user/password of the dictionary file and LAP's access "
            "control applies (default deny; `lap secure policy`)."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default from the config, {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--config", metavar="FILE", help="router config file (json5)")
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


def run(args: argparse.Namespace) -> int:
    if not args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    try:
        if args.dictionary and not args.secure:
            raise CommandError("--dictionary needs --secure")
        cfg = router_config(
            args.listen, file=args.config, secure=args.secure, dictionary_file=args.dictionary
        )
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    listen = get_json(cfg, "listen/endpoints")
    service = Service("router", config=cfg)
    try:
        service.open()
        log.info(
            "router %s listening on %s%s",
            service.session.zid(),
            listen,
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
