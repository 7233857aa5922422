"""``lap status``: the live services, from their liveliness tokens and status queryables."""

from __future__ import annotations

import argparse
import os
import socket
import time
from typing import Any

import zenoh
from pydantic import ValidationError

from lap_common.bus import keys
from lap_common.bus.messages import StatusInfo, StatusRequest, encode, encoding_of
from lap_common.bus.zenoh_config import ConfigError, client_config, connect_endpoints
from lap_common.tools.cli.common import CommandError, SubParsers, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "status",
        help="list the live services: name, version, pid, uptime, counters",
        description=(
            "Asks the router for the liveliness tokens lap/alive/* and each service's "
            'lap/status/<name>. JSON: {"services": [{"name", "version", "pid", ...}]}.'
        ),
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--connect", metavar="ENDPOINT", help="router endpoint (default from env)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="default: 2 s")
    p.set_defaults(handler=run)


def collect(session: zenoh.Session, timeout: float) -> list[dict[str, Any]]:
    """One entry per live service (liveliness), with its status if it answered.

    An entry belongs to the key its reply came on: ``lap/status/<name>`` speaks for
    ``<name>`` only (the access control lets each service serve only its own key). A
    reply whose ``name`` is not its key's is reported on that key's entry as
    ``"status": "bad reply"`` (with ``claimed`` naming what it said) and never replaces
    another service's entry; a key that answered with several different statuses is
    reported as ``"conflicting replies"`` (their ``pids``).
    """
    alive = sorted(
        keys.last_chunk(str(r.ok.key_expr))
        for r in session.liveliness().get(keys.ALIVE_ALL, timeout=timeout)
        if r.ok is not None
    )
    got: dict[str, list[StatusInfo]] = {}
    bad: dict[str, dict[str, Any]] = {}
    replies = session.get(
        keys.STATUS_ALL,
        payload=encode(StatusRequest()),
        encoding=encoding_of(StatusRequest),
        timeout=timeout,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    for r in replies:
        if r.ok is None:
            continue
        name = _status_key_name(str(r.ok.key_expr))
        if name is None:  # not a lap/status/<name> key: nobody's entry
            continue
        try:
            info = StatusInfo.model_validate_json(r.ok.payload.to_bytes())
        except ValidationError as exc:
            bad.setdefault(name, {"problem": f"not a StatusInfo ({exc.error_count()} errors)"})
            continue
        if info.name != name:
            bad.setdefault(name, {"problem": "its name is not its key's", "claimed": []})
            claimed = bad[name].setdefault("claimed", [])
            if info.name not in claimed:
                claimed.append(info.name)
            continue
        got.setdefault(name, []).append(info)
    # A service that answers its status is alive, even if the liveliness query missed its
    # token (zenoh 1.10.2 can miss a token declared a few milliseconds earlier).
    out = []
    for name in sorted(set(alive) | set(got) | set(bad)):
        infos = got.get(name, [])
        distinct = {(i.pid, i.host, i.started_s) for i in infos}
        if name in bad:
            row: dict[str, Any] = {"name": name, "version": None, "pid": None,
                                   "status": "bad reply", **bad[name]}  # fmt: skip
        elif not infos:
            row = {"name": name, "version": None, "pid": None, "status": "no reply"}
        elif len(distinct) > 1:
            row = {"name": name, "version": None, "pid": None, "status": "conflicting replies",
                   "pids": sorted({i.pid for i in infos})}  # fmt: skip
        else:
            row = {"status": "ok"}
            row.update(infos[0].model_dump(mode="json", exclude={"schema_version"}))
        out.append(row)
    return out


def _status_key_name(key: str) -> str | None:
    """``lap/status/<name>`` → ``<name>``; anything else → None."""
    prefix = keys.STATUS_ALL.removesuffix("*")
    if not key.startswith(prefix):
        return None
    name = key[len(prefix) :]
    return name if name and "/" not in name else None


def _uptime(s: float) -> str:
    s = int(s)
    return (
        f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s"
        if s >= 3600
        else f"{s // 60}m{s % 60:02d}s"
    )


def _open_failed(connect: list[str]) -> str:
    """Why no session opened: nothing listens, or a router listens but refused us (issue
    17, D4: a secure router refuses wrong credentials by closing the link)."""
    where = ", ".join(connect)
    listening = [
        ep for ep in connect
        if ep.startswith("tcp/") and _tcp_listens(ep.removeprefix("tcp/"))
    ]  # fmt: skip
    if not listening:
        return f"cannot reach the Zenoh router at {where} (start it with `lap up` or `lap router`)"
    user = os.environ.get("LAP_ZENOH_USER")
    if user is None:
        return (
            f"the Zenoh router at {', '.join(listening)} listens but did not accept the "
            "session: it may require credentials (set LAP_ZENOH_USER and "
            "LAP_ZENOH_PASSWORD_FILE as `lap up --secure` prints them)"
        )
    return (
        f"the Zenoh router at {', '.join(listening)} listens but did not accept the session "
        f"as {user!r}: wrong user or password (LAP_ZENOH_USER, LAP_ZENOH_PASSWORD_FILE), "
        "or the router is not LAP's secure router"
    )


def _tcp_listens(hostport: str) -> bool:
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
            return True
    except (OSError, ValueError):
        return False


def _note(row: dict[str, Any]) -> str:
    """What is wrong with an entry, for the table (nothing when it answered correctly)."""
    status = row.get("status", "ok")
    if status == "ok":
        return ""
    if status == "bad reply":
        claimed = row.get("claimed")
        what = f": claimed to be {', '.join(claimed)}" if claimed else f": {row.get('problem')}"
        return f"  ({status}{what})"
    if status == "conflicting replies":
        return f"  ({status}: pids {', '.join(map(str, row.get('pids', [])))})"
    return f"  ({status})"


def run(args: argparse.Namespace) -> int:
    try:
        connect = [args.connect] if args.connect else connect_endpoints()
        cfg = client_config(connect)
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError:
        raise CommandError(_open_failed(connect)) from None
    try:
        t0 = time.monotonic()
        services = collect(session, args.timeout)
        elapsed = time.monotonic() - t0
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if args.json:
        print_json({"router": connect, "services": services, "query_s": round(elapsed, 4)})
        return 0
    if not services:
        print(f"no live services (router {', '.join(connect)})")
        return 0
    print(f"{'NAME':<16} {'VERSION':<9} {'PID':>7} {'UPTIME':>10} {'RECEIVED':>9} "
          f"{'REJECTED':>9} {'ERRORS':>7}")  # fmt: skip
    for s in services:
        c = s.get("counters") or {}
        up = _uptime(s["uptime_s"]) if s.get("uptime_s") is not None else "-"
        print(
            f"{s['name']:<16} {s['version'] or '-':<9} {s['pid'] or '-':>7} {up:>10} "
            f"{c.get('received', 0):>9} {c.get('rejected', 0):>9} {c.get('errors', 0):>7}"
            + _note(s)
        )
    return 0
