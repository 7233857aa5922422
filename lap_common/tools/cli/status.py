"""``lap status``: the live services of every cell, from their liveliness tokens and status
queryables (``lap/<cell>/alive/*``, ``lap/<cell>/status/*``)."""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import zenoh
from pydantic import ValidationError

from lap_common.bus import keys, security
from lap_common.bus.messages import StatusInfo, StatusRequest, encode, encoding_of
from lap_common.bus.zenoh_config import ALL_CELLS, ConfigError, connect_endpoints
from lap_common.tools.cli.common import CommandError, SubParsers, open_client, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "status",
        help="list the live services of every cell: cell, name, version, pid, uptime, counters",
        description=(
            "Asks the router for the liveliness tokens lap/<cell>/alive/* and each service's "
            "lap/<cell>/status/<name>, in every cell (or only --cell NAME; with credentials, "
            "LAP_ZENOH_USER=<role>@<cell>, that user's cell: the access control grants no "
            "other). JSON: "
            '{"cells": [...], "services": [{"cell", "name", "version", "pid", ...}]}.'
        ),
    )
    p.add_argument("--cell", metavar="NAME", help="only this cell (default: every cell)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--connect", metavar="ENDPOINT", help="router endpoint (default from env)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="default: 2 s")
    p.set_defaults(handler=run)


def collect(session: zenoh.Session, timeout: float, cell: str = "*") -> list[dict[str, Any]]:
    """One entry per live service (liveliness) of ``cell`` (``*``: every cell), with its
    status if it answered; each entry names its ``cell``.

    ``session`` has no namespace (``client_config(cell=ALL_CELLS)``): it sees whole keys.
    An entry belongs to the key its reply came on: ``lap/<cell>/status/<name>`` speaks for
    ``<name>`` of ``<cell>`` only (the access control lets each service serve only its own key). A
    reply whose ``name`` is not its key's is reported on that key's entry as
    ``"status": "bad reply"`` (with ``claimed`` naming what it said) and never replaces
    another service's entry; a key that answered with several different statuses is
    reported as ``"conflicting replies"`` (their ``pids``).
    """
    alive = sorted(
        holder
        for r in session.liveliness().get(keys.in_cell(keys.ALIVE_ALL, cell), timeout=timeout)
        if r.ok is not None and (holder := _entry(str(r.ok.key_expr), keys.ALIVE_ALL)) is not None
    )
    Entry = tuple[str, str]  # (cell, name)
    got: dict[Entry, list[StatusInfo]] = {}
    bad: dict[Entry, dict[str, Any]] = {}
    replies = session.get(
        keys.in_cell(keys.STATUS_ALL, cell),
        payload=encode(StatusRequest()),
        encoding=encoding_of(StatusRequest),
        timeout=timeout,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    for r in replies:
        if r.ok is None:
            continue
        entry = _entry(str(r.ok.key_expr), keys.STATUS_ALL)
        if entry is None:  # not a lap/<cell>/status/<name> key: nobody's entry
            continue
        try:
            info = StatusInfo.model_validate_json(r.ok.payload.to_bytes())
        except ValidationError as exc:
            bad.setdefault(entry, {"problem": f"not a StatusInfo ({exc.error_count()} errors)"})
            continue
        if info.name != entry[1]:
            bad.setdefault(entry, {"problem": "its name is not its key's", "claimed": []})
            claimed = bad[entry].setdefault("claimed", [])
            if info.name not in claimed:
                claimed.append(info.name)
            continue
        got.setdefault(entry, []).append(info)
    # A service that answers its status is alive, even if the liveliness query missed its
    # token (zenoh 1.10.2 can miss a token declared a few milliseconds earlier).
    out = []
    for who in sorted(set(alive) | set(got) | set(bad)):
        cell_name, name = who
        infos = got.get(who, [])
        distinct = {(i.pid, i.host, i.started_s) for i in infos}
        head: dict[str, Any] = {"cell": cell_name, "name": name}
        if who in bad:
            row: dict[str, Any] = {**head, "version": None, "pid": None,
                                   "status": "bad reply", **bad[who]}  # fmt: skip
        elif not infos:
            row = {**head, "version": None, "pid": None, "status": "no reply"}
        elif len(distinct) > 1:
            row = {**head, "version": None, "pid": None, "status": "conflicting replies",
                   "pids": sorted({i.pid for i in infos})}  # fmt: skip
        else:
            row = {"cell": cell_name, "status": "ok"}
            row.update(infos[0].model_dump(mode="json", exclude={"schema_version"}))
        out.append(row)
    return out


def _entry(key: str, pattern: str) -> tuple[str, str] | None:
    """``lap/<cell>/status/<name>`` (for ``pattern`` ``status/*``) → ``(cell, name)``;
    anything else → None."""
    whole = keys.split_cell(key)
    if whole is None:
        return None
    cell, rest = whole
    prefix = pattern.removesuffix("*")
    if not rest.startswith(prefix):
        return None
    name = rest[len(prefix) :]
    return (cell, name) if name and "/" not in name else None


def _uptime(s: float) -> str:
    s = int(s)
    return (
        f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s"
        if s >= 3600
        else f"{s // 60}m{s % 60:02d}s"
    )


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
        cell = "*" if args.cell is None else keys.check_cell(args.cell)
    except keys.CellError as exc:
        raise CommandError(f"--cell: {exc}") from None
    user = os.environ.get("LAP_ZENOH_USER")
    parsed = security.parse_user(user) if user else None
    if cell == "*" and parsed is not None:
        # a secure router's ACL grants a user its own cell only (a query on every cell's
        # keys would be denied whole): list that cell
        cell = parsed[1]
    try:
        connect = [args.connect] if args.connect else connect_endpoints()
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    session = open_client(connect, cell=ALL_CELLS)  # whole keys: every cell
    try:
        t0 = time.monotonic()
        services = collect(session, args.timeout, cell)
        elapsed = time.monotonic() - t0
    finally:
        session.close()  # type: ignore[no-untyped-call]
    cells = sorted({s["cell"] for s in services})
    if args.json:
        print_json(
            {"router": connect, "cells": cells, "services": services,
             "query_s": round(elapsed, 4)}
        )  # fmt: skip
        return 0
    if not services:
        where = "" if args.cell is None else f" in cell {args.cell}"
        print(f"no live services{where} (router {', '.join(connect)})")
        return 0
    print(f"cells: {', '.join(cells)}")
    print(f"{'CELL':<12} {'NAME':<16} {'VERSION':<9} {'PID':>7} {'UPTIME':>10} {'RECEIVED':>9} "
          f"{'REJECTED':>9} {'ERRORS':>7}")  # fmt: skip
    for s in services:
        c = s.get("counters") or {}
        up = _uptime(s["uptime_s"]) if s.get("uptime_s") is not None else "-"
        print(
            f"{s['cell']:<12} {s['name']:<16} {s['version'] or '-':<9} {s['pid'] or '-':>7} "
            f"{up:>10} "
            f"{c.get('received', 0):>9} {c.get('rejected', 0):>9} {c.get('errors', 0):>7}"
            + _note(s)
        )
    return 0
