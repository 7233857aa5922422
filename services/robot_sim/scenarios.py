"""Headless runs of the paper's two human phases on the simulated robot.

``teach``: the operator drags the arm in free-drive along a path (D1).
``correct``: the robot executes a learned trajectory in position mode; over
a segment it is switched to impedance mode and the operator pushes the pen
toward the path it wants, then it is switched back (D2, with impedance flags).
Both return what the robot recorded, as a learning service would receive it.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.robot_sim.operator import (
    OperatorConfig,
    SimulatedOperator,
    orientation_target,
    path_target,
)
from services.robot_sim.sim import Mode, Recording, Simulator

#: A correcting hand remembers at least this many of the progress samples it saw.
SEEN_KEEP = 5000
#: The operator takes the pen to the start of a path this long before it begins, s.
PRE_ROLL_S = 1.5


def teach(
    sim: Simulator,
    t: np.ndarray,
    y: np.ndarray,
    operator: OperatorConfig | None = None,
    orientation: np.ndarray | None = None,
) -> Recording:
    """Free-drive demonstration of the path ``y`` (n, 3) m at times ``t`` (n,) s; with
    ``orientation`` (n, 4) (x, y, z, w) the hand also turns the tool along it."""
    sim.set_mode(Mode.FREEDRIVE)
    t0 = sim.time + PRE_ROLL_S
    hand = SimulatedOperator(
        path_target(t, y, t0),
        sim.time,
        t0 + float(t[-1]) + 0.5,
        operator or OperatorConfig(),
        None if orientation is None else orientation_target(t, orientation, t0),
        sim.controller.tcp.R,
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


class CorrectingHand:
    """A person who corrects an execution: pushes while the robot is in impedance mode.

    ``wanted`` maps the executing trajectory's progress (the time on its own clock,
    s: ``ref_t``) to the point the person wants the pen at (and ``wanted_R`` to the
    orientation (3, 3), if they turn it too); what they see and act on is delayed
    by the reaction time. They engage when the robot enters impedance mode
    and let go (smoothly) when it leaves it. Use as a wrench source.
    """

    def __init__(
        self,
        sim: Simulator,
        wanted: Callable[[float], np.ndarray],
        operator: OperatorConfig | None = None,
        wanted_R: Callable[[float], np.ndarray | None] | None = None,
    ) -> None:
        self.sim = sim
        self.wanted = wanted
        self.wanted_R = wanted_R
        self.config = operator or OperatorConfig()
        self.hand: SimulatedOperator | None = None
        self.reach: list[float] = []
        self._seen_t: list[float] = []
        self._seen_s: list[float] = []

    def progress(self) -> float | None:
        """The executing trajectory's time on its own clock, s (None when idle)."""
        ref = self.sim.reference
        return None if ref is None else ref.ref_t

    def _intention(self, at: float) -> np.ndarray:
        """What the person wants at robot time ``at``: the progress they saw then
        (interpolated; O(log n) per step, a control-rate callback must stay cheap)."""
        return self.wanted(self._seen(at))

    def _intended_turn(self, at: float) -> np.ndarray | None:
        """The orientation the person wants at robot time ``at`` (as :meth:`_intention`)."""
        return None if self.wanted_R is None else self.wanted_R(self._seen(at))

    def _seen(self, at: float) -> float:
        """The progress the person saw at robot time ``at``."""
        ts, ss = self._seen_t, self._seen_s
        i = bisect.bisect_right(ts, at)
        if i == 0:
            s = ss[0]
        elif i == len(ts) or ts[i] <= ts[i - 1]:
            s = ss[i - 1]
        else:
            s = ss[i - 1] + (ss[i] - ss[i - 1]) * (at - ts[i - 1]) / (ts[i] - ts[i - 1])
        return s

    def _saw(self, t: float, s: float) -> None:
        """Remember the progress seen at ``t``; only the last seconds (the reaction time is
        under one), so memory and time stay bounded over a long execution."""
        self._seen_t.append(t)
        self._seen_s.append(s)
        if len(self._seen_t) > 2 * SEEN_KEEP and t - self._seen_t[SEEN_KEEP] > 1.0:
            del self._seen_t[:SEEN_KEEP], self._seen_s[:SEEN_KEEP]

    def __call__(
        self, t: float, x: np.ndarray, v: np.ndarray, tool_z: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        s = self.progress()
        if s is not None:
            self._saw(t, s)
        impedance = self.sim.mode == Mode.IMPEDANCE and s is not None
        if impedance and (self.hand is None or self.hand.t_end < t):
            self.hand = SimulatedOperator(
                self._intention,
                t,
                np.inf,
                self.config,
                None if self.wanted_R is None else self._intended_turn,
                self.sim.controller.tcp.R,
            )
        elif not impedance and self.hand is not None and self.hand.t_end == np.inf:
            self.hand.t_end = t + self.config.onset_s  # let go smoothly
        if self.hand is None or not self._seen_t:
            return np.zeros(3), np.zeros(3)
        if impedance and s is not None and self.hand.envelope(t) >= 1.0:
            x_ref, _ = self.sim.reference_point()
            want = self.wanted(s) - x_ref
            if np.linalg.norm(want) > 0.005:
                self.reach.append(float(np.dot(x - x_ref, want) / np.dot(want, want)))
        return self.hand.wrench(t, x, v, tool_z, w)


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
    orientation: np.ndarray | None = None,
    wanted_R: Callable[[float], np.ndarray | None] | None = None,
) -> CorrectionRun:
    """Execute ``y`` at ``t``; correct it over ``segment`` (path time, s) toward ``wanted(s)``.

    ``wanted`` maps the path time of the robot's reference to the point the
    operator wants the pen at (``wanted_R`` to the orientation, (3, 3), if they turn
    the tool too); the operator pushes between the two mode switches (with its own
    reaction time and onset). ``orientation`` (n, 4): the path's (x, y, z, w).
    """
    ref = sim.execute(t, y, execution_id, orientation=orientation)
    hand = CorrectingHand(sim, wanted, operator, wanted_R)
    sim.wrench_sources.append(hand)
    try:
        while not sim.finished:
            s = ref.s - ref.approach_s
            if sim.mode == Mode.POSITION and segment[0] <= s < segment[1]:
                sim.set_mode(Mode.IMPEDANCE)  # "impedance", said by the operator
            elif sim.mode == Mode.IMPEDANCE and s >= segment[1]:
                sim.set_mode(Mode.POSITION)  # "position"
            sim.step(2)
    finally:
        sim.wrench_sources.remove(hand)
        if sim.mode != Mode.POSITION:
            sim.set_mode(Mode.POSITION)
    finished = sim.finished.pop()
    return CorrectionRun(finished.executed, np.asarray(hand.reach))
