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
from lap_common.tools.cli.common import (
    CommandError,
    SubParsers,
    add_cell_argument,
    open_client,
    print_json,
    use_cell,
)


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "skills",
        help="list, show, export, import, delete, publish or fetch skills (asks the learning "
        "service; library: the skill library shared by the cells)",
        description=(
            'lap skills [--json]: JSON {"skills": [{"name", "versions": [{"version", "created", '
            '"splice", "metrics", "cell", "session", "software", "accepted_s"}], "current", '
            '"provenance"}], "damaged": [{"folder", "problem"}]} (damaged: store folders '
            "quarantined, not loaded; provenance: where a fetched skill comes from). "
            "lap skills show NAME; lap skills export NAME --out FILE.zip; "
            "lap skills import FILE.zip [--name NAME] [--replace]; lap skills delete NAME; "
            "lap skills publish NAME [--version N] [--no-demos] (an accepted version to the "
            "library); lap skills fetch NAME [--from CELL] [--release N] [--name NEW] "
            "[--replace] (a library release into this cell); lap skills library [--from CELL] "
            "(the library's releases)."
        ),
    )
    p.add_argument("action", nargs="?", default="list",
                   choices=("list", "show", "export", "import", "delete", "publish", "fetch",
                            "library"))  # fmt: skip
    p.add_argument(
        "target",
        nargs="?",
        help="skill name (show, export, delete, publish, fetch) or file (import)",
    )
    p.add_argument("--out", type=Path, help="export: the archive to write")
    p.add_argument("--name", help="import, fetch: store under this name")
    p.add_argument("--replace", action="store_true", help="import, fetch: overwrite a skill")
    p.add_argument("--version", type=int, help="publish: this version (default: the current)")
    p.add_argument("--no-demos", action="store_true",
                   help="publish: without the demonstrations (versions only)")  # fmt: skip
    p.add_argument("--from", dest="source", metavar="CELL",
                   help="fetch, library: the cell that published it")  # fmt: skip
    p.add_argument("--release", type=int, help="fetch: this release (default: the latest)")
    add_cell_argument(p, "the cell whose learning service is asked")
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
                        "accepted_s": v.accepted_s,
                        "cell": v.cell,
                        "session": v.session,
                        "software": v.software,
                    }
                    for v in s.versions
                ],
                "current": s.version,
                "splice": s.splice.value,
                "provenance": None
                if s.provenance is None
                else s.provenance.model_dump(mode="json"),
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


def _at(t: float | None) -> str:
    if t is None:
        return "-"
    return f"{datetime.datetime.fromtimestamp(t, datetime.UTC):%Y-%m-%d %H:%M:%S}"


def _source(s: m.SkillInfo) -> str:
    p = s.provenance
    return "-" if p is None else f"{p.source_cell}/{p.skill} r{p.release}"


def show_lines(s: m.SkillInfo) -> list[str]:
    """A skill in words: its versions (where, when, by which LAP) and where it comes from."""
    lines = [f"{s.skill}: current L{s.version}, splice {s.splice.value}, {len(s.versions)} "
             "version(s)"]  # fmt: skip
    p = s.provenance
    if p is not None:
        lines += [
            f"  from the library: {p.source_cell}/{p.skill} release {p.release} (L{p.version}), "
            f"fetched {_at(p.fetched_s)} UTC",
            f"  taught {_at(p.taught_s)}, corrected {len(p.corrected_s)}x, accepted "
            f"{_at(p.accepted_s)}, published {_at(p.published_s)} UTC",
            f"  published by cell {p.source_cell}, session {p.session or '-'}, host "
            f"{p.host or '-'}, LAP {p.software}; sha256 {p.content_sha256}",
        ]
    lines.append(f"  {'VERSION':<7} {'PARENT':<6} {'SPLICE':<6} {'ACCEPTED':<19} {'CELL':<10} "
                 f"{'SESSION':<24} {'LAP':<8} CREATED")  # fmt: skip
    for v in s.versions:
        lines.append(
            f"  {'L' + str(v.version):<7} {'L' + str(v.parent) if v.parent else '-':<6} "
            f"{v.splice.value if v.splice else '-':<6} "
            f"{(_at(v.accepted_s) if v.accepted_s else 'yes') if v.accepted else 'no':<19} "
            f"{v.cell or '-':<10} {v.session or '-':<24} {v.software or '-':<8} "
            f"{_at(v.created_s)}"
        )
    return lines


def _library(args: argparse.Namespace, connect: list[str]) -> int:
    """``lap skills library``: the releases, asked of the library itself."""
    session = open_client(connect, cell=keys.LIBRARY)
    try:
        reply = request(session, keys.LIBRARY_INDEX, m.LibraryListRequest(source_cell=args.source),
                        m.LibraryReply, timeout=args.timeout)  # fmt: skip
    except RemoteError as exc:
        raise CommandError(exc.reply.message) from None
    except NoReplyError:
        raise CommandError("the skill library does not answer (start it: lap up --library, "
                           "or python -m services.library)") from None  # fmt: skip
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if args.json:
        print_json({"releases": [p.model_dump(mode="json") for p in reply.releases]})
        return 0
    if not reply.releases:
        print("the library holds no skill")
        return 0
    print(f"{'CELL/SKILL':<28} {'RELEASE':>7} {'VERSION':>7} {'LINEAGE':>7} {'PUBLISHED':<19} "
          "SHA256")  # fmt: skip
    for p in reply.releases:
        print(f"{p.source_cell + '/' + p.skill:<28} {p.release or 0:>7} {'L' + str(p.version):>7} "
              f"{len(p.lineage):>7} {_at(p.published_s):<19} {p.content_sha256[:12]}")  # fmt: skip
    return 0


def run(args: argparse.Namespace) -> int:
    use_cell(args)
    try:
        connect = [args.connect] if args.connect else connect_endpoints()
        client_config(connect)  # a bad configuration is told before any file is read
    except ConfigError as exc:
        raise CommandError(str(exc)) from None
    if args.action == "library":
        return _library(args, connect)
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
    session = open_client(connect)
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
        elif args.action == "show":
            name = _need(args.target, "the skill name")
            reply = _ask(session, m.GetSkillRequest(skill=name), args.timeout)
        elif args.action == "publish":
            name = _need(args.target, "the skill name")
            req = m.PublishSkillRequest(skill=name, version=args.version,
                                        demonstrations=not args.no_demos)  # fmt: skip
            reply = _ask(session, req, max(args.timeout, 60.0))
        elif args.action == "fetch":
            name = _need(args.target, "the skill name")
            try:
                fetch = m.FetchSkillRequest(skill=name, source_cell=args.source,
                                            release=args.release, name=args.name,
                                            replace=args.replace)  # fmt: skip
            except ValueError as exc:
                raise CommandError(f"fetch: {exc}") from None
            reply = _ask(session, fetch, max(args.timeout, 60.0))
        else:
            name = _need(args.target, "the skill name")
            reply = _ask(session, m.DeleteSkillRequest(skill=name), args.timeout)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    if args.json:
        print_json({**skills_json(reply), "message": reply.message})
        return 0
    if args.action == "show":
        print("\n".join(show_lines(reply.skills[0])))
        return 0
    if args.action != "list":
        print(reply.message or f"{args.action}: done")
        return 0
    for d in reply.damaged:
        print(f"quarantined: {d.folder}: {d.problem} (not loaded; delete or repair it)")
    if not reply.skills:
        print("no skills")
        return 0
    print(f"{'NAME':<20} {'CURRENT':>7} {'VERSIONS':>8} {'SPLICE':<7} {'CREATED':<20} FROM")
    for s in reply.skills:
        print(f"{s.skill:<20} {'L' + str(s.version):>7} {len(s.versions):>8} "
              f"{s.splice.value:<7} {_at(s.created_s):<20} {_source(s)}")  # fmt: skip
    return 0
