"""``python -m services.library``: the skill library shared by every cell (``lap/library``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lap_common.bus import keys
from lap_common.bus.runtime import Service, configure_logging
from lap_common.bus.zenoh_config import client_config


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.library", description=__doc__)
    p.add_argument("--dir", type=Path, default=None,
                   help="default: $LAP_LIBRARY_DIR, else $LAP_DATA_DIR/library")  # fmt: skip
    p.add_argument("--log-level", default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_logging("library", args.log_level)
    from services.library.service import Library
    from services.library.store import LibraryStore

    store = LibraryStore(args.dir)
    with Service("library", config=client_config(cell=keys.LIBRARY), announce=False) as svc:
        Library(svc, store)
        svc.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
