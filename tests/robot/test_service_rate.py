"""robot-sim ``--fast --max-rate X``: fast, but never faster than X× real time.

Only a lower bound on wall time is asserted: a loaded machine makes a run slower, never
faster (unpaced, the robot runs some 20× real time here; ``lap bench robot``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.tools.supervisor import clean_env, router_process, spawn, stop, wait_for_token

OWNER = "test-rate-client"


def _wall_time_of_an_eight(tmp: Path, *flags: str) -> tuple[float, float]:
    """(wall s, robot s) of a 10 s eight executed by a fresh robot-sim with ``flags``, on a
    router of its own (the suite's shared router may have another robot-sim on it)."""
    with router_process(env=clean_env()) as router:
        return _on(router.endpoint, tmp, flags)


def _on(endpoint: str, tmp: Path, flags: tuple[str, ...]) -> tuple[float, float]:
    env = {"LAP_ZENOH_CONNECT": endpoint, "LAP_SESSION": "test-rate",
           "LAP_RECORDINGS_DIR": str(tmp / "recordings")}  # fmt: skip
    proc = spawn([sys.executable, "-m", "services.robot_sim", *flags], env)
    try:
        wait_for_token(endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
        with zenoh.open(client_config([endpoint], env={})) as s:
            token = s.liveliness().declare_token(keys.alive(OWNER))
            wait_for_token(endpoint, keys.alive(OWNER))
            done: list[m.ExecutionResult] = []
            sub = s.declare_subscriber(
                keys.robot_execution("rate"),
                lambda x: done.append(m.decode(m.ExecutionResult, x.payload.to_bytes())),
            )
            req = m.ExecuteRequest(
                execution_id="rate",
                trajectory=m.TrajectoryMsg.from_trajectory(eight_demo(EightSpec(duration_s=10.0))),
                owner=OWNER,
            )
            t0 = time.monotonic()
            reply = request(s, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=60)
            while not done and time.monotonic() - t0 < 120:
                time.sleep(0.01)
            wall = time.monotonic() - t0
            sub.undeclare()  # type: ignore[no-untyped-call]
            token.undeclare()  # type: ignore[no-untyped-call]
        assert done and done[0].status == "completed", done
        return wall, reply.expected_duration_s
    finally:
        stop(proc)


def test_max_rate_caps_the_speed_of_a_fast_robot(tmp_path: Path) -> None:
    wall, robot = _wall_time_of_an_eight(tmp_path, "--fast", "--max-rate", "4")
    assert wall >= robot / 4 * 0.97, f"{robot:.2f} s of motion in {wall:.2f} s: faster than 4x"
