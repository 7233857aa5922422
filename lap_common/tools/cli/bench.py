"""``lap bench SUITE``: benchmarks that measure LAP against its peers side by side."""

from __future__ import annotations

import argparse
import importlib

from lap_common.tools.cli.common import CommandError, SubParsers, print_json

#: Suite name → module in lap_common.tools.bench with run(quick) and format_table(result).
SUITES = {
    "core": "lap_common.tools.bench.core",
    "bus": "lap_common.tools.bench.bus",
    "speech": "lap_common.tools.bench.speech",
    "robot": "lap_common.tools.bench.robot",
    "reliability": "lap_common.tools.bench.reliability",
}


def register(sub: SubParsers) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmarks against the peers, side by side in one run",
        description="Run a benchmark suite and print a table, or one JSON object with --json.",
    )
    p.add_argument("suite", choices=sorted(SUITES), help="what to measure")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--quick", action="store_true", help="fewer repetitions; skip the slowest peers")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    try:
        module = importlib.import_module(SUITES[args.suite])
    except ImportError as exc:
        raise CommandError(
            f"the {args.suite} benchmark needs the bench extra: pip install -e '.[bench]' ({exc})"
        ) from None
    result = module.run(quick=args.quick)
    if args.json:
        print_json(result)
    else:
        print(module.format_table(result))
    return 0
