"""Pieces shared by the sub-commands."""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any


class CommandError(Exception):
    """A user-facing error: printed as one line on stderr, exit status 1."""


def print_json(obj: Any) -> None:
    """Write one JSON object on stdout (NaN/inf are not JSON: refuse them)."""
    json.dump(obj, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")


if TYPE_CHECKING:
    import zenoh

    SubParsers = argparse._SubParsersAction[argparse.ArgumentParser]
else:
    SubParsers = argparse._SubParsersAction


def add_cell_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--cell NAME``: the robot cell the command works in (default ``LAP_CELL``, else
    ``default``)."""
    p.add_argument(
        "--cell",
        metavar="NAME",
        help=f"{what} (default: LAP_CELL, else 'default'); a name: letters, digits, _ . -",
    )


def use_cell(args: argparse.Namespace) -> str:
    """The command's cell (``--cell``, ``LAP_CELL``, ``default``), validated, and set as
    ``LAP_CELL`` for everything this process opens or starts."""
    from lap_common.bus import keys

    try:
        cell = keys.check_cell(args.cell) if args.cell is not None else keys.current_cell()
    except keys.CellError as exc:
        raise CommandError(f"--cell: {exc}" if args.cell is not None else str(exc)) from None
    os.environ[keys.CELL_VAR] = cell
    return cell


def open_failed(connect: Sequence[str], env: Mapping[str, str] | None = None) -> str:
    """Why no session opened to ``connect``: nothing listens, or a router listens but
    refused the login (issue 16, item 5; issue 17, D4: a secure router refuses missing
    or wrong credentials by closing the link, which zenoh reports as "Unable to
    connect", the same as no router at all). ``env``: the credentials tried (default: this
    process's environment)."""
    where = ", ".join(connect)
    listening = [ep for ep in connect if ep.startswith("tcp/") and tcp_listens(ep[4:])]
    if not listening:
        return f"cannot reach the Zenoh router at {where} (start it with `lap up` or `lap router`)"
    at = ", ".join(listening)
    user = (os.environ if env is None else env).get("LAP_ZENOH_USER")
    if user is None:
        return (
            f"authentication refused: the Zenoh router at {at} runs but refused the session "
            "without credentials (it is a secure router: set LAP_ZENOH_USER and "
            "LAP_ZENOH_PASSWORD_FILE as `lap up --secure` prints them)"
        )
    return (
        f"authentication refused: the Zenoh router at {at} runs but refused the login as "
        f"{user!r}: wrong user or password (LAP_ZENOH_USER, LAP_ZENOH_PASSWORD_FILE), a "
        "user of a cell the router was started without, or not LAP's secure router"
    )


def open_client(connect: str | Sequence[str] | None, *, cell: str | None = None) -> zenoh.Session:
    """A client session to ``connect`` (an endpoint or several), else to the configured
    router (``ZENOH_CONFIG``, ``LAP_ZENOH_CONNECT``); ``cell``: the session's namespace, as
    :func:`lap_common.bus.zenoh_config.client_config` takes it. A bad configuration or a
    session that does not open is a :class:`CommandError` saying why (:func:`open_failed`:
    nothing listens, or the router refused the login)."""
    import zenoh

    from lap_common.bus.zenoh_config import ConfigError, client_config, connect_endpoints

    endpoints = [connect] if isinstance(connect, str) else list(connect or ()) or None
    try:
        cfg = client_config(endpoints, cell=cell)
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    try:
        return zenoh.open(cfg)
    except zenoh.ZError:
        try:
            tried = endpoints or connect_endpoints()
        except ConfigError as exc:
            raise CommandError(str(exc)) from None
        raise CommandError(open_failed(tried)) from None


def tcp_listens(hostport: str) -> bool:
    """Whether something accepts TCP connections at ``HOST:PORT``."""
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
            return True
    except (OSError, ValueError):
        return False
