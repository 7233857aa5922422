"""``lap commands [--lang ko|en] [--json]``: the active language pack's phrases per command."""

from __future__ import annotations

import argparse

from lap_common.tools.cli.common import CommandError, SubParsers, print_json


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "commands",
        help="the voice commands and their phrases in a language pack",
        description="Print the phrases of every voice command; --json: "
        '{"<command>": ["<phrase>", ...]}.',
    )
    p.add_argument("--lang", default=None, help="language pack (default LAP_SPEECH_LANG or ko)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from services.speech.packs import PackError, chosen_language, load_pack

    lang = chosen_language(args.lang)
    try:
        pack = load_pack(lang)
    except PackError as exc:
        raise CommandError(str(exc)) from None
    if args.json:
        print_json(pack.as_json())
        return 0
    print(f"{pack.name} ({pack.language}) — {pack.model}")
    width = max(len(c) for c in pack.as_json())
    for command, phrases in pack.as_json().items():
        print(f"  {command:<{width}}  " + " | ".join(phrases))
    return 0
