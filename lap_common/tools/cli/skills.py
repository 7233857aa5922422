"""``lap skills``: the skills in the learning service's store (list, export, import, delete)."""

from __future__ import annotations

import argparse
import base64
import binascii
import datetime
import secrets
from pathlib import Path
from typing import Any

import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, request
from lap_common.bus.zenoh_config import ConfigError, client_config, connect_endpoints
from lap_common.tools.cli.common import CommandError, SubParsers, open_failed, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "skills",
        help="list, export, import or delete the learned skills (asks the learning service)",
        description=(
            'lap skills [--json]: JSON {"skills": [{"name", "versions": [{"version", "created", '
            '"splice", "metrics"}], "current"}], "damaged": [{"folder", "problem"}]} (damaged: '
            "store folders quarantined, not loaded). lap skills export NAME --out FILE.zip; "
            "lap skills import FILE.zip [--name NAME] [--replace]; lap skills delete NAME."
        ),
    )
    p.add_argument("action", nargs="?", default="list",
                   choices=("list", "export", "import", "delete"))  # fmt: skip
    p.add_argument("target", nargs="?", help="skill name (export, delete) or file (import)")
    p.add_argument("--out", type=Path, help="export: the archive to write")
    p.add_argument("--name", help="import: store under this name")
    p.add_argument("--replace", action="store_true", help="import: overwrite a skill")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--connect", metavar="ENDPOINT", help="router endpoint (default from env)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S", help="default: 10 s")
    p.set_defaults(handler=run)


def skills_json(reply: m.LearningReply) -> dict[str, Any]:
    return {
        "skills": [
            {
                "name": s.skill,
                "versions": [
                    {
                        "version": v.version,
                        "created": v.created_s,
                        "splice": v.splice.value if v.splice is not None else None,
                        "metrics": v.metrics.model_dump(mode="json", exclude_none=True),
                        "parent": v.parent,
                        "demonstration": v.demonstration,
                        "segment": v.segment,
                        "accepted": v.accepted,
                    }
                    for v in s.versions
                ],
                "current": s.version,
                "splice": s.splice.value,
            }
            for s in reply.skills
        ],
        "damaged": [{"folder": d.folder, "problem": d.problem} for d in reply.damaged],
    }


def _ask(session: zenoh.Session, req: Any, timeout: float) -> m.LearningReply:
    try:
        return request(session, keys.LEARNING_COMMAND, m.LearningCommand(req), m.LearningReply,
                       timeout=timeout)  # fmt: skip
    except RemoteError as exc:
        raise CommandError(exc.reply.message) from None
    except NoReplyError:
        raise CommandError("the learning service does not answer (is `lap up` running?)") from None


def import_requests(raw: bytes, name: str | None, replace: bool) -> list[m.ImportSkillRequest]:
    """The requests that import archive ``raw``: one, or parts of at most
    :data:`~lap_common.bus.messages.ARCHIVE_PART_BYTES` under one upload id."""
    step = m.ARCHIVE_PART_BYTES
    if len(raw) <= step:
        return [m.ImportSkillRequest(archive=base64.b64encode(raw).decode("ascii"), skill=name,
                                     replace=replace)]  # fmt: skip
    upload = f"cli-{secrets.token_hex(6)}"
    parts = [raw[i : i + step] for i in range(0, len(raw), step)]
    return [
        m.ImportSkillRequest(
            archive=base64.b64encode(part).decode("ascii"),
            skill=name,
            replace=replace,
            upload=upload,
            part=i,
            last=i == len(parts) - 1,
        )
        for i, part in enumerate(parts)
    ]


def _import(session: zenoh.Session, raw: bytes, args: argparse.Namespace) -> m.LearningReply:
    for req in import_requests(raw, args.name, args.replace):
        reply = _ask(session, req, args.timeout)
    return reply


def _need(value: str | None, what: str) -> str:
    if not value:
        raise CommandError(f"{what} is required")
    return value


def run(args: argparse.Namespace) -> int:
    try:
        connect = [args.connect] if args.connect else connect_endpoints()
        cfg = client_config(connect)
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    if args.action == "import":
        path = Path(_need(args.target, "the archive file"))
        try:
            size = path.stat().st_size
            if size > m.MAX_ARCHIVE_BYTES:
                raise CommandError(f"{path}: {size} bytes; a skill archive is at most "
                                   f"{m.MAX_ARCHIVE_BYTES} bytes (what export writes)")  # fmt: skip
            raw = path.read_bytes()
        except OSError as exc:
            raise CommandError(f"{path}: {exc.strerror}") from None
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError:
        raise CommandError(open_failed(connect)) from None
    try:
        if args.action == "list":
            reply = _ask(session, m.ListSkillsRequest(), args.timeout)
        elif args.action == "export":
            name = _need(args.target, "the skill name")
            out = args.out or Path(f"{name}.zip")
            reply = _ask(session, m.ExportSkillRequest(skill=name), args.timeout)
            try:
                out.write_bytes(base64.b64decode(reply.archive or "", validate=True))
            except (OSError, binascii.Error) as exc:
                raise CommandError(f"{out}: {exc}") from None
        elif args.action == "import":
            reply = _import(session, raw, args)
        else:
            name = _need(args.target, "the skill name")
            reply = _ask(session, m.DeleteSkillRequest(skill=name), args.timeout)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if args.json:
        print_json({**skills_json(reply), "message": reply.message})
        return 0
    if args.action != "list":
        print(reply.message or f"{args.action}: done")
        return 0
    for d in reply.damaged:
        print(f"quarantined: {d.folder}: {d.problem} (not loaded; delete or repair it)")
    if not reply.skills:
        print("no skills")
        return 0
    print(f"{'NAME':<20} {'CURRENT':>7} {'VERSIONS':>8} {'SPLICE':<7} {'CREATED':<20}")
    for s in reply.skills:
        created = datetime.datetime.fromtimestamp(s.created_s, datetime.UTC)
        print(f"{s.skill:<20} {'L' + str(s.version):>7} {len(s.versions):>8} "
              f"{s.splice.value:<7} {created:%Y-%m-%d %H:%M:%S}")  # fmt: skip
    return 0
