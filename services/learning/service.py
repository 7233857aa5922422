"""The learning service on the Zenoh backbone: the workflow state machine of phases 1-2.

States: ``idle`` → (record) ``recording`` → (stop-record: learn L1) ``idle`` →
(run) ``running`` → (impedance) ``correcting`` → (position: adapt, publish L(n+1))
``finishing`` → (the execution result arrives) ``idle``. ``accept``, ``undo`` and
``redo`` move between versions when no run is in progress (also while finishing).
Commands come as queries on ``lap/learning/command`` or as voice commands on
``lap/speech/command``; a command in the wrong state is answered (query) or published
(voice: a ``rejected`` event) with the reason, and changes nothing.

One lock serialises the workflow; the robot-state subscriber only appends to the
run's sample buffer under its own small lock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, RequestError, Service
from lap_common.core.trajectory import Trajectory
from services.learning import logic
from services.learning.store import SkillStore, StoreError

log = logging.getLogger("lap.learning")

DEFAULT_SKILL = "skill"
#: Robot queries (mode, record, execute) wait this long, s.
ROBOT_TIMEOUT_S = 30.0
#: After ``position``, wait until the run has been recorded this far past the switch
#: (robot time, s) before assembling D2, or at most ``SETTLE_WALL_S`` of wall time.
SETTLE_S = 0.02
SETTLE_WALL_S = 0.05
#: A robot state of the run this much robot time after the previous one is refused, s
#: (the robot publishes every few ms; one state far ahead would hide the rest of the run).
MAX_STATE_GAP_S = 2.0


@dataclass
class Run:
    skill: str
    version: int
    execution_id: str
    reference: Trajectory
    correction_speed: float
    samples: logic.RunSamples
    corrected: bool = False
    position_at: float | None = None  # robot time of the switch back to position


class Learning:
    """Phases 1-2 over a :class:`Service`, backed by a :class:`SkillStore`."""

    def __init__(self, svc: Service, store: SkillStore, *, rerun: bool = True) -> None:
        self.svc = svc
        self.store = store
        self._lock = threading.RLock()
        self._samples_lock = threading.Lock()
        self.state: m.LearningState = "idle"
        #: the skill commands without a name act on: the one changed last
        infos = store.infos()
        latest = max(infos, key=lambda i: max(v.created_s for v in i.versions), default=None)
        self.active: str | None = latest.skill if latest is not None else None
        self._record_skill: str | None = None
        self._record_kernels: int | None = None
        self.run: Run | None = None
        self._runs = 0
        self._rerun = rerun
        #: the rollout of the version being run (computed at run start, not at position)
        self._rollouts: dict[tuple[str, int], Any] = {}
        self._events = svc.publisher(keys.LEARNING_EVENT, m.LearningEvent)
        svc.queryable(keys.LEARNING_COMMAND, m.LearningCommand, self.on_command)
        svc.subscribe(keys.SPEECH_COMMAND, m.SpeechCommand, self.on_speech)
        svc.subscribe(keys.ROBOT_STATE, m.RobotState, self.on_state, queue_size=8192)
        svc.subscribe(keys.ROBOT_EXECUTION_ALL, m.ExecutionResult, self.on_result)

    # ================================================================ entry points

    def on_command(self, cmd: m.LearningCommand) -> m.LearningReply:
        req = cmd.root
        try:
            return self.dispatch(req)
        except StoreError as exc:
            code = m.ErrorCode.NOT_FOUND if "no " in str(exc) else m.ErrorCode.INVALID_REQUEST
            raise RequestError(str(exc), code=code) from None
        except logic.LearningError as exc:
            raise RequestError(str(exc), field=_field_of(req)) from None

    def on_speech(self, cmd: m.SpeechCommand, _key: str) -> None:
        """A voice command: the same as the query of that name, for the active skill."""
        v = cmd.command
        log.info("voice command %s (%r, %.2f)", v.value, cmd.phrase, cmd.confidence)
        try:
            if v == m.VoiceCommand.RECORD:
                self.dispatch(m.RecordCommand())
            elif v == m.VoiceCommand.PRODUCE:
                self.produce()
            elif v == m.VoiceCommand.HALT:
                self.halt("voice command halt")
            else:
                self.dispatch(m.ActionRequest(command=v.value))
        except (RequestError, StoreError, logic.LearningError) as exc:
            log.warning("voice command %s rejected: %s", v.value, exc)
            self._event("rejected", message=str(exc), command=v.value)

    def on_state(self, st: m.RobotState, _key: str) -> None:
        why = logic.implausible_state(st)
        if why is not None:
            raise RequestError(f"robot state refused: {why}")  # counted as rejected
        run = self.run
        if run is None or st.execution_id != run.execution_id:
            return
        with self._samples_lock:
            last = run.samples.t[-1] if run.samples.t else None
            if last is not None and st.sim_time_s > last + MAX_STATE_GAP_S:
                raise RequestError(f"robot state refused: robot time {st.sim_time_s:.6g} s is "
                                 f"{st.sim_time_s - last:.3g} s after the run's previous "
                                 "state")  # fmt: skip
            run.samples.append(
                st.sim_time_s, st.ee_position, st.mode == m.RobotMode.IMPEDANCE, st.progress
            )

    def on_result(self, res: m.ExecutionResult, _key: str) -> None:
        with self._lock:
            run = self.run
            if run is None or res.execution_id != run.execution_id:
                return
            self.run = None
            self.state = "idle"
            msg = f"run {run.execution_id} {res.status}"
            if res.executed is not None:
                try:
                    demo_id = self.store.add_demonstration(
                        run.skill, res.executed.trajectory, "D2 (executed)"
                    )
                    msg += f"; executed run stored as {demo_id}"
                except (StoreError, OSError) as exc:
                    log.error("storing the executed run: %s", exc)
            if not run.corrected:
                msg += "; no correction (no new version)"
            log.info("%s", msg)
            self._event("state", message=msg, skill=run.skill)

    # ================================================================ dispatch

    def dispatch(self, req: Any) -> m.LearningReply:
        handlers: dict[type[Any], Callable[[Any], m.LearningReply]] = {
            m.LearnRequest: self.learn,
            m.AdaptRequest: self.adapt_offline,
            m.GetSkillRequest: self.get,
            m.ListSkillsRequest: self.list,
            m.RecordCommand: self.record,
            m.RunRequest: self.start_run,
            m.ActionRequest: self.action,
            m.ConfigureRequest: self.configure,
            m.DeleteSkillRequest: self.delete,
            m.ExportSkillRequest: self.export,
            m.ImportSkillRequest: self.import_,
        }
        with self._lock:
            return handlers[type(req)](req)

    def _reply(self, skills: list[m.SkillInfo] | None = None, **kw: Any) -> m.LearningReply:
        return m.LearningReply(skills=tuple(skills or ()), state=self.state, **kw)

    def _skill(self, name: str | None) -> str:
        name = name or self.active
        if name is None:
            raise RequestError("no skill yet: teach one first (record, or learn)", field="skill")
        if not self.store.has(name):
            raise RequestError(f"no skill named {name!r}", code=m.ErrorCode.NOT_FOUND,
                               field="skill")  # fmt: skip
        return name

    def _need(self, *states: m.LearningState, command: str) -> None:
        if self.state not in states:
            raise RequestError(
                f"{command}: not possible while {self.state} (only when {' or '.join(states)})",
                field="command",
            )

    # ---------------------------------------------------------------- queries

    def list(self, _req: m.ListSkillsRequest) -> m.LearningReply:
        return self._reply(self.store.infos())

    def get(self, req: m.GetSkillRequest) -> m.LearningReply:
        v = self.store.get(req.skill, req.version)
        info = self.store.skill(req.skill).info()
        return self._reply([info], trajectory=m.TrajectoryMsg.from_trajectory(v.trajectory),
                           message=f"L{v.info.version}")  # fmt: skip

    def configure(self, req: m.ConfigureRequest) -> m.LearningReply:
        skill = self.store.configure(req.skill, req.splice)
        return self._reply([skill.info()], message=f"splice {skill.splice.value}")

    def delete(self, req: m.DeleteSkillRequest) -> m.LearningReply:
        if self.run is not None and self.run.skill == req.skill:
            raise RequestError(f"skill {req.skill!r} is being run; abort first")
        self.store.delete(req.skill)
        if self.active == req.skill:
            self.active = self.store.names()[-1] if self.store.names() else None
        self._event("deleted", message=f"deleted {req.skill}")
        return self._reply(message=f"deleted {req.skill}")

    def export(self, req: m.ExportSkillRequest) -> m.LearningReply:
        archive = self.store.export(req.skill)
        return self._reply([self.store.skill(req.skill).info()], archive=archive)

    def import_(self, req: m.ImportSkillRequest) -> m.LearningReply:
        if req.skill is not None and self.run is not None and self.run.skill == req.skill:
            raise RequestError(f"skill {req.skill!r} is being run; abort first")
        skill = self.store.import_(req.archive, req.skill, req.replace)
        self._event("imported", skill=skill.name, message=f"imported {skill.name}")
        return self._reply([skill.info()], message=f"imported {skill.name}")

    # ---------------------------------------------------------------- phase 1

    def learn(self, req: m.LearnRequest) -> m.LearningReply:
        self._need("idle", command="learn")
        logic.check_path(req.demonstration.trajectory, "demonstration")
        return self._learn(req.skill, req.demonstration.trajectory, req.n_kernels, req.splice)

    def _learn(
        self, name: str, demo: Trajectory, n_kernels: int | None, splice: m.Splice | None = None
    ) -> m.LearningReply:
        learned = logic.learn_version(demo, "pending", n_kernels)
        demo_id = self.store.add_demonstration(name, demo, "D1")
        info = learned.info.model_copy(update={"demonstration": demo_id})
        existing = self.store.has(name)
        skill = self.store.create(
            name,
            learned.dmp,
            learned.trajectory,
            info,
            splice=splice or m.Splice.SMOOTH,
            n_kernels=n_kernels,
            demo_id=demo_id,
        )
        if existing and splice is not None:
            skill = self.store.configure(name, splice)
        self.active = name
        version = skill.version()
        self._event("learned", skill=name, version=version, message=f"L{version.version}")
        self._log_learned(name, demo, learned.dmp, learned.trajectory, version.version)
        return self._reply([skill.info()], trajectory=m.TrajectoryMsg.from_trajectory(
            learned.trajectory), message=f"L{version.version} from {demo_id}")  # fmt: skip

    def record(self, req: m.RecordCommand) -> m.LearningReply:
        self._need("idle", command="record")
        name = req.skill or self.active or DEFAULT_SKILL
        self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.FREE_DRIVE), m.ModeReply)
        try:
            self._robot(keys.ROBOT_RECORD, m.RecordRequest(action="start"), m.RecordReply)
        except RequestError:
            self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)
            raise
        self.state = "recording"
        self._record_skill, self._record_kernels = name, req.n_kernels
        self._event("state", skill=None, message=f"recording a demonstration of {name}",
                    command="record")  # fmt: skip
        return self._reply(message=f"recording {name}: guide the robot, then stop-record")

    def _stop_record(self) -> m.LearningReply:
        self._need("recording", command="stop-record")
        name = self._record_skill or DEFAULT_SKILL
        rec = self._robot(keys.ROBOT_RECORD, m.RecordRequest(action="stop"), m.RecordReply)
        self.state = "idle"
        self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)
        if rec.recording is None:
            raise logic.LearningError("the robot returned no recording")
        traj = rec.recording.trajectory
        return self._learn(name, Trajectory(traj.t - traj.t[0], traj.y), self._record_kernels)

    # ---------------------------------------------------------------- phase 2

    def adapt_offline(self, req: m.AdaptRequest) -> m.LearningReply:
        self._need("idle", command="adapt")
        logic.check_path(req.correction.trajectory, "correction")
        name = self._skill(req.skill)
        skill = self.store.skill(name)
        return self._adapt(name, skill.current, req.correction.trajectory,
                           req.splice or skill.splice, req.region, time.monotonic())  # fmt: skip

    def _adapt(
        self,
        name: str,
        version: int,
        d2: Trajectory,
        splice: m.Splice,
        region: tuple[float, float] | None,
        t_command: float,
    ) -> m.LearningReply:
        t_start = time.monotonic()
        ln = self.store.get(name, version)
        before = self._rollouts.get((name, version))
        adapted = logic.adapt_version(ln.dmp, version, d2, "pending", splice, region, before)
        t_adapted = time.monotonic()
        d2_id = self.store.add_demonstration(name, d2, "D2", save_index=False)
        info = adapted.info.model_copy(update={"demonstration": d2_id})
        info = self.store.add_version(name, adapted.dmp, adapted.trajectory, info)
        t_stored = time.monotonic()
        latency = (t_stored - t_command) * 1000.0
        msg = (
            f"L{info.version} from L{version} and {d2_id} ({splice.value}); {latency:.1f} ms "
            f"(before: {(t_start - t_command) * 1000:.1f}, adapt: "
            f"{(t_adapted - t_start) * 1000:.1f}, store: {(t_stored - t_adapted) * 1000:.1f})"
        )
        self._event("adapted", skill=name, version=info, message=msg)
        log.info("%s: %s", name, msg)
        self._log_adapted(name, adapted, d2)
        mse = (
            m.MsePerAxis(label=f"L{version} vs D2", axes=("x", "y", "z")[: d2.dims],
                         mse_m2=tuple(v * 1e-6 for v in info.metrics.mse_before_full_mm2)),
            m.MsePerAxis(label=f"L{info.version} vs D2", axes=("x", "y", "z")[: d2.dims],
                         mse_m2=tuple(v * 1e-6 for v in info.metrics.mse_after_full_mm2)),
        )  # fmt: skip
        out = m.TrajectoryMsg.from_trajectory(adapted.trajectory)
        return self._reply([self.store.skill(name).info()], mse=mse, message=msg, trajectory=out)

    def start_run(self, req: m.RunRequest) -> m.LearningReply:
        self._need("idle", command="run")
        name = self._skill(req.skill)
        skill = self.store.skill(name)
        ln = self.store.get(name, skill.current)
        self._rollouts = {(name, skill.current): ln.dmp.rollout()}
        self._runs += 1
        execution_id = f"adapt-{name}-v{skill.current}-{int(time.time())}-{self._runs}"
        run = Run(name, skill.current, execution_id, ln.trajectory, req.correction_speed,
                  logic.RunSamples.empty())  # fmt: skip
        self.run = run  # before executing: the first states and the result are ours
        try:
            self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)
            reply = self._robot(
                keys.ROBOT_EXECUTE,
                m.ExecuteRequest(
                    execution_id=execution_id,
                    trajectory=m.TrajectoryMsg.from_trajectory(ln.trajectory),
                    mode=m.RobotMode.POSITION,
                    owner=self.svc.name,
                ),
                m.ExecuteReply,
            )
        except RequestError:
            self.run = None
            raise
        self.state = "running"
        self.active = name
        msg = f"running L{skill.current} of {name} ({reply.expected_duration_s:.1f} s)"
        self._event("state", skill=name, message=msg, command="run")
        return self._reply([skill.info()], message=msg)

    def _impedance(self) -> m.LearningReply:
        self._need("running", command="impedance")
        run = self.run
        assert run is not None
        if run.corrected:
            raise RequestError("impedance: this run was corrected already; run again")
        self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.IMPEDANCE,
                    speed_scale=run.correction_speed), m.ModeReply)  # fmt: skip
        self.state = "correcting"
        self._event("state", skill=run.skill, message="correcting", command="impedance")
        return self._reply(message="impedance mode: correct the robot, then position")

    def _position(self) -> m.LearningReply:
        self._need("correcting", command="position")
        t_command = time.monotonic()
        run = self.run
        assert run is not None
        self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)
        run.corrected = True
        self.state = "finishing"
        t_mode = time.monotonic()
        self._settle(run)
        log.info("position: mode switch %.1f ms, settle %.1f ms",
                 (t_mode - t_command) * 1000, (time.monotonic() - t_mode) * 1000)  # fmt: skip
        with self._samples_lock:
            r = run.samples
            samples = logic.RunSamples(list(r.t), list(r.y), list(r.impedance), list(r.progress))
        d2 = logic.assemble_d2(samples, run.reference)
        skill = self.store.skill(run.skill)
        return self._adapt(run.skill, run.version, d2, skill.splice, None, t_command)

    def _settle(self, run: Run) -> None:
        """Let the recording cover a little of the run after the switch (the window)."""
        with self._samples_lock:
            t_switch = run.samples.t[-1] if run.samples.t else 0.0
        deadline = time.monotonic() + SETTLE_WALL_S
        while time.monotonic() < deadline:
            with self._samples_lock:
                if run.samples.t and run.samples.t[-1] >= t_switch + SETTLE_S:
                    return
            time.sleep(0.002)

    def action(self, req: m.ActionRequest) -> m.LearningReply:
        c = req.command
        if c == "stop-record":
            return self._stop_record()
        if c == "impedance":
            return self._impedance()
        if c == "position":
            return self._position()
        if c == "abort":
            return self.halt("abort")
        self._need("idle", "finishing", command=c)
        name = self._skill(req.skill)
        if c == "accept":
            v = self.store.accept(name)
            kind: Any = "accepted"
        elif c == "undo":
            v = self.store.undo(name)
            kind = "undone"
        else:
            v = self.store.redo(name)
            kind = "redone"
        msg = f"{c}: L{v.version} of {name} is current"
        self._event(kind, skill=name, version=v, message=msg, command=c)
        return self._reply([self.store.skill(name).info()], message=msg)

    # ---------------------------------------------------------------- phase 3 / halt

    def produce(self) -> None:
        with self._lock:
            self._need("idle", command="produce")
            name = self._skill(None)
        cmd = m.ProductionCommand(command="run", skill=name)
        try:
            reply = self.svc.request(keys.PRODUCTION_COMMAND, cmd, m.ProductionReply, timeout=60)
        except RemoteError as exc:
            raise RequestError(f"produce: {exc.reply.message}") from None
        except NoReplyError:
            raise RequestError("produce: the executor does not answer") from None
        # the executor answers at once; its plan and cycles follow on lap/production/event
        self._event("state", skill=name, command="produce",
                    message=f"producing {name}: run {reply.run_id} {reply.state}")  # fmt: skip

    def halt(self, reason: str) -> m.LearningReply:
        """Stop the robot now and end whatever is in progress (nothing is stored)."""
        try:
            self._robot(keys.ROBOT_STOP, m.StopRequest(reason=reason), m.StopReply)
        except RequestError as exc:
            log.error("halt: %s", exc)
        with self._lock:
            if self.state == "recording":
                try:
                    self._robot(keys.ROBOT_RECORD, m.RecordRequest(action="stop"), m.RecordReply)
                except RequestError as exc:
                    log.warning("halt: %s", exc)
                self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION),
                            m.ModeReply)  # fmt: skip
            elif self.state == "correcting":
                self._robot(keys.ROBOT_MODE, m.ModeRequest(mode=m.RobotMode.POSITION),
                            m.ModeReply)  # fmt: skip
            previous, self.state, self.run = self.state, "idle", None
            self._event("state", message=f"halted ({reason}) while {previous}", command="halt")
            return self._reply(message=f"halted while {previous}")

    # ================================================================ helpers

    def _robot(self, key: str, msg: m.Message, reply: type[Any]) -> Any:
        try:
            return self.svc.request(key, msg, reply, timeout=ROBOT_TIMEOUT_S)
        except RemoteError as exc:
            raise RequestError(f"robot: {exc.reply.message}", field=exc.reply.field) from None
        except NoReplyError:
            raise RequestError("the robot does not answer (is robot-sim running?)") from None

    def _event(
        self,
        kind: Any,
        *,
        skill: str | None = None,
        version: m.VersionInfo | None = None,
        message: str = "",
        command: str | None = None,
    ) -> None:
        info = None
        if skill is not None and self.store.has(skill):
            info = self.store.skill(skill).info()
        ev = m.LearningEvent(skill=info, kind=kind, state=self.state, version=version,
                             message=message, command=command, stamp_s=time.time())  # fmt: skip
        try:
            self._events.put(ev)
        except zenoh.ZError as exc:
            log.warning("publishing an event: %s", exc)

    # ---------------------------------------------------------------- rerun

    def _rec(self) -> Any:
        if not self._rerun:
            return None
        try:
            return self.svc.recording
        except OSError as exc:
            log.warning("no Rerun recording: %s", exc)
            self._rerun = False
            return None

    def _log_learned(
        self, name: str, demo: Trajectory, dmp: Any, traj: Trajectory, version: int
    ) -> None:
        rec = self._rec()
        if rec is None:
            return
        from lap_common.bus import recording as r

        r.log_trajectory(rec, f"{name} D1", demo)
        r.log_trajectory(rec, f"{name} L{version}", traj)
        u = np.linspace(0.0, 1.0, 501)
        r.log_forcing_term(rec, f"{name} L{version}", np.exp(-dmp.params.alpha_x * u),
                           dmp.forcing_term(u))  # fmt: skip
        r.log_command(rec, f"learning: {name} L{version} learned")
        r.flush(rec)  # keeps the service's memory flat over many versions

    def _log_adapted(self, name: str, adapted: logic.Adapted, d2: Trajectory) -> None:
        rec = self._rec()
        if rec is None:
            return
        from lap_common.bus import recording as r

        info = adapted.info
        n = info.version
        r.log_trajectory(rec, f"{name} D{n}", d2)
        r.log_trajectory(rec, f"{name} L{n}", adapted.trajectory)
        u = np.linspace(0.0, 1.0, 501)
        r.log_forcing_term(rec, f"{name} L{n}", np.exp(-adapted.dmp.params.alpha_x * u),
                           adapted.dmp.forcing_term(u))  # fmt: skip
        if info.segment is not None and info.window is not None:
            r.log_segment(rec, adapted.trajectory, info.segment, f"{name} segment")
            r.log_segment(rec, adapted.trajectory, info.window, f"{name} window")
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


def _field_of(req: Any) -> str | None:
    if isinstance(req, m.LearnRequest):
        return "demonstration"
    if isinstance(req, m.AdaptRequest):
        return "correction"
    return None
