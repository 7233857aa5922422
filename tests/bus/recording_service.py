"""A real service that keeps its recording open while it runs: ``python -m
tests.bus.recording_service``.

Named ``rec-<pid>`` (so ``lap up --extra a=... --extra b=...`` can run it twice), it logs
a trajectory and a command on :meth:`Service.recording`, flushes, prints ``ready`` and
serves until SIGINT/SIGTERM; :meth:`Service.close` then finalises the ``.rrd``.
"""

from __future__ import annotations

import os

import numpy as np

from lap_common.bus import recording
from lap_common.bus.runtime import Service, configure_logging
from lap_common.core.trajectory import Trajectory


def main() -> None:
    name = f"rec-{os.getpid()}"
    configure_logging(name)
    with Service(name) as svc:
        rec = svc.recording
        t = np.linspace(0.0, 1.0, 200)
        recording.log_trajectory(rec, name, Trajectory(t, np.stack([t, 2 * t, 0 * t], axis=1)))
        recording.log_command(rec, f"{name} running")
        recording.flush(rec)
        print("ready", flush=True)
        svc.run()


if __name__ == "__main__":
    main()
