"""``python -m services.executor``: phase 3, feed-forward production runs within the limits."""

from __future__ import annotations

import argparse
import logging
import sys

from lap_common.bus.runtime import Service, configure_logging
from lap_common.robot.iiwa14 import HOME_POSTURE

log = logging.getLogger("lap.executor")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.executor", description=__doc__)
    p.add_argument("--log-level", default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_logging("executor", args.log_level)
    from services.executor.service import Executor

    # the robot layer's IK (no simulator): plans start from the home posture until the
    # robot's state arrives
    with Service("executor", announce=False) as svc:  # announced by run(), once ready
        Executor(svc, None, HOME_POSTURE.copy())
        svc.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
