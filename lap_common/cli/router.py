"""``lap router``: an embedded Zenoh router (router mode, listening on 127.0.0.1)."""

from __future__ import annotations

import argparse
import logging

import zenoh

from lap_common.cli.common import CommandError, SubParsers
from lap_common.runtime import Service
from lap_common.zenoh_config import DEFAULT_ENDPOINT, ConfigError, get_json, router_config

log = logging.getLogger(__name__)


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "router",
        help="run the Zenoh router (router mode) until Ctrl-C",
        description=(
            "An embedded Zenoh router using config/zenoh-router.json5 (the file zenohd uses "
            "in compose). Multicast scouting is off. It holds the liveliness token "
            "lap/alive/router and answers lap/status/router."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default from the config, {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--config", metavar="FILE", help="router config file (json5)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if not args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    try:
        cfg = router_config(args.listen, file=args.config)
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    listen = get_json(cfg, "listen/endpoints")
    service = Service("router", config=cfg)
    try:
        service.open()
        log.info("router %s listening on %s", service.session.zid(), listen)
        service.run()
    except zenoh.ZError as exc:
        raise CommandError(f"cannot start the router on {listen}: {exc}") from None
    except KeyboardInterrupt:  # SIGINT before run() took over the signal: same clean stop
        pass
    finally:
        service.close()
    return 0
