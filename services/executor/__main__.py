"""``python -m services.executor``: phase 3, feed-forward production runs within the limits."""

from __future__ import annotations

import argparse
import logging
import sys

import numpy as np

from lap_common.bus.runtime import Service, configure_logging

log = logging.getLogger("lap.executor")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.executor", description=__doc__)
    p.add_argument("--log-level", default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_logging("executor", args.log_level)
    from services.executor.service import Executor
    from services.robot_sim.sim import Simulator

    sim = Simulator()  # its kinematic model only: the IK (tool pointing down)

    def ik(target: np.ndarray, seed: np.ndarray, iterations: int) -> np.ndarray:
        return sim.inverse_kinematics(target, seed, iterations=iterations)

    with Service("executor") as svc:
        Executor(svc, ik, sim.data.qpos[:7].copy())
        svc.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
