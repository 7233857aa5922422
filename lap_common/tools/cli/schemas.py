"""``lap schemas``: the JSON Schema of every message, generated from the pydantic models."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lap_common.bus import messages
from lap_common.tools.cli.common import CommandError, SubParsers, print_json

#: The repository's schemas/ folder.
SCHEMAS_DIR = Path(__file__).resolve().parents[3] / "schemas"
SUFFIX = ".schema.json"


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "schemas",
        help="write or check the JSON Schemas in schemas/",
        description=(
            "Every message model's JSON Schema (draft 2020-12), one file per message. "
            "--write regenerates them, --check exits 1 when a file is missing, stale or extra."
        ),
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="regenerate the files")
    mode.add_argument("--check", action="store_true", help="exit 1 if the files are out of date")
    p.add_argument("--dir", type=Path, default=SCHEMAS_DIR, help="default: the repo's schemas/")
    p.add_argument("--json", action="store_true", help="list schema ids and files as JSON")
    p.set_defaults(handler=run)


def render() -> dict[str, str]:
    """File name → file text, for every message model."""
    return {
        f"{model.__name__}{SUFFIX}": json.dumps(messages.json_schema(model), indent=2) + "\n"
        for model in messages.MODELS
    }


def diff(directory: Path) -> list[str]:
    """Problems: files that are missing, differ from the models, or belong to no model."""
    want = render()
    problems = []
    for name, text in want.items():
        path = directory / name
        if not path.exists():
            problems.append(f"{path}: missing")
        elif path.read_text(encoding="utf-8") != text:
            problems.append(f"{path}: out of date")
    if directory.is_dir():
        for path in sorted(directory.glob(f"*{SUFFIX}")):
            if path.name not in want:
                problems.append(f"{path}: no such message model")
    return problems


def run(args: argparse.Namespace) -> int:
    directory: Path = args.dir
    if args.write:
        try:
            directory.mkdir(parents=True, exist_ok=True)
            for path in directory.glob(f"*{SUFFIX}"):
                path.unlink()
            for name, text in render().items():
                (directory / name).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise CommandError(f"{directory}: cannot write ({exc.strerror})") from None
        print(f"wrote {len(messages.MODELS)} schemas to {directory}")
        return 0
    if args.check:
        problems = diff(directory)
        if problems:
            raise CommandError(
                f"{len(problems)} schema file(s) out of date (run `lap schemas --write`): "
                + "; ".join(problems)
            )
        print(f"{len(messages.MODELS)} schemas in {directory} are up to date")
        return 0
    rows = [
        {"id": messages.schema_id(m), "file": str(directory / f"{m.__name__}{SUFFIX}")}
        for m in messages.MODELS
    ]
    if args.json:
        print_json({"schemas": rows})
    else:
        for row in rows:
            print(f"{row['id']:<28} {row['file']}")
    return 0
