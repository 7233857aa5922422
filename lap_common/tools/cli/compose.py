"""``lap compose CELL...``: the compose file of several cells on one router (issue 16)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lap_common.tools.cli.common import CommandError, SubParsers


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "compose",
        help="write the compose file that runs several cells side by side on one router",
        description=(
            "Reads compose.yaml (one cell) and writes the compose file of the named cells: "
            "the router and the skill library once, every other service once per cell as "
            "<service>-<cell> with LAP_CELL=<cell>, its dependencies in its own cell and its "
            "own volumes data-<cell> and recordings-<cell> (the speech model's cache and the "
            "library's volume are shared). "
            "--secure reads compose.secure.yaml instead and writes its override for those "
            "cells: users <role>@<cell>, each container with only its own password file. "
            "The repository holds both for the cells a and b (compose.cells.yaml, "
            "compose.cells.secure.yaml); --check FILE exits 1 when FILE is not what this "
            "would write."
        ),
    )
    p.add_argument("cells", nargs="+", metavar="CELL", help="the cells, e.g. a b")
    p.add_argument(
        "--secure", action="store_true", help="the access-control override (compose.secure.yaml)"
    )
    p.add_argument(
        "--file",
        metavar="FILE",
        help="the one-cell file to read (default: ./compose.yaml, with --secure "
        "./compose.secure.yaml)",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--out", metavar="FILE", help="write FILE instead of standard output")
    out.add_argument("--check", metavar="FILE", help="exit 1 unless FILE is what this writes")
    p.set_defaults(handler=run)


def render(cells: list[str], *, secure: bool, source: Path) -> str:
    """The text ``lap compose`` writes: the header, then the document."""
    import yaml

    from lap_common.tools import compose_cells as cc

    try:
        doc = yaml.safe_load(source.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CommandError(f"{source}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise CommandError(f"{source}: not YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise CommandError(f"{source}: not a compose file (no mapping at the top)")
    try:
        out = cc.cells_secure_compose(doc, cells) if secure else cc.cells_compose(doc, cells)
    except cc.CellsError as exc:
        raise CommandError(str(exc)) from None
    return cc.header(cells, secure) + cc.dump(out)


def run(args: argparse.Namespace) -> int:
    default = "compose.secure.yaml" if args.secure else "compose.yaml"
    source = Path(args.file or default)
    text = render(list(args.cells), secure=args.secure, source=source)
    if args.check:
        try:
            current = Path(args.check).read_text(encoding="utf-8")
        except OSError as exc:
            raise CommandError(f"{args.check}: {exc.strerror}") from None
        if current != text:
            how = f"lap compose {' '.join(args.cells)}{' --secure' if args.secure else ''}"
            raise CommandError(f"{args.check} is not what {source} gives: run `{how} --out "
                               f"{args.check}`")  # fmt: skip
        print(f"{args.check}: up to date with {source}", file=sys.stderr)
        return 0
    if args.out:
        try:
            Path(args.out).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise CommandError(f"{args.out}: {exc.strerror}") from None
        print(f"wrote {args.out} (cells {', '.join(args.cells)})", file=sys.stderr)
        return 0
    sys.stdout.write(text)
    return 0
