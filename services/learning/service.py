"""The learning service on the bus: phases 1-2 (teach, adapt) with the persisted store.

Wiring only: commands come as queries on ``lap/<cell>/learning/command`` or as voice commands on
``lap/<cell>/speech/command`` and go to the workflow steps (:mod:`services.learning.workflow`),
each checked against the state table (:mod:`services.learning.states`); robot states and
execution results feed the run. A refusal is a domain error mapped to its error code
(:func:`services.learning.errors.request_error`): answered (query) or published (voice: a
``rejected`` event); it changes nothing. Any other exception is a bug: the runtime logs
its traceback and answers ``internal``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import RequestError, Service
from lap_common.bus.session import current_session
from lap_common.robot.silence import ROBOT_SILENCE_S, check_limit, overslept, robot_silence
from services.learning import logic
from services.learning.errors import DomainError, request_error
from services.learning.report import Reporter
from services.learning.robot import Robot
from services.learning.store import SkillStore
from services.learning.workflow import Workflow

log = logging.getLogger("lap.learning")

#: The robot driver whose liveliness the learning service watches.
ROBOT = "robot-sim"
#: Robot states waiting for the run while its handler is held up (telemetry is never
#: waited for: a state that finds the queue full is lost, counted as ``dropped``): 8 s of
#: the demo's robot (8x real time, 2000 states a wall second), 16 s at 1 kHz, 65 s at
#: robot-sim's default 250 Hz; at most 64 MiB of payloads (TELEMETRY.queue_bytes; a state
#: is about 0.8 KB, so ~13 MB when full).
STATE_QUEUE = 16384
#: How long the robot watch waits for the robot to take a stop (or a mode switch), s.
QUICK_ROBOT_TIMEOUT_S = 2.0


class Learning:
    """Phases 1-2 over a :class:`Service` (or anything with its API), backed by a
    :class:`SkillStore`."""

    def __init__(
        self,
        svc: Service | Any,
        store: SkillStore,
        *,
        rerun: bool = True,
        library: Any | None = None,
        cell: str | None = None,
        robot_silence_s: float | None = ROBOT_SILENCE_S,
        watch: bool = True,
    ) -> None:
        """``library``: what queries the library's space (``lap/library``; a
        :class:`~services.learning.library.LibraryLink`, or a fake bus's service in tests);
        ``cell``: this service's cell (default ``LAP_CELL``); ``robot_silence_s``: a run
        whose robot sends no state this long is dropped and the robot told to stop
        (:func:`~lap_common.robot.silence.robot_silence`; None: not watched, for a test's
        robot that only sends states when told); ``watch``: start the thread that checks it
        every 0.25 s (False: a test calls :meth:`check_robot` itself)."""
        self.svc = svc
        self.store = store
        recording: Callable[[], Any] | None = (lambda: svc.recording) if rerun else None
        report = Reporter(svc.publisher(keys.LEARNING_EVENT, m.LearningEvent), recording)
        cell = cell or keys.current_cell()
        self.flow = Workflow(Robot(svc), store, report, svc, library=library, cell=cell,
                             session=current_session())  # fmt: skip
        bad = store.damaged()
        if bad:
            svc.counters.inc("store", "quarantined", len(bad))
            for d in bad:
                log.error("skill folder %s quarantined: %s", d.folder, d.problem)
        svc.queryable(keys.LEARNING_COMMAND, m.LearningCommand, self.on_command)
        svc.subscribe(keys.SPEECH_COMMAND, m.SpeechCommand, self.on_speech)
        self._last_seq: int | None = None  # before the subscription that reads it
        svc.subscribe(keys.ROBOT_STATE, m.RobotState, self.on_state, queue_size=STATE_QUEUE)
        svc.subscribe(keys.ROBOT_EXECUTION_ALL, m.ExecutionResult, self.on_result)
        # A robot that goes away (crashed, or its host cut off) never sends the result of
        # the run it had: robot-sim stops a motion whose owner it loses, and its
        # "stopped" cannot reach us. Without this the service would wait in `running`.
        svc.watch_alive(keys.alive(ROBOT), self._on_robot_alive)
        # ... nor one whose states stopped while its token stayed (lap_common.robot.silence)
        self._silence_s = check_limit(robot_silence_s)
        self._watched: tuple[str, float] | None = None  # (execution id, first seen)
        #: the watch's own robot client: a stop that is not answered within 2 s is reported
        #: (the workflow's waits 30 s for a mode switch or an execute)
        self._quick_robot = Robot(svc, timeout_s=QUICK_ROBOT_TIMEOUT_S)
        if robot_silence_s is not None and watch:
            threading.Thread(target=self._watch_robot, name="robot-watch", daemon=True).start()

    @property
    def state(self) -> m.LearningState:
        return self.flow.state

    # ================================================================ entry points

    def on_command(self, cmd: m.LearningCommand) -> m.LearningReply:
        req = cmd.root
        try:
            return self.dispatch(req)
        except (DomainError, logic.LearningError) as exc:
            raise request_error(exc, _field_of(req)) from None

    def on_speech(self, cmd: m.SpeechCommand, _key: str) -> None:
        """A voice command: the same as the query of that name, for the active skill."""
        v = cmd.command
        log.info("voice command %s (%r, %.2f)", v.value, cmd.phrase, cmd.confidence)
        try:
            if v == m.VoiceCommand.PRODUCE:
                self.produce()
            elif v == m.VoiceCommand.HALT:
                self.halt("voice command halt")
            elif v == m.VoiceCommand.RECORD:
                self.dispatch(m.RecordCommand())
            elif v == m.VoiceCommand.RUN:
                self.dispatch(m.RunRequest())
            elif v == m.VoiceCommand.NEW_SKILL:
                with self.flow.lock:
                    self.flow.new_skill()
            else:
                self.dispatch(m.ActionRequest(command=v.value))
        except (DomainError, logic.LearningError) as exc:
            log.warning("voice command %s rejected: %s", v.value, exc)
            self.flow.report.event("rejected", self.flow.state, message=str(exc),
                                   command=v.value, active=self.flow.focus)  # fmt: skip

    def on_state(self, st: m.RobotState, _key: str) -> None:
        # states lost anywhere on the way (a transmission queue of robot-sim's or the
        # router's, or our full queue: that one is also ``dropped``) show as a gap in the
        # robot's sequence numbers; ``dropped`` alone never saw the first two
        last, self._last_seq = self._last_seq, st.seq
        if last is not None and st.seq > last + 1:
            self.svc.counters.inc(keys.ROBOT_STATE, "lost", st.seq - last - 1)
        why = logic.implausible_state(st)
        if why is None:
            why = self.flow.add_state(st.execution_id, st.sim_time_s, st.ee_position,
                                      st.mode == m.RobotMode.IMPEDANCE, st.progress,
                                      st.ee_orientation)  # fmt: skip
        if why is not None:
            raise RequestError(f"robot state refused: {why}")  # counted as rejected

    def on_result(self, res: m.ExecutionResult, _key: str) -> None:
        with self.flow.lock:
            self.flow.finished(res)

    def _on_robot_alive(self, _name: str, alive: bool) -> None:  # zenoh thread: never block
        if not alive:  # the lock may be held by a step waiting on the robot: not here
            threading.Thread(target=self.robot_lost, name="robot-lost", daemon=True).start()

    def robot_lost(self) -> None:
        """robot-sim's token went: end a recording or run in progress (nothing of it is
        stored; what was acknowledged before, an L(n+1) included, stays)."""
        with self.flow.lock:
            self.flow.robot_lost(f"{ROBOT} went away (crashed or lost its connection)")

    def _watch_robot(self) -> None:
        assert self._silence_s is not None
        period = min(0.25, self._silence_s / 4)
        before = time.monotonic()
        while not self.svc.stopping:
            time.sleep(period)
            now = time.monotonic()
            late, before = overslept(before, now, period), now
            if late:  # this process was held up: the states it missed may still be on
                continue  # their way in; judge after Zenoh has handed them over
            try:
                self.check_robot(now)
            except Exception:  # a bug here must not end the watch
                log.exception("watching the robot's states")

    def check_robot(self, now: float) -> None:
        """A run whose robot has sent no state for ``robot_silence_s`` (arrival times, so a
        state handler held up behind a step does not count) ends, under the workflow's
        lock (no command starts anything meanwhile): the robot is told to stop (and back
        to position mode after a correction), then the run is dropped as if the robot had
        gone (idle, nothing of it stored; the event says whether the robot answered).
        ``now``: ``time.monotonic()``."""
        run = self.flow.run
        if run is None or self._silence_s is None:
            self._watched = None
            return
        if self._watched is None or self._watched[0] != run.execution_id:
            self._watched = (run.execution_id, now)
        last = self.svc.last_arrival(keys.ROBOT_STATE)
        silent = robot_silence(self._watched[1], last, now, self._silence_s)
        if silent is None:
            return
        with self.flow.lock:
            # not ended meanwhile (its result, a halt), and still no state since the reading
            if self.flow.run is not run or self.svc.last_arrival(keys.ROBOT_STATE) != last:
                return
            self._watched = None
            reason = f"{ROBOT} sent no state for {silent:.1f} s"
            log.error("%s during run %s: stopping it", reason, run.execution_id)
            unanswered = []
            try:  # nothing may go on moving for a run that is no more
                self._quick_robot.stop(reason)
            except DomainError as exc:
                unanswered.append(f"stop: {exc}")
            if self.flow.state == "correcting":  # not left compliant
                try:
                    self._quick_robot.mode(m.RobotMode.POSITION)
                except DomainError as exc:
                    unanswered.append(f"position mode: {exc}")
            if unanswered:
                log.error("after %s: %s", reason, "; ".join(unanswered))
                reason += f" (and it did not take the {' or the '.join(unanswered)})"
            self.flow.robot_lost(reason)

    # ================================================================ dispatch

    def dispatch(self, req: Any) -> m.LearningReply:
        """One command (a query's, or a voice command's) under the workflow's lock."""
        f = self.flow
        if isinstance(req, m.ActionRequest) and req.command == "abort":
            return self.halt("abort")
        with f.lock:
            match req:
                case m.ListSkillsRequest():
                    return f.list()
                case m.GetSkillRequest():
                    return f.get(req.skill, req.version)
                case m.ConfigureRequest():
                    return f.configure(req.skill, req.splice)
                case m.DeleteSkillRequest():
                    return f.delete(req.skill)
                case m.ExportSkillRequest():
                    return f.export(req.skill)
                case m.ImportSkillRequest():
                    return f.import_(req)
                case m.PublishSkillRequest():
                    return f.publish(req)
                case m.FetchSkillRequest():
                    return f.fetch(req)
                case m.LearnRequest():
                    return f.learn(req.skill, req.demonstration.trajectory, req.n_kernels,
                                   req.splice)  # fmt: skip
                case m.AdaptRequest():
                    return f.adapt(req.skill, req.correction.trajectory, req.splice, req.region)
                case m.RecordCommand():
                    return f.record(req.skill, req.n_kernels)
                case m.RunRequest():
                    return f.start_run(req.skill, req.correction_speed)
                case m.ActionRequest(command="stop-record"):
                    return f.stop_record()
                case m.ActionRequest(command="impedance"):
                    return f.impedance()
                case m.ActionRequest(command="position"):
                    return f.position()
                case m.ActionRequest(command="status"):
                    return f.status()
                case m.ActionRequest():
                    return f.action(req.command, req.skill)
        raise TypeError(f"no step for {type(req).__name__}")  # the schema admits no other

    def produce(self) -> None:
        with self.flow.lock:
            name = self.flow.produce_target()
        self.flow.produce(name)

    def halt(self, reason: str) -> m.LearningReply:
        """Stop the robot now (before taking the lock: never behind a step), then end
        whatever is in progress (nothing is stored)."""
        previous = self.flow.state  # the stop's result may end the run before we lock
        try:
            self.flow.robot.stop(reason)
        except DomainError as exc:
            log.error("halt: %s", exc)
        with self.flow.lock:
            return self.flow.end(reason, previous)


def _field_of(req: Any) -> str | None:
    if isinstance(req, m.LearnRequest):
        return "demonstration"
    if isinstance(req, m.AdaptRequest):
        return "correction"
    return None
