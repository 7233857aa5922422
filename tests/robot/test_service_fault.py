"""A fault of robot-sim's control loop ends the process (exit 1) and its liveliness token
goes with it, so that ``lap up`` (or compose) restarts it: a robot whose stepping thread
died must not look alive. The fault is injected by the test (a patched step that raises
mid-motion, as a physics blow-up would), not by a hook in the service."""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.tools.supervisor import Router, spawn, stop, wait_for_token

#: a robot-sim process started, faulted and awaited (a minute under load): the slow pass
pytestmark = pytest.mark.slow

OWNER = "fault-client"


_FAULTY = """
import sys
from services.robot_sim import __main__ as entry
from services.robot_sim.sim import Simulator

step = Simulator._step

def faulty(self):
    ref = self.reference
    if ref is not None and ref.execution_id == "boom" and ref.s > 0.2:
        raise FloatingPointError("injected fault: the physics blew up")
    step(self)

Simulator._step = faulty
sys.exit(entry.main())
"""


def test_a_fault_in_the_stepping_thread_ends_the_process_and_its_token(
    router: Router, tmp_path: Path
) -> None:
    log_file = tmp_path / "robot-sim.log"
    proc = spawn(
        [sys.executable, "-c", _FAULTY],
        {
            "LAP_ZENOH_CONNECT": router.endpoint,
            "LAP_SESSION": "test-robot-fault",
            "LAP_RECORDINGS_DIR": str(tmp_path / "recordings"),
        },
        log_file=log_file,
    )
    session = zenoh.open(client_config([router.endpoint], env={}))
    try:
        token = session.liveliness().declare_token(keys.alive(OWNER))  # noqa: F841 - held
        wait_for_token(router.endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
        time.sleep(0.3)
        t = np.linspace(0.0, 5.0, 500)
        here = np.array([0.55, 0.0, 0.132])
        y = here + np.outer(t / 5.0, [0.0, 0.03, 0.0])
        req = m.ExecuteRequest(
            execution_id="boom", trajectory=m.TrajectoryMsg.from_trajectory(Trajectory(t, y)),
            owner=OWNER,
        )  # fmt: skip
        with contextlib.suppress(RemoteError, NoReplyError):  # the fault may beat the reply
            request(session, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
        assert proc.wait(timeout=60) == 1
        deadline = time.monotonic() + 10
        while any(r.ok is not None for r in session.liveliness().get(keys.alive("robot-sim"))):
            assert time.monotonic() < deadline, "robot-sim's token outlived its process"
            time.sleep(0.1)
    finally:
        stop(proc)
        session.close()  # type: ignore[no-untyped-call]
    text = log_file.read_text()
    assert "stepping thread failed" in text
    assert "FloatingPointError: injected fault: the physics blew up" in text  # the traceback
