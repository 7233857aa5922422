"""``python -m services.learning``: phases 1-2 (teach, adapt) with the persisted skill store."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from lap_common.bus.runtime import Service, configure_logging

log = logging.getLogger("lap.learning")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.learning", description=__doc__)
    p.add_argument("--data-dir", type=Path, default=None, help="default: $LAP_DATA_DIR or data/")
    p.add_argument("--no-rerun", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--log-level", default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_logging("learning", args.log_level)
    from lap_common import __version__
    from lap_common.bus import keys
    from lap_common.bus.session import current_session
    from services.learning.library import LibraryLink
    from services.learning.service import Learning
    from services.learning.store import SkillStore

    cell = keys.current_cell()
    origin = {"cell": cell, "session": current_session(), "software": __version__}
    store = SkillStore(args.data_dir / "skills" if args.data_dir else None, origin=origin)
    link = LibraryLink()
    try:
        with Service("learning", announce=False) as svc:  # announced by run(), once ready
            Learning(svc, store, rerun=not args.no_rerun, library=link, cell=cell)
            svc.run()
    finally:
        link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
