"""What the learning service tells the world: events on ``lap/learning/event`` and the
Rerun recording (trajectories, forcing terms, segments, MSE per iteration)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import zenoh

from lap_common.bus import messages as m
from lap_common.core.dmp import DMP
from lap_common.core.trajectory import Trajectory
from services.learning import logic

log = logging.getLogger("lap.learning")


class EventSink(Protocol):
    def put(self, msg: m.LearningEvent) -> None: ...


class Reporter:
    """Publishes events to ``events``; logs to the Rerun stream ``recording()`` returns
    (None: no recording; an OSError opening it disables Rerun with a warning)."""

    def __init__(self, events: EventSink, recording: Callable[[], Any] | None) -> None:
        self._events = events
        self._recording = recording

    def event(
        self,
        kind: Any,
        state: m.LearningState,
        *,
        skill: m.SkillInfo | None = None,
        version: m.VersionInfo | None = None,
        message: str = "",
        command: str | None = None,
    ) -> None:
        ev = m.LearningEvent(skill=skill, kind=kind, state=state, version=version,
                             message=message, command=command, stamp_s=time.time())  # fmt: skip
        try:
            self._events.put(ev)
        except zenoh.ZError as exc:
            log.warning("publishing an event: %s", exc)

    # ---------------------------------------------------------------- rerun

    def _rec(self) -> Any:
        if self._recording is None:
            return None
        try:
            return self._recording()
        except OSError as exc:
            log.warning("no Rerun recording: %s", exc)
            self._recording = None
            return None

    def learned(self, name: str, demo: Trajectory, dmp: DMP, traj: Trajectory, n: int) -> None:
        rec = self._rec()
        if rec is None:
            return
        from lap_common.bus import recording as r

        r.log_trajectory(rec, f"{name} D1", demo)
        r.log_trajectory(rec, f"{name} L{n}", traj)
        u = np.linspace(0.0, 1.0, 501)
        r.log_forcing_term(rec, f"{name} L{n}", np.exp(-dmp.params.alpha_x * u),
                           dmp.forcing_term(u))  # fmt: skip
        r.log_command(rec, f"learning: {name} L{n} learned")
        r.flush(rec)  # keeps the service's memory flat over many versions

    def adapted(self, name: str, adapted: logic.Adapted, info: m.VersionInfo,
                d2: Trajectory) -> None:  # fmt: skip
        rec = self._rec()
        if rec is None:
            return
        from lap_common.bus import recording as r

        n = info.version
        r.log_trajectory(rec, f"{name} D{n}", d2)
        r.log_trajectory(rec, f"{name} L{n}", adapted.trajectory)
        u = np.linspace(0.0, 1.0, 501)
        r.log_forcing_term(rec, f"{name} L{n}", np.exp(-adapted.dmp.params.alpha_x * u),
                           adapted.dmp.forcing_term(u))  # fmt: skip
        if info.segment is not None and info.window is not None:
            # one entity per adaptation: the markers of L2's and L3's segments are apart
            r.log_segment(rec, adapted.trajectory, info.segment, f"{name} L{n} segment")
            r.log_segment(rec, adapted.trajectory, info.window, f"{name} L{n} window")
        mt = info.metrics
        for label, values in (
            # one series per comparison over the iterations n (not one entity per version:
            # rerun keeps a few kB per entity for good, which grew the service's memory)
            (f"{name} L(n-1) vs D(n)", mt.mse_before_full_mm2),
            (f"{name} L(n) vs D(n)", mt.mse_after_full_mm2),
            (f"{name} L(n-1) vs D(n) segment", mt.mse_before_segment_mm2),
            (f"{name} L(n) vs D(n) segment", mt.mse_after_segment_mm2),
        ):
            r.log_mse(rec, label, [v * 1e-6 for v in values], iteration=n)
        r.log_command(rec, f"learning: {name} L{n} adapted ({info.splice})")
        r.flush(rec)  # keeps the service's memory flat over many versions
