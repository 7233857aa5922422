"""``lap look [DIR | FILE ...] [--png DIR] [--json]``.

Opens a run's recordings the way ``rerun DIR/lap.rbl DIR/*.rrd`` does, in a headless
viewer (on the CPU: Mesa's lavapipe Vulkan driver; no display needed), shows each tab of
the views they open with, and says how much of every view is drawn. ``--png DIR`` saves a
screenshot of each tab there. Exits 1 when a view is blank or the viewer reports that it
could not draw something in it.

DIR defaults to ``out/demo`` (what ``lap demo`` writes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lap_common.bus.session import VIEWS_FILE
from lap_common.tools.cli.common import CommandError, SubParsers, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "look",
        help="open a run's recordings in a headless viewer: screenshots, blank views",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "paths",
        nargs="*",
        type=Path,
        metavar="DIR|FILE",
        help="a folder of .rrd files and its lap.rbl, or files (default out/demo)",
    )
    p.add_argument("--png", type=Path, default=None, metavar="DIR", help="save screenshots here")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(handler=run)


def files_of(paths: list[Path]) -> list[Path]:
    """The recordings to open, in the order of ``rerun DIR/lap.rbl DIR/*.rrd``."""
    out: list[Path] = []
    for p in paths or [Path("out/demo")]:
        if p.is_dir():
            found = sorted(p.glob("*.rrd"))
            if not found:
                raise CommandError(f"{p}: no .rrd files (run `lap demo` first?)")
            if (p / VIEWS_FILE).is_file():
                out.append(p / VIEWS_FILE)
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise CommandError(f"{p}: no such file or folder")
    return out


def run(args: argparse.Namespace) -> int:
    from lap_common.tools.look import LookError, format_look, look

    try:
        result = look(files_of(args.paths), args.png)
    except LookError as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        print_json(result.as_dict())
    else:
        print(format_look(result))
    return 1 if result.problems else 0
