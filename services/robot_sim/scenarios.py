"""Headless runs of the paper's two human phases on the simulated robot.

``teach``: the operator drags the arm in free-drive along a path (D1).
``correct``: the robot executes a learned trajectory in position mode; over
a segment it is switched to impedance mode and the operator pushes the pen
toward the path it wants, then it is switched back (D2, with impedance flags).
Both return what the robot recorded, as a learning service would receive it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.robot_sim.operator import OperatorConfig, SimulatedOperator, path_target
from services.robot_sim.sim import Mode, Recording, Simulator

#: The operator takes the pen to the start of a path this long before it begins, s.
PRE_ROLL_S = 1.5


def teach(
    sim: Simulator, t: np.ndarray, y: np.ndarray, operator: OperatorConfig | None = None
) -> Recording:
    """Free-drive demonstration of the path ``y`` (n, 3) m at times ``t`` (n,) s."""
    sim.set_mode(Mode.FREEDRIVE)
    t0 = sim.time + PRE_ROLL_S
    hand = SimulatedOperator(
        path_target(t, y, t0), sim.time, t0 + float(t[-1]) + 0.5, operator or OperatorConfig()
    )
    sim.wrench_sources.append(hand.wrench)
    try:
        sim.step(round(PRE_ROLL_S / sim.dt))
        sim.start_recording()
        sim.step(round(float(t[-1]) / sim.dt))
        demo = sim.stop_recording()
        sim.step(round(0.5 / sim.dt))  # let go
    finally:
        sim.wrench_sources.remove(hand.wrench)
    sim.set_mode(Mode.POSITION)
    return demo


@dataclass(frozen=True)
class CorrectionRun:
    """What a correction run produced: D2 and how close the operator got."""

    d2: Recording
    #: per sample inside the correction: fraction of the way from the reference
    #: to the operator's target that the TCP reached
    reach: np.ndarray


def correct(
    sim: Simulator,
    t: np.ndarray,
    y: np.ndarray,
    wanted: Callable[[float], np.ndarray],
    segment: tuple[float, float],
    operator: OperatorConfig | None = None,
    execution_id: str = "correction",
) -> CorrectionRun:
    """Execute ``y`` at ``t``; correct it over ``segment`` (path time, s) toward ``wanted(s)``.

    ``wanted`` maps the path time of the robot's reference to the point the
    operator wants the pen at; the operator pushes between the two mode
    switches (with its own reaction time and onset).
    """
    ref = sim.execute(t, y, execution_id)
    # the robot's progress along the path over time: what the operator sees
    seen_t: list[float] = []
    seen_s: list[float] = []

    def intention(at: float) -> np.ndarray:
        return wanted(float(np.interp(at, seen_t, seen_s)))

    hand: SimulatedOperator | None = None
    reach: list[float] = []
    while not sim.finished:
        s = ref.s - ref.approach_s
        seen_t.append(sim.time)
        seen_s.append(s)
        if hand is None and sim.mode == Mode.POSITION and segment[0] <= s < segment[1]:
            sim.set_mode(Mode.IMPEDANCE)  # "impedance", said by the operator
            cfg = operator or OperatorConfig()
            hand = SimulatedOperator(intention, sim.time, np.inf, cfg)
            sim.wrench_sources.append(hand.wrench)
        elif hand is not None and sim.mode == Mode.IMPEDANCE and s >= segment[1]:
            sim.set_mode(Mode.POSITION)  # "position"
            sim.wrench_sources.remove(hand.wrench)
        if hand is not None and sim.mode == Mode.IMPEDANCE and hand.envelope(sim.time) >= 1.0:
            x_ref, _ = sim.reference_point()
            goal = wanted(s)
            want = goal - x_ref
            if np.linalg.norm(want) > 0.005:
                got = sim.tcp_position() - x_ref
                reach.append(float(np.dot(got, want) / np.dot(want, want)))
        sim.step(2)
    finished = sim.finished.pop()
    return CorrectionRun(finished.executed, np.asarray(reach))
