"""From ``position`` to L(n+1) published, for a 20 s trajectory (the goal is 100 ms).

The figure is printed, not asserted: speed goals are shown by measurements, and a
timed assertion fails on a loaded machine for reasons that are not the code's.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.core.trajectory import Trajectory
from tests.learning.stack import CORRECTION_RATE, Collector, operator, stack


@pytest.mark.slow
def test_position_to_published_for_a_20_s_trajectory(tmp_path: Path) -> None:
    with stack(tmp_path, services=("learning",), robot_rate=CORRECTION_RATE) as st:
        events = Collector(st.session, keys.LEARNING_EVENT, m.LearningEvent)
        demo = eight_demo(EightSpec(duration_s=20.0, rate_hz=500.0))
        l1 = st.learning(
            m.LearnRequest(skill="eight", demonstration=m.TrajectoryMsg.from_trajectory(demo))
        ).trajectory
        assert l1 is not None
        wanted = Trajectory(l1.trajectory.t, l1.trajectory.y + np.array([0.0, -0.015, 0.0]))
        operator(st, "correct", wanted)  # pushes 15 mm to the right while in impedance mode
        latencies = []
        for _ in range(2):
            # the test decodes the 500 Hz state stream only until it says position
            states = Collector(st.session, keys.ROBOT_STATE, m.RobotState)
            try:
                st.learning(m.RunRequest(skill="eight"))
                states.wait(lambda s: s.execution_id is not None and s.progress >= 0.55,
                            timeout=120)  # fmt: skip
                st.learning(m.ActionRequest(command="impedance"))
                # 15 % of the run in impedance mode, however late the switch came
                p0 = states.wait(lambda s: True, start=len(states.items)).progress
                until = min(0.9, max(0.7, p0 + 0.15))
                states.wait(lambda s, u=until: s.progress >= u, start=len(states.items),
                            timeout=120)  # fmt: skip
            finally:
                states.close()
            k = len(events.items)
            t0 = time.monotonic()
            st.say(m.VoiceCommand.POSITION)  # as the speech service would
            ev = events.wait(lambda e: e.kind == "adapted", start=k)
            latencies.append((time.monotonic() - t0) * 1000.0)
            print(f"position -> L published: {latencies[-1]:.1f} ms; {ev.message}")
            assert ev.version is not None
            mt = ev.version.metrics
            if ev.version.version == 2:  # L2 is the big correction; L3 refines it
                assert mt.mse_after_segment_mm2[1] < 0.5 * mt.mse_before_segment_mm2[1]
            events.wait(lambda e: e.kind == "state" and e.state == "idle", start=k, timeout=120)
            st.learning(m.ActionRequest(command="accept"))
        print(f"position -> L(n+1) published: best {min(latencies):.1f} ms of {latencies}")
        assert len(latencies) == 2
