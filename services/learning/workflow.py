"""The workflow steps of phases 1-2: record, learn, run, correct (impedance → position:
adapt), adapt offline, accept / undo / redo, produce, halt.

Each step first asks the state table (:mod:`services.learning.states`) whether it may
run now; a refusal changes nothing. The state changes only when the step has done what
it says (the robot answered, the store wrote). One lock serialises the steps; the robot
states of a run are appended under their own small lock.
"""

from __future__ import annotations

import base64
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.library import ReleaseError, check_release, decode_archive
from lap_common.bus.runtime import NoReplyError, RemoteError
from lap_common.core.trajectory import Trajectory
from services.learning import library, logic, states
from services.learning.errors import (
    LibraryError,
    NoSkillError,
    NotAcceptedError,
    ProduceError,
    RobotError,
    SkillBusyError,
)
from services.learning.report import Reporter
from services.learning.robot import Robot
from services.learning.store import SkillExistsError, SkillStore, StoreError

log = logging.getLogger("lap.learning")

DEFAULT_SKILL = "skill"
#: After ``position``, wait until the run has been recorded this far past the switch
#: (robot time, s) before assembling D2, or at most ``SETTLE_WALL_S`` of wall time.
SETTLE_S = 0.02
SETTLE_WALL_S = 0.05
#: A robot state of the run this much robot time after the previous one is held back, s
#: (the robot publishes every few ms; one state far ahead would hide the rest of the run):
#: it is taken only when the next state follows it within this gap, i.e. the stream goes
#: on from there (the states between were lost, e.g. dropped by a full queue on a loaded
#: machine), and dropped when the next one follows the run's previous state instead. A
#: run was locked out for good by one lost stretch: every later state was "24 s after the
#: run's previous state" and the correction was never seen.
MAX_STATE_GAP_S = 2.0
#: The executor gets this long to accept a production run, s.
PRODUCE_TIMEOUT_S = 60.0
#: The library gets this long to store or send a release (up to 32 MiB), s.
LIBRARY_TIMEOUT_S = 60.0


class Producer(Protocol):
    def request(self, key: str, msg: Any, reply: type[Any], *, timeout: float = 5.0) -> Any: ...


@dataclass
class Run:
    """One adaptation run on the robot: what runs, and the robot states recorded."""

    skill: str
    version: int
    execution_id: str
    reference: Trajectory
    correction_speed: float
    samples: logic.RunSamples
    corrected: bool = False
    #: a state far ahead of the samples, held until the next one says whether the stream
    #: goes on from it (MAX_STATE_GAP_S): (t, y, impedance, progress, orientation)
    ahead: tuple[float, tuple[float, float, float], bool, float,
                 tuple[float, float, float, float]] | None = None  # fmt: skip


class Workflow:
    """The learning workflow over a robot, a store and a reporter."""

    def __init__(
        self,
        robot: Robot,
        store: SkillStore,
        report: Reporter,
        producer: Producer,
        clock: Callable[[], float] = time.time,
        library: Producer | None = None,
        cell: str = keys.DEFAULT_CELL,
        session: str | None = None,
    ) -> None:
        self.robot = robot
        self.store = store
        self.report = report
        self.producer = producer
        self.clock = clock
        #: the skill library's space (lap/library), None: no library
        self.library = library
        self.cell = cell
        self.session = session
        self.lock = threading.RLock()
        self.samples_lock = threading.Lock()
        self.state: m.LearningState = "idle"
        #: the skill commands without a name act on: the one changed last
        infos = store.infos()
        latest = max(infos, key=lambda i: max(v.created_s for v in i.versions), default=None)
        self.active: str | None = latest.skill if latest is not None else None
        self._record: tuple[str, int | None] | None = None  # skill, kernels
        self.run: Run | None = None
        self._runs = 0
        #: the rollout of the version being run (computed at run start, not at position)
        self._rollouts: dict[tuple[str, int], Any] = {}

    # ================================================================ helpers

    def _check(self, command: str) -> None:
        states.check(self.state, command)

    def reply(self, skills: list[m.SkillInfo] | None = None, **kw: Any) -> m.LearningReply:
        return m.LearningReply(skills=tuple(skills or ()), state=self.state, **kw)

    @property
    def focus(self) -> str | None:
        """The skill commands act on now: while recording the one being taught, else the
        active one."""
        return self._record[0] if self._record is not None else self.active

    def event(self, kind: Any, *, skill: str | None = None, **kw: Any) -> None:
        info = self.store.skill(skill).info() if skill and self.store.has(skill) else None
        self.report.event(kind, self.state, skill=info, active=self.focus, **kw)

    def skill_name(self, name: str | None) -> str:
        """The named skill, or the active one; it must exist."""
        name = name or self.active
        if name is None:
            raise NoSkillError("no skill yet: teach one first (record, or learn)")
        self.store.skill(name)  # NotFoundError / QuarantinedError
        return name

    def _not_running(self, name: str | None) -> None:
        if name is not None and self.run is not None and self.run.skill == name:
            raise SkillBusyError(f"skill {name!r} is being run; abort first")

    # ================================================================ the store

    def list(self) -> m.LearningReply:
        self._check("list")
        return self.reply(self.store.infos(), damaged=tuple(self.store.damaged()))

    def get(self, name: str, version: int | None) -> m.LearningReply:
        self._check("get")
        v = self.store.get(name, version)
        return self.reply([self.store.skill(name).info()],
                          trajectory=m.TrajectoryMsg.from_trajectory(v.trajectory),
                          message=f"L{v.info.version}")  # fmt: skip

    def configure(self, name: str, splice: m.Splice | None) -> m.LearningReply:
        self._check("configure")
        skill = self.store.configure(name, splice)
        return self.reply([skill.info()], message=f"splice {skill.splice.value}")

    def delete(self, name: str) -> m.LearningReply:
        self._check("delete")
        self._not_running(name)
        self.store.delete(name)
        if self.active == name:
            names = self.store.names()
            self.active = names[-1] if names else None
        self.event("deleted", message=f"deleted {name}")
        return self.reply(message=f"deleted {name}")

    def export(self, name: str) -> m.LearningReply:
        self._check("export")
        archive = self.store.export(name)
        return self.reply([self.store.skill(name).info()], archive=archive)

    def import_(self, req: m.ImportSkillRequest) -> m.LearningReply:
        """A whole archive, or one part of an upload (the last part imports)."""
        self._check("import")
        self._not_running(req.skill)
        verify = logic.check_producible
        if req.upload is None:
            skill = self.store.import_(req.archive, req.skill, req.replace, verify)
        else:
            size = self.store.upload_part(req.upload, req.part, req.archive)
            if not req.last:
                return self.reply(message=f"upload {req.upload}: part {req.part} received "
                                  f"({size} bytes so far)")  # fmt: skip
            skill = self.store.import_upload(req.upload, req.skill, req.replace, verify)
        self.event("imported", skill=skill.name, message=f"imported {skill.name}")
        return self.reply([skill.info()], message=f"imported {skill.name}")

    # ================================================================ the library

    def _library(self) -> Producer:
        if self.library is None:
            raise LibraryError("this learning service has no skill library")
        return self.library

    def _ask_library(self, key: str, msg: Any, timeout: float) -> m.LibraryReply:
        try:
            reply: m.LibraryReply = self._library().request(key, msg, m.LibraryReply,
                                                            timeout=timeout)  # fmt: skip
        except RemoteError as exc:
            raise LibraryError(f"the library refused: {exc.reply.message}", exc.reply.code,
                               exc.reply.field) from None  # fmt: skip
        except NoReplyError as exc:
            raise LibraryError(f"the library does not answer on lap/library/{key} ({exc}); "
                               "start it: lap up --library, or python -m services.library"
                               ) from None  # fmt: skip
        return reply

    def publish(self, req: m.PublishSkillRequest) -> m.LearningReply:
        """An accepted version with its lineage and provenance → a library release."""
        self._check("publish")
        skill = self.store.skill(req.skill)
        v = skill.version(req.version)
        if not v.accepted:
            raise NotAcceptedError(
                f"publish {req.skill}: L{v.version} is not accepted; accept it first (the "
                f"voice command accept, or lap skills accept {req.skill})"
            )
        raw, lineage, demos = self.store.library_archive(req.skill, v.version,
                                                         req.demonstrations)  # fmt: skip
        if len(raw) > m.MAX_LIBRARY_ARCHIVE_BYTES:
            raise LibraryError(
                f"publish {req.skill}: L{v.version}'s archive is {len(raw) / 2**20:.1f} MiB; the "
                f"library holds at most {m.MAX_LIBRARY_ARCHIVE_BYTES >> 20} MiB (publish it "
                "without demonstrations: --no-demos)"
            )
        prov = library.provenance(self.cell, req.skill, lineage, skill.splice, raw, demos,
                                  self.session, self.clock())  # fmt: skip
        msg = m.LibraryPublishRequest(provenance=prov,
                                      archive=base64.b64encode(raw).decode("ascii"))  # fmt: skip
        reply = self._ask_library(keys.library_publish(self.cell, req.skill), msg,
                                  LIBRARY_TIMEOUT_S)  # fmt: skip
        self.event("published", skill=req.skill, version=v, message=reply.message,
                   command="publish")  # fmt: skip
        return self.reply([skill.info()], message=reply.message)

    def fetch(self, req: m.FetchSkillRequest) -> m.LearningReply:
        """A library release → this cell's store, checked as an import (every version's
        trajectory against the robot's limits and workspace), with its provenance."""
        self._check("fetch")
        target = req.name or req.skill
        self._not_running(target)
        self.store.writable(target)
        cell = req.source_cell or self._only_source(req.skill)
        reply = self._ask_library(keys.library_skill(cell, req.skill),
                                  m.LibraryFetchRequest(release=req.release),
                                  LIBRARY_TIMEOUT_S)  # fmt: skip
        if len(reply.releases) != 1 or reply.archive is None:
            raise LibraryError(f"fetch {cell}/{req.skill}: the library sent no release")
        prov = reply.releases[0]
        try:
            raw = decode_archive(reply.archive)
            check_release(prov, raw, cell, req.skill)
        except ReleaseError as exc:
            raise LibraryError(f"fetch {cell}/{req.skill}: {exc}") from None
        if req.release is not None and prov.release != req.release:
            raise LibraryError(f"fetch {cell}/{req.skill}: asked for release {req.release}, "
                               f"got {prov.release}")  # fmt: skip
        if self.store.has(target):
            have = self.store.skill(target)
            was = have.provenance
            same = was is not None and was.content_sha256 == prov.content_sha256
            untouched = [v.version for v in have.versions] == [v.version for v in prov.lineage]
            if same and untouched and have.current == prov.version:
                text = f"{target} is already {library.describe(prov)}; nothing changed"
                return self.reply([have.info()], message=text)
            if not req.replace:
                origin = "taught or imported here"
                if was is not None:
                    origin = f"fetched from {library.describe(was)}"
                    if not (same and untouched):
                        origin += ", changed here since"
                raise SkillExistsError(
                    f"fetch {cell}/{req.skill}: cell {self.cell} has a skill {target!r} already "
                    f"(L{have.current}, {len(have.versions)} version(s), {origin}); fetch it "
                    "under another name (--name NEW) or replace it (--replace)"
                )
        got = prov.model_copy(update={"fetched_s": self.clock()})
        skill = self.store.import_release(raw, got, target, req.replace, logic.check_producible)
        msg = f"fetched {library.describe(got)} as {target}"
        self.active = target
        self.event("fetched", skill=target, message=msg, command="fetch")
        return self.reply([skill.info()], message=msg)

    def _only_source(self, skill: str) -> str:
        """The one cell that published ``skill`` (fetch without a source cell)."""
        found = self._ask_library(keys.LIBRARY_INDEX, m.LibraryListRequest(skill=skill), 10.0)
        cells = sorted({p.source_cell for p in found.releases})
        if not cells:
            raise LibraryError(f"fetch {skill}: the library has no skill {skill!r}",
                               m.ErrorCode.NOT_FOUND, "skill")  # fmt: skip
        if len(cells) > 1:
            raise LibraryError(f"fetch {skill}: published by the cells {', '.join(cells)}; name "
                               "one (--from CELL)", field="source_cell")  # fmt: skip
        return cells[0]

    # ================================================================ phase 1

    def learn(self, name: str, demo: Trajectory, n_kernels: int | None,
              splice: m.Splice | None) -> m.LearningReply:  # fmt: skip
        self._check("learn")
        logic.check_path(demo, "demonstration")
        return self._learn(name, demo, n_kernels, splice)

    def _learn(
        self,
        name: str,
        demo: Trajectory,
        n_kernels: int | None,
        splice: m.Splice | None = None,
        command: str = "learn",
    ) -> m.LearningReply:
        self._not_running(name)
        learned = logic.learn_version(demo, "pending", n_kernels)
        skill = self.store.create(name, learned.dmp, learned.trajectory, learned.info,
                                  demo=demo, splice=splice, n_kernels=n_kernels)  # fmt: skip
        self.active = name
        version = skill.version()
        self.event("learned", skill=name, version=version, message=f"L{version.version}",
                   command=command)  # fmt: skip
        self.report.learned(name, demo, learned.dmp, learned.trajectory, version.version,
                            version.metrics)  # fmt: skip
        return self.reply([skill.info()],
                          trajectory=m.TrajectoryMsg.from_trajectory(learned.trajectory),
                          message=f"L{version.version} from {version.demonstration}")  # fmt: skip

    def record(self, name: str | None, n_kernels: int | None,
               command: str = "record") -> m.LearningReply:  # fmt: skip
        """Teach ``name`` (default: the active skill again, its next L1; or ``skill``)."""
        self._check(command)
        name = name or self.active or DEFAULT_SKILL
        self.store.writable(name)  # a bad or quarantined name: refused before the robot moves
        self.robot.mode(m.RobotMode.FREE_DRIVE)
        try:
            self.robot.record("start")
        except RobotError:
            self.robot.mode(m.RobotMode.POSITION)
            raise
        self.state = "recording"
        self._record = (name, n_kernels)
        self.event("state", message=f"recording a demonstration of {name}", command=command)
        return self.reply(message=f"recording {name}: guide the robot, then stop-record")

    def new_skill(self) -> m.LearningReply:
        """Teach a new skill: the next free name (``skill``, ``skill-2``, ...), recorded."""
        self._check("new-skill")
        return self.record(self.store.free_name(DEFAULT_SKILL), None, command="new-skill")

    def status(self) -> m.LearningReply:
        """Where the operator is: the skill commands act on, its current version, the
        state and what is possible now (a ``status`` event, which the speech service
        speaks)."""
        self._check("status")
        name = self.focus
        skill = self.store.skill(name) if name is not None and self.store.has(name) else None
        if name is None:
            where = "no skill yet"
        elif skill is None:
            where = f"{name} (not learned yet)"
        else:
            v = skill.version()
            where = (f"{name}: L{v.version}{' (accepted)' if v.accepted else ''}, "
                     f"{len(skill.versions)} version(s)")  # fmt: skip
        msg = f"{where}; {self.state}; say now: {', '.join(states.voice_possible(self.state))}"
        self.event("status", skill=name, message=msg, command="status")
        return self.reply([skill.info()] if skill is not None else None, message=msg)

    def stop_record(self) -> m.LearningReply:
        self._check("stop-record")
        name, n_kernels = self._record or (DEFAULT_SKILL, None)
        rec = self.robot.record("stop")
        self.state = "idle"
        self._record = None
        self.robot.mode(m.RobotMode.POSITION)
        if rec.recording is None:
            raise logic.LearningError("the robot returned no recording")
        traj = rec.recording.trajectory
        return self._learn(name, traj.replace(t=traj.t - traj.t[0]), n_kernels,
                           command="stop-record")  # fmt: skip

    # ================================================================ phase 2

    def adapt(self, name: str | None, d2: Trajectory, splice: m.Splice | None,
              region: tuple[float, float] | None) -> m.LearningReply:  # fmt: skip
        self._check("adapt")
        logic.check_path(d2, "correction")
        name = self.skill_name(name)
        skill = self.store.skill(name)
        return self._adapt(name, skill.current, d2, splice or skill.splice, region,
                           time.monotonic())  # fmt: skip

    def _adapt(
        self,
        name: str,
        version: int,
        d2: Trajectory,
        splice: m.Splice,
        region: tuple[float, float] | None,
        t_command: float,
        command: str = "adapt",
    ) -> m.LearningReply:
        t_start = time.monotonic()
        ln = self.store.get(name, version)
        before = self._rollouts.get((name, version))
        adapted = logic.adapt_version(ln.dmp, version, d2, "pending", splice, region, before)
        t_adapted = time.monotonic()
        info = self.store.add_version(name, adapted.dmp, adapted.trajectory, adapted.info,
                                      demo=d2)  # fmt: skip
        t_stored = time.monotonic()
        latency = (t_stored - t_command) * 1000.0
        msg = (
            f"L{info.version} from L{version} and {info.demonstration} ({splice.value}); "
            f"{latency:.1f} ms (before: {(t_start - t_command) * 1000:.1f}, adapt: "
            f"{(t_adapted - t_start) * 1000:.1f}, store: {(t_stored - t_adapted) * 1000:.1f})"
        )
        self.event("adapted", skill=name, version=info, message=msg, command=command)
        log.info("%s: %s", name, msg)
        self.report.adapted(name, adapted, info, d2)
        axes = ("x", "y", "z")[: d2.dims]
        mse = (
            m.MsePerAxis(label=f"L{version} vs D2", axes=axes,
                         mse_m2=tuple(v * 1e-6 for v in info.metrics.mse_before_full_mm2)),
            m.MsePerAxis(label=f"L{info.version} vs D2", axes=axes,
                         mse_m2=tuple(v * 1e-6 for v in info.metrics.mse_after_full_mm2)),
        )  # fmt: skip
        out = m.TrajectoryMsg.from_trajectory(adapted.trajectory)
        return self.reply([self.store.skill(name).info()], mse=mse, message=msg, trajectory=out)

    def start_run(self, name: str | None, correction_speed: float) -> m.LearningReply:
        self._check("run")
        name = self.skill_name(name)
        skill = self.store.skill(name)
        ln = self.store.get(name, skill.current)
        self._runs += 1
        execution_id = f"adapt-{name}-v{skill.current}-{int(self.clock())}-{self._runs}"
        run = Run(name, skill.current, execution_id, ln.trajectory, correction_speed,
                  logic.RunSamples.empty())  # fmt: skip
        rollout = ln.dmp.rollout()
        self.robot.mode(m.RobotMode.POSITION)
        self.run = run  # before executing: the first states and the result are ours
        try:
            reply = self.robot.execute(execution_id, ln.trajectory)
        except BaseException:
            self.run = None
            raise
        self._rollouts = {(name, skill.current): rollout}
        self.state = "running"
        self.active = name
        msg = f"running L{skill.current} of {name} ({reply.expected_duration_s:.1f} s)"
        self.event("state", skill=name, message=msg, command="run")
        return self.reply([skill.info()], message=msg)

    def impedance(self) -> m.LearningReply:
        self._check("impedance")
        run = self.run
        assert run is not None
        self.robot.mode(m.RobotMode.IMPEDANCE, speed_scale=run.correction_speed)
        self.state = "correcting"
        self.event("state", skill=run.skill, message="correcting", command="impedance")
        return self.reply(message="impedance mode: correct the robot, then position")

    def position(self) -> m.LearningReply:
        self._check("position")
        t_command = time.monotonic()
        run = self.run
        assert run is not None
        self.robot.mode(m.RobotMode.POSITION)
        run.corrected = True
        self.state = "finishing"  # the robot follows the rest of L(n) in position mode
        t_mode = time.monotonic()
        self._settle(run)
        log.info("position: mode switch %.1f ms, settle %.1f ms",
                 (t_mode - t_command) * 1000, (time.monotonic() - t_mode) * 1000)  # fmt: skip
        with self.samples_lock:
            r = run.samples
            samples = r.copy()
        d2 = logic.assemble_d2(samples, run.reference)
        skill = self.store.skill(run.skill)
        return self._adapt(run.skill, run.version, d2, skill.splice, None, t_command,
                           command="position")  # fmt: skip

    def _settle(self, run: Run) -> None:
        """Let the recording cover a little of the run after the switch (the window)."""
        with self.samples_lock:
            t_switch = run.samples.t[-1] if run.samples.t else 0.0
        deadline = time.monotonic() + SETTLE_WALL_S
        while time.monotonic() < deadline:
            with self.samples_lock:
                if run.samples.t and run.samples.t[-1] >= t_switch + SETTLE_S:
                    return
            time.sleep(0.002)

    def add_state(self, execution_id: str | None, t: float, y: tuple[float, float, float],
                  impedance: bool, progress: float,
                  orientation_wxyz: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0),
                  ) -> str | None:  # fmt: skip
        """A robot state: appended to the run it belongs to. Returns why it is refused
        (a jump far ahead of the run's previous state), or None."""
        run = self.run
        if run is None or execution_id != run.execution_id:
            return None
        state = (t, y, impedance, progress, orientation_wxyz)
        with self.samples_lock:
            last = run.samples.t[-1] if run.samples.t else None
            held, run.ahead = run.ahead, None
            if last is not None and t > last + MAX_STATE_GAP_S:
                if held is not None and held[0] < t <= held[0] + MAX_STATE_GAP_S:
                    # the stream goes on from the held state: a gap, not one stray state
                    log.warning("run %s: no robot state from %.3f to %.3f s (lost); the run "
                                "goes on from there", run.execution_id, last, held[0])  # fmt: skip
                    run.samples.append(*held)
                    run.samples.append(*state)
                    return None
                run.ahead = state
                return (f"robot time {t:.6g} s is {t - last:.3g} s after the run's previous "
                        "state (held: taken if the next state follows it)")  # fmt: skip
            run.samples.append(*state)
        return None

    def finished(self, res: m.ExecutionResult) -> None:
        """The execution result of a run: store the executed run; idle again."""
        run = self.run
        if run is None or res.execution_id != run.execution_id:
            return
        self.run = None
        if self.state == "correcting":  # the run ended under the operator's hand
            try:
                self.robot.mode(m.RobotMode.POSITION)
            except RobotError as exc:
                log.error("back to position mode after the run: %s", exc)
        self.state = "idle"
        msg = f"run {run.execution_id} {res.status}"
        if res.message:
            msg += f" ({res.message})"
        if res.executed is not None:
            try:
                demo_id = self.store.add_demonstration(
                    run.skill, res.executed.trajectory, "D2 (executed)"
                )
                msg += f"; executed run stored as {demo_id}"
            except StoreError as exc:
                log.error("storing the executed run: %s", exc)
                msg += f"; the executed run was not stored: {exc}"
        if not run.corrected:
            msg += "; no correction (no new version)"
        log.info("%s", msg)
        self.event("state", skill=run.skill, message=msg)

    def action(self, command: str, name: str | None) -> m.LearningReply:
        """accept / undo / redo / reset of the named or active skill."""
        self._check(command)
        name = self.skill_name(name)
        if command == "accept":
            v = self.store.accept(name)
            kind: Any = "accepted"
        elif command == "undo":
            v = self.store.undo(name)
            kind = "undone"
        elif command == "reset":
            v = self.store.reset(name)
            kind = "reset"
        else:
            v = self.store.redo(name)
            kind = "redone"
        msg = f"{command}: L{v.version} of {name} is current"
        self.event(kind, skill=name, version=v, message=msg, command=command)
        return self.reply([self.store.skill(name).info()], message=msg)

    # ================================================================ phase 3 / halt

    def produce_target(self) -> str:
        """Under the lock: the skill ``produce`` runs (refused in the wrong state)."""
        self._check("produce")
        return self.skill_name(None)

    def produce(self, name: str) -> None:
        """Ask the executor for a production run (outside the lock: it may take a while)."""
        cmd = m.ProductionCommand(command="run", skill=name)
        try:
            reply = self.producer.request(keys.PRODUCTION_COMMAND, cmd, m.ProductionReply,
                                          timeout=PRODUCE_TIMEOUT_S)  # fmt: skip
        except RemoteError as exc:
            raise ProduceError(f"produce: {exc.reply.message}") from None
        except NoReplyError:
            raise ProduceError("produce: the executor does not answer") from None
        # the executor answers at once; its plan and cycles follow on lap/<cell>/production/event
        self.event("state", skill=name, command="produce",
                   message=f"producing {name}: run {reply.run_id} {reply.state}")  # fmt: skip

    def robot_lost(self, reason: str) -> None:
        """Under the lock: the robot is gone (its token vanished, or it sent no state during
        a run for ``lap_common.robot.silence.ROBOT_SILENCE_S``). A recording or run in
        progress cannot finish (its result will not come: the robot stopped it, or died),
        so it ends here, nothing of it stored, and the state is idle; a lost robot that
        comes back starts nothing by itself. Idle: nothing to do."""
        previous = self.state
        if previous == "idle":
            return
        self.state, self.run, self._record = "idle", None, None
        what = "recording" if previous == "recording" else "run"
        msg = f"{reason} while {previous}: the {what} is dropped, nothing of it stored"
        log.warning("%s", msg)
        self.event("state", message=msg)

    def end(self, reason: str, previous: m.LearningState) -> m.LearningReply:
        """Under the lock, after the robot was told to stop: end whatever was in progress
        (``previous``: the state when the halt came; nothing is stored) and go idle."""
        try:
            if previous == "recording":
                try:
                    self.robot.record("stop")
                except RobotError as exc:  # halting goes on regardless
                    log.warning("halt: %s", exc)
            if previous in ("recording", "correcting"):
                self.robot.mode(m.RobotMode.POSITION)
        finally:
            self.state, self.run, self._record = "idle", None, None
        self.event("state", message=f"halted ({reason}) while {previous}", command="halt")
        return self.reply(message=f"halted while {previous}")
