"""``python -m services.robot_sim``: the MuJoCo iiwa 14 on the Zenoh backbone."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from lap_common.bus.runtime import Service, configure_logging

log = logging.getLogger("lap.robot_sim")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m services.robot_sim", description=__doc__)
    p.add_argument(
        "--fast",
        action="store_true",
        default=os.environ.get("LAP_SIM_FAST") == "1",
        help="step as fast as possible instead of 1:1 with the wall clock (LAP_SIM_FAST=1)",
    )
    p.add_argument(
        "--max-rate",
        type=float,  # (argparse converts a string default too, and names a bad one)
        default=os.environ.get("LAP_SIM_MAX_RATE") or None,
        metavar="X",
        help="with --fast: at most X simulated seconds per wall second (LAP_SIM_MAX_RATE; "
        "default: as fast as possible)",
    )
    p.add_argument("--state-hz", type=float, default=250.0, help="state stream rate, Hz (<= 1000)")
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer (needs a display)")
    p.add_argument("--log-level", default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    configure_logging("robot-sim", args.log_level)
    # imported here: mujoco is heavy, and argument errors should be instant
    from services.robot_sim.service import Options, RobotSim
    from services.robot_sim.sim import Simulator

    try:
        options = Options(realtime=not args.fast, state_hz=args.state_hz, max_rate=args.max_rate)
    except ValueError as exc:
        print(f"robot-sim: error: {exc}", file=sys.stderr)
        return 2
    if args.viewer and not os.environ.get("DISPLAY"):
        print("robot-sim: error: --viewer needs a display (DISPLAY is not set)", file=sys.stderr)
        return 2
    import mujoco

    # MuJoCo's own warnings (e.g. an unstable simulation) go to the service's log, not to a
    # MUJOCO_LOG.TXT in whatever directory the service was started from
    mujoco.set_mju_user_warning(lambda msg: log.warning("mujoco: %s", msg))
    sim = Simulator()
    with Service("robot-sim", announce=False) as svc:  # announced by run(), once ready
        robot = RobotSim(svc, sim, options)
        robot.start()
        viewer = None
        if args.viewer:
            import mujoco.viewer

            # the viewer's mouse perturbation (xfrc_applied) acts as the hand
            viewer = mujoco.viewer.launch_passive(sim.model, sim.data)
            robot.viewer = viewer
        try:
            svc.run()
        finally:
            svc.stop()
            robot.join()
            if viewer is not None:
                viewer.close()
    if robot.fault is not None:  # the control loop died (its traceback is logged)
        log.critical("robot-sim ends after a fault: %r", robot.fault)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
