"""What the learning service tells the world: events on ``lap/<cell>/learning/event`` and the
Rerun recording: per skill version the paper's Fig. 5 (displacement and forcing term per
axis over one time axis, the region's boundaries), Fig. 6 and the tables
(:mod:`lap_common.bus.figures`), each version a tab of the blueprint."""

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
#: Skills with a tab of their own in the recording's blueprint (the latest ones).
MAX_TABS = 8
#: Versions of a skill whose tables its document shows (the latest ones).
MAX_TABLES = 8
#: Samples of the logged forcing terms (over u in [0, 1]).
FORCING_SAMPLES = 2001


class EventSink(Protocol):
    def put(self, msg: m.LearningEvent) -> None: ...


class Reporter:
    """Publishes events to ``events``; logs to the Rerun stream ``recording()`` returns
    (None: no recording; an OSError opening it disables Rerun with a warning)."""

    def __init__(self, events: EventSink, recording: Callable[[], Any] | None) -> None:
        self._events = events
        self._recording = recording
        #: each skill's last demonstration learned in this process (D1 of its figures)
        self._demos: dict[str, Any] = {}
        self._tabs: list[tuple[str, bool, float]] = []
        #: each skill's version tables (version, markdown), the latest first
        self._tables: dict[str, list[tuple[int, str]]] = {}
        if recording is not None:  # the session's views file exists from the start
            from lap_common.bus import recording as r

            self._save_views(r.default_blueprint())

    @staticmethod
    def _save_views(bp: Any) -> None:
        from lap_common.bus import recording as r

        try:
            r.save_views(bp)
        except OSError as exc:
            log.warning("could not save the views file: %s", exc)

    def event(
        self,
        kind: Any,
        state: m.LearningState,
        *,
        skill: m.SkillInfo | None = None,
        version: m.VersionInfo | None = None,
        message: str = "",
        command: str | None = None,
        active: str | None = None,
    ) -> None:
        ev = m.LearningEvent(skill=skill, kind=kind, state=state, version=version,
                             message=message, command=command, active=active,
                             stamp_s=time.time())  # fmt: skip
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

    def learned(self, name: str, demo: Trajectory, dmp: DMP, traj: Trajectory, n: int,
                metrics: m.VersionMetrics | None = None) -> None:  # fmt: skip
        rec = self._rec()
        if rec is None:
            return
        from lap_common.bus import figures as fg
        from lap_common.bus import recording as r

        d1 = fg.Curve("D1", "demonstration", demo.t, demo.y, demo.orientation)
        self._demos[name] = d1
        l1 = fg.Curve(f"L{n}", "after", traj.t, traj.y, traj.orientation)
        fg.log_fig5(rec, name, n, [d1, l1])
        u = np.linspace(0.0, 1.0, FORCING_SAMPLES)
        fg.log_forcing(rec, name, n, f"L{n}", "after", dmp.duration_s, u, dmp.forcing_term(u))
        fg.log_fig6(rec, name, n, [d1, l1])
        fit = f"L{n} vs D1: {_fmt(None if metrics is None else metrics.fit_rmse_mm)} mm RMS"
        if metrics is not None and metrics.fit_rmse_deg is not None:
            fit += f", {metrics.fit_rmse_deg:.3g}° RMS"
        self._numbers(rec, name, n, f"### {name} L{n}: learned from D1\n\n{fit}")
        self._tab(rec, name, traj.orientation is not None, dmp.duration_s)
        r.log_command(rec, f"learning: {name} L{n} learned")
        r.flush(rec)  # keeps the service's memory flat over many versions

    def adapted(self, name: str, adapted: logic.Adapted, info: m.VersionInfo,
                d2: Trajectory) -> None:  # fmt: skip
        rec = self._rec()
        if rec is None:
            return
        from lap_common.bus import figures as fg
        from lap_common.bus import recording as r
        from lap_common.core.rotation import from_chart

        n, res = info.version, adapted.result
        before, after = res.before_rollout, res.after_rollout
        aligned = res.alignment.aligned
        q_goal = res.before.orientation_goal
        d2_q = None if q_goal is None else from_chart(aligned[:, -3:], q_goal)
        parent = info.parent if info.parent is not None else n - 1
        curves = [
            fg.Curve(f"L{parent}", "before", before.t, before.position, before.orientation),
            fg.Curve(f"D{n} (aligned)", "correction", before.t, aligned[:, :3], d2_q),
            fg.Curve(f"L{n}", "after", after.t, after.position, after.orientation),
        ]
        d1 = self._demos.get(name)
        fg.log_fig5(rec, name, n, ([d1] if d1 is not None else []) + curves,
                    segment_s=info.segment, window_s=info.window)  # fmt: skip
        u = np.linspace(0.0, 1.0, FORCING_SAMPLES)
        for label, role, dmp in ((f"L{parent}", "before", res.before),
                                 (f"L{n}", "after", adapted.dmp)):  # fmt: skip
            fg.log_forcing(rec, name, n, label, role, dmp.duration_s, u, dmp.forcing_term(u))
        fg.log_fig6(rec, name, n, [
            fg.Curve(f"D{n}", "correction", d2.t, d2.y), curves[0], curves[2]])  # fmt: skip
        mt = info.metrics
        seg = info.segment or (0.0, 0.0)
        extra = [
            f"L{n} outside the segment: {_fmt(mt.outside_rms_mm)} mm RMS, "
            f"{_fmt(mt.outside_max_mm)} mm max from L{parent}",
            f"splice {info.splice}; segment {seg[0]:.3f} s to {seg[1]:.3f} s; "
            f"adapted in {_fmt(mt.compute_ms)} ms",
        ]
        self._numbers(rec, name, n, fg.mse_markdown(
            f"{name} L{n}: L{parent} + D{n}",
            [(f"L{parent} vs D{n}", mt.mse_before_full_mm2, mt.mse_before_segment_mm2),
             (f"L{n} vs D{n}", mt.mse_after_full_mm2, mt.mse_after_segment_mm2)],
            orientation=mt.orientation_deg, extra=extra))  # fmt: skip
        self._tab(rec, name, after.orientation is not None, adapted.dmp.duration_s)
        r.log_command(rec, f"learning: {name} L{n} adapted ({info.splice})")
        r.flush(rec)  # keeps the service's memory flat over many versions

    def _numbers(self, rec: Any, name: str, n: int, markdown: str) -> None:
        """The skill's tables document: version ``n``'s first, then the earlier ones (at
        most :data:`MAX_TABLES`)."""
        from lap_common.bus import figures as fg

        tables = [t for t in self._tables.get(name, []) if t[0] != n]
        tables = [(n, markdown), *tables][:MAX_TABLES]
        self._tables[name] = tables
        fg.log_numbers(rec, name, [t for _, t in tables])

    def _tab(self, rec: Any, name: str, pose: bool, duration_s: float) -> None:
        """A tab for the skill ``name`` in the recording's blueprint, sent only when the
        skill is new here (or turns full-pose): every blueprint sent costs the SDK a few MB
        for good (rerun 0.41), so not one per version. The latest skill comes first; at
        most :data:`MAX_TABS` skills have one."""
        import rerun as rr

        from lap_common.bus import figures as fg
        from lap_common.bus import recording as r

        known = {t[0]: t for t in self._tabs}
        if name in known and known[name][1] == pose:
            return
        self._tabs = [t for t in self._tabs if t[0] != name][-(MAX_TABS - 1) :]
        self._tabs.append((name, pose, duration_s))
        tabs = [fg.skill_tab(*t) for t in reversed(self._tabs)]
        bp = r.blueprint_with(tabs)
        rr.send_blueprint(bp, make_active=True, make_default=True, recording=rec)
        self._save_views(bp)  # the same as the session's views file: opened first, see there


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"
