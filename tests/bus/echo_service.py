"""A small real service for the tests: ``python -m tests.bus.echo_service``.

Serves ``lap/test/<name>/mode`` (ModeRequest → ModeReply) on the shared runtime and
writes ``<name>.rrd`` in the session's recordings with a trajectory named after it.
"""

from __future__ import annotations

import logging
import os
import sys

import numpy as np

from lap_common.bus import recording
from lap_common.bus.messages import ModeReply, ModeRequest, RobotMode
from lap_common.bus.runtime import Service, configure_logging
from lap_common.core.trajectory import Trajectory

log = logging.getLogger("echo")


def main() -> None:
    name = os.environ.get("LAP_TEST_SERVICE", "echo")
    configure_logging(name)
    rec = recording.open_recording(name)
    t = np.linspace(0.0, 1.0, 50)
    offset = float(os.environ.get("LAP_TEST_OFFSET", "0"))
    y = np.stack([t + offset, 2 * t, 0 * t], axis=1)
    recording.log_trajectory(rec, name, Trajectory(t, y))
    recording.log_command(rec, f"{name} started")
    recording.close_recording(rec)
    if "--record-only" in sys.argv:
        return

    def on_mode(req: ModeRequest) -> ModeReply:
        return ModeReply(mode=req.mode, previous=RobotMode.POSITION)

    with Service(name) as svc:
        svc.queryable(f"lap/test/{name}/mode", ModeRequest, on_mode)
        svc.run()


if __name__ == "__main__":
    main()
