"""A full-pose trajectory over real Zenoh (127.0.0.1, multicast scouting off): robot-sim
as its own process executes the tilted eight and its ExecutionResult carries the tool's
orientation (x, y, z, w) and ref_t on the trajectory's own clock."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.examples import EightSpec, TiltSpec, eight_demo
from lap_common.core.rotation import geodesic_deg, nlerp_resample
from lap_common.tools.supervisor import (
    Router,
    clean_env,
    router_process,
    spawn,
    stop,
    wait_for_token,
)

OWNER = "test-pose-client"


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """robot-sim on a router of its own: the suite's shared router may have another
    robot-sim on it (its answer would be about another arm's pose)."""
    with router_process(env=clean_env()) as router:
        yield from _robot(router, tmp_path_factory)


def _robot(router: Router, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("pose")
    env = {
        "LAP_ZENOH_CONNECT": router.endpoint,
        "LAP_SESSION": "test-pose",
        "LAP_RECORDINGS_DIR": str(tmp / "recordings"),
        "LAP_DATA_DIR": str(tmp / "data"),
    }
    proc: subprocess.Popen[bytes] = spawn(
        [sys.executable, "-m", "services.robot_sim", "--fast"], env
    )
    try:
        wait_for_token(router.endpoint, keys.alive("robot-sim"), timeout=60.0, proc=proc)
        yield router.endpoint
    finally:
        stop(proc)


def test_a_full_pose_execution_returns_orientation_and_ref_t(robot: str) -> None:
    demo = eight_demo(EightSpec(duration_s=15.0, rate_hz=200.0), tilt=TiltSpec())
    assert demo.orientation is not None
    speed = 1.5
    with zenoh.open(client_config([robot], env={})) as s:
        token = s.liveliness().declare_token(keys.alive(OWNER))
        results: list[m.ExecutionResult] = []
        progress: list[tuple[float, float]] = []
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:
            st = m.decode(m.RobotState, sample.payload.to_bytes())
            if st.execution_id == "pose-zenoh":
                with lock:
                    progress.append((st.sim_time_s, st.progress))

        sub = s.declare_subscriber(keys.ROBOT_STATE, on_state)
        res = s.declare_subscriber(
            keys.robot_execution("pose-zenoh"),
            lambda smp: results.append(m.decode(m.ExecutionResult, smp.payload.to_bytes())),
        )
        try:
            req = m.ExecuteRequest(
                execution_id="pose-zenoh",
                trajectory=m.TrajectoryMsg.from_trajectory(demo),
                speed_scale=speed,
                owner=OWNER,
            )
            reply = request(s, keys.ROBOT_EXECUTE, req, m.ExecuteReply, timeout=30)
            assert reply.result_key == keys.robot_execution("pose-zenoh")
            deadline = time.monotonic() + 60
            while not results and time.monotonic() < deadline:
                time.sleep(0.02)
            # the state stream may lag the result (a loaded machine: 95 % seen when the
            # result came): let it catch up before its subscriber goes
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                with lock:
                    if progress and progress[-1][1] > 0.99:
                        break
                time.sleep(0.02)
        finally:
            res.undeclare()  # type: ignore[no-untyped-call]
            sub.undeclare()  # type: ignore[no-untyped-call]
            token.undeclare()  # type: ignore[no-untyped-call]
    assert results, "no ExecutionResult within 60 s"
    result = results[0]
    assert result.status == "completed", result.message
    assert result.executed is not None
    done = result.executed.trajectory
    assert done.orientation is not None and done.ref_t is not None
    # ref_t on the trajectory's own clock (before the speed scale): 0 .. its duration
    assert done.ref_t[0] < 0.01 and done.ref_t[-1] == pytest.approx(demo.duration_s, abs=1e-6)
    assert done.duration_s == pytest.approx(demo.duration_s / speed, abs=0.02)
    # the tool was turned as asked, sample by sample at ref_t
    want = nlerp_resample(done.ref_t, demo.t, demo.orientation)
    assert float(geodesic_deg(done.orientation, want).max()) < 0.3
    assert float(geodesic_deg(done.orientation, demo.orientation[:1]).max()) > 18.0
    y_at = np.column_stack([np.interp(done.ref_t, demo.t, demo.y[:, j]) for j in range(3)])
    assert float(np.linalg.norm(done.y - y_at, axis=1).max()) < 1e-3
    with lock:
        p = np.array([v for _, v in progress])
    assert p.size > 100 and np.all(np.diff(p) >= 0.0) and p.max() > 0.99
