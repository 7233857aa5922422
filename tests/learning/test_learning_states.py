"""The learning service keeps every robot state of its run while it is held up.

Telemetry is never waited for (``CongestionControl.DROP``): a run's recording (D2) has a
hole wherever states were lost. The learning service runs in this process on a real
Zenoh session (the session's router on 127.0.0.1, multicast off); a robot in another
process publishes its states at 1 kHz, as fast as robot-sim's state stream goes, while
the learning process and the machine are kept busy for 2 s.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.fake import FakeBus
from lap_common.bus.runtime import Service
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.tools.supervisor import Router, clean_env
from services.learning import logic
from services.learning.service import Learning
from services.learning.store import SkillStore
from services.learning.workflow import Run

REPO = Path(__file__).resolve().parents[2]
#: a cell of its own: no other test's robot on the session's router is heard (its states
#: would interleave with ours, their seq gaps counted as lost)
CELL = "held-up"
RATE_HZ = 1000.0
N = 4000
STALL_S = 2.0

# A robot's state stream: N states at RATE_HZ of run "x" (sim time seq / RATE_HZ), on a
# line from the test ("go"); the robot's publisher, its QoS from the key table.
_ROBOT = """
import sys, time
from lap_common.bus import keys, messages as m
from lap_common.bus.runtime import Service
from lap_common.bus.zenoh_config import client_config
ep, cell, rate, n = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
with Service("robot-sim", config=client_config([ep], cell=cell)) as svc:
    pub = svc.publisher(keys.ROBOT_STATE, m.RobotState)
    st = m.RobotState(seq=0, stamp_s=time.time(), mode=m.RobotMode.POSITION, q=(0.0,) * 7,
                      dq=(0.0,) * 7, tau=(0.0,) * 7, ee_position=(0.5, 0.0, 0.3),
                      ee_orientation=(0.0, 0.0, 1.0, 0.0), ee_velocity=(0.0,) * 3,
                      external_force=(0.0,) * 3, sim_time_s=0.0, execution_id="x")
    fields = st.model_dump(mode="json")
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.monotonic()
    for i in range(n):
        fields.update(seq=i, sim_time_s=i / rate, stamp_s=time.time())
        pub.put_fields(fields)
        wait = t0 + (i + 1) / rate - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    print("done", flush=True)
    time.sleep(0.5)
"""
_BUSY = f"import time\nend = time.monotonic() + {STALL_S}\nwhile time.monotonic() < end: pass"


def _compute(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sum(range(1000))


def _reference() -> Trajectory:
    t = np.linspace(0.0, N / RATE_HZ, 50)
    return Trajectory(t, np.tile([0.5, 0.0, 0.3], (50, 1)))


def test_a_held_up_learning_service_loses_no_robot_state(router: Router, tmp_path: Path) -> None:
    """Before, under this load a run lost a burst of states (32 to 541 of 4000 in 6 of 7
    tries on a loaded 2-core machine), and nothing counted them: telemetry was
    express, one state per batch, and the 16-batch transmission queues (robot-sim's to
    the router, the router's to the learning service) held 16 ms of a 1 kHz stream, so a
    sender descheduled longer dropped states (the learning service's own queue, 8192
    states, never filled). Batched, a queue holds some 80 states a batch."""
    with Service("learning", config=client_config([router.endpoint], cell=CELL)) as svc:
        # a made-up run with no robot behind it: not watched for silence
        learning = Learning(svc, SkillStore(tmp_path / "skills"), rerun=False, cell=CELL,
                            robot_silence_s=None)  # fmt: skip
        run = Run("s", 1, "x", _reference(), 0.1, logic.RunSamples.empty())
        learning.flow.run = run
        robot = subprocess.Popen(
            [sys.executable, "-c", _ROBOT, router.endpoint, CELL, str(RATE_HZ), str(N)],
            env={**clean_env(), "PYTHONPATH": str(REPO)}, cwd=REPO, text=True,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        )  # fmt: skip
        assert robot.stdin is not None and robot.stdout is not None
        try:
            assert robot.stdout.readline().strip() == "ready"
            time.sleep(1.0)  # the subscription is known to the router
            robot.stdin.write("go\n")
            robot.stdin.flush()
            time.sleep(0.3)
            # held up: a thread of the learning process computing (it holds the GIL) and
            # two busy processes, one per core of a 2-core machine
            busy = [subprocess.Popen([sys.executable, "-c", _BUSY]) for _ in range(2)]
            spin = threading.Thread(target=_compute, args=(STALL_S,))
            spin.start()
            spin.join()
            for b in busy:
                b.wait(30)
            assert robot.stdout.readline().strip() == "done"
            assert robot.wait(30) == 0
        finally:
            if robot.poll() is None:
                robot.kill()
                robot.wait(10)
        seen, quiet = -1, time.monotonic() + 5.0  # until all arrived or none for 5 s
        while len(run.samples.t) < N and time.monotonic() < quiet:
            if len(run.samples.t) > seen:
                seen, quiet = len(run.samples.t), time.monotonic() + 5.0
            time.sleep(0.05)
        got = {round(t * RATE_HZ) for t in run.samples.t}
        missing = sorted(set(range(N)) - got)
        lost = svc.counters.get("lost", keys.ROBOT_STATE)
        dropped = svc.counters.get("dropped", keys.ROBOT_STATE)
        print(f"{N - len(missing)} of {N} states in the run; lost {lost}, dropped {dropped}")
        assert not missing, f"{len(missing)} states lost: {missing[:3]} ... {missing[-3:]}"
        assert lost == 0 and dropped == 0


def test_lost_robot_states_are_counted(tmp_path: Path) -> None:
    """A gap in the robot's sequence numbers is counted as ``lost`` (wherever the states
    were lost: ``dropped`` counts only the learning service's own full queue); a robot
    that restarted (its numbers begin again) loses nothing."""
    bus = FakeBus()
    svc = bus.service("learning")
    learning = Learning(svc, SkillStore(tmp_path / "skills"), rerun=False, robot_silence_s=None)
    st = m.RobotState(seq=0, stamp_s=time.time(), mode=m.RobotMode.POSITION, q=(0.0,) * 7,
                      dq=(0.0,) * 7, tau=(0.0,) * 7, ee_position=(0.5, 0.0, 0.3),
                      ee_orientation=(0.0, 0.0, 1.0, 0.0), ee_velocity=(0.0,) * 3,
                      external_force=(0.0,) * 3, sim_time_s=0.0)  # fmt: skip
    for seq in (5, 6, 9, 10, 0, 1, 3):
        learning.on_state(st.model_copy(update={"seq": seq}), keys.ROBOT_STATE)
    assert svc.counters.get("lost", keys.ROBOT_STATE) == 2 + 1
