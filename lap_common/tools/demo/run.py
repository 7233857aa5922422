"""The paper's experiment, trial by trial, through the live services.

Per trial (the seed sets the operator's tremor):

1. teach: the operator says "new-skill" (the learning service names it, says
   the name back and records with the robot in free-drive); robot-sim's simulated
   operator draws the deliberately wrong eight (lower half 1.5x too big); the
   operator says "stop-record" → L1, then "status" and hears the skill, L1 and
   the state spoken back;
2. adapt: the learning service runs L1; the operator says "impedance" where
   the lower loop begins, pushes it smaller, says "position" → D2 → L2 (with
   ``--splice both`` D2 is also adapted with the other splice, so the two
   are compared on the same data);
3. produce: "accept", "produce" → the executor runs T at optimised speed.

The voice commands are WAV clips (``lap_common/tools/demo/clips``) streamed on
``lap/<cell>/audio/demo`` through the speech service. Between teaching and production
every step is spoken; the demo only reads (L1 from the store, to script the
simulated operator's push, and the streams), never commands by query.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import Subscription, request
from lap_common.bus.zenoh_config import client_config, credentials_env
from lap_common.core.dmp import min_jerk
from lap_common.core.examples import (
    CorrectionSpec,
    EightSpec,
    PickPlaceSpec,
    TiltSpec,
    eight_correction,
    eight_demo,
    pick_place_paths,
    pick_place_segment,
)
from lap_common.core.trajectory import Trajectory, write_trajectory
from lap_common.tools.demo.clips import load_clip
from services.speech.mic import AudioPublisher

log = logging.getLogger("lap.demo")

#: The paper's Tables 1-2, mean of 5 trials, mm² (x, y).
PAPER = {
    "L1_vs_D2": {"full": [537.9, 605.0], "segment": [474.4, 605.0]},
    "L2_vs_D2": {"full": [443.5, 275.6], "segment": [52.3, 102.1]},
}
#: The demo's eight: drawn in this long, s (the paper's took about 24 s).
EIGHT_S = 12.0
#: The tilt task's eight, s.
TILT_S = 16.0
#: Voice clips are streamed this many times faster than they were spoken.
SPEECH_SPEEDUP = 4.0
#: The mode switches are aimed this long (robot time, s) before the correction begins
#: and after it ends.
SWITCH_MARGIN_S = 0.3


class DemoError(RuntimeError):
    """A step of the demo did not happen; the message says which."""


@dataclass
class Trial:
    seed: int
    commands: list[dict[str, Any]] = field(default_factory=list)
    #: what the operator heard spoken back (the answers to status, new-skill)
    answers: list[dict[str, Any]] = field(default_factory=list)
    #: the skill taught (named by the learning service at new-skill)
    skill: str = ""
    #: per splice, on the same L1 and D2 (the robot's recording of the run)
    adaptations: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: the learning service's own L2 (the default splice, D2 as it assembled it)
    live: dict[str, Any] = field(default_factory=dict)
    production: dict[str, Any] = field(default_factory=dict)


def clock_offset(l1: Trajectory, path: Trajectory, max_s: float = 5.0) -> float:
    """When (L1's clock, s) ``path`` begins in L1: the shift that best overlays them."""
    shifts = np.arange(0.0, min(max_s, l1.duration_s - path.duration_s) + 1e-9, 0.01)
    best, best_err = 0.0, np.inf
    for sh in shifts:
        y = np.column_stack([np.interp(path.t + sh, l1.t, l1.y[:, j]) for j in range(3)])
        err = float(np.mean(np.sum((y - path.y) ** 2, axis=1)))
        if err < best_err:
            best, best_err = float(sh), err
    return best


def shifted(path: Trajectory, shift: float, t: np.ndarray) -> Trajectory:
    """``path`` on another clock: sampled at ``t``, ``shift`` s later (held at the ends)."""
    from lap_common.core.rotation import nlerp_resample

    y = np.column_stack([np.interp(t - shift, path.t, path.y[:, j]) for j in range(3)])
    quat = None
    if path.orientation is not None:
        quat = nlerp_resample(np.clip(t - shift, 0.0, path.t[-1]), path.t, path.orientation)
    return Trajectory.from_arrays(t - t[0], y, orientation=quat)


TASKS = ("eight", "pick-place", "tilt")


def task_paths(task: str, seed: int) -> tuple[Trajectory, Trajectory, tuple[float, float]]:
    """D1 as taught (deliberately wrong), what the operator wants, and where it differs, s.

    ``eight``: the lower half 1.5x too big, corrected in the middle of the lower loop.
    ``pick-place``: the part put down 4 cm too high, corrected on the way down and up.
    ``tilt``: the eight as a full pose, the pen also held 20° tilted on the lower loop;
    the operator corrects the size and the tilt.
    """
    if task == "tilt":
        # a third slower: taught by a hand, the arm's null space ends wherever the hand
        # left it, and the tilted pen at the eight's speed asked A4 for 68°/s (91 % of its
        # limit) in one such posture
        spec = EightSpec(duration_s=TILT_S, rate_hz=500.0)
        corr = CorrectionSpec(seed=seed)
        _, intended = eight_correction(spec, corr, TiltSpec())
        return eight_demo(spec, TiltSpec()), intended, segment_times(spec, corr)
    if task == "eight":
        spec = EightSpec(duration_s=EIGHT_S, rate_hz=500.0)
        corr = CorrectionSpec(seed=seed)
        _, intended = eight_correction(spec, corr)
        return eight_demo(spec), intended, segment_times(spec, corr)
    if task == "pick-place":
        pp = PickPlaceSpec()
        wrong, intended = pick_place_paths(pp)
        return wrong, intended, pick_place_segment(pp)
    raise ValueError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")


def segment_times(spec: EightSpec, corr: CorrectionSpec) -> tuple[float, float]:
    """Where (D1's clock, s) the correction of the lower loop begins and ends."""
    t = np.linspace(0.0, spec.duration_s, 20001)
    theta = 2 * np.pi * min_jerk(t / spec.duration_s)[0]
    t0, t1 = np.interp([corr.theta_start, corr.theta_end], theta, t)
    return float(t0), float(t1)


class Demo:
    """One client session driving the services."""

    def __init__(
        self, endpoint: str, progress: Callable[[str], None], out: Path | None = None
    ) -> None:
        self.progress = progress
        self.out = out
        #: wall time from speaking a command to hearing it on lap/<cell>/speech/command, s
        self.voice_delay_s = 0.6
        # as the operator under `lap up --secure` (LAP_ZENOH_USER, ..._PASSWORD_FILE)
        self.session = zenoh.open(
            client_config([endpoint], env=credentials_env(), cell=keys.current_cell())
        )
        self.audio = AudioPublisher(self.session, "demo")
        self.events: queue.Queue[m.LearningEvent] = queue.Queue()
        self.heard: list[m.SpeechCommand] = []
        self.results: dict[str, m.ExecutionResult] = {}
        self.production_events: queue.Queue[m.ProductionEvent] = queue.Queue()
        self.feedback: queue.Queue[m.Feedback] = queue.Queue()
        self._state: m.RobotState | None = None
        self._lock = threading.Lock()
        # Zenoh's callbacks only hand samples over; workers decode them
        self._subs: list[Subscription[Any]] = [
            Subscription(self.session, keys.LEARNING_EVENT, m.LearningEvent, self._on_event),
            Subscription(self.session, keys.SPEECH_COMMAND, m.SpeechCommand, self._on_command),
            Subscription(self.session, keys.ROBOT_STATE, m.RobotState, self._on_state),
            Subscription(
                self.session, keys.ROBOT_EXECUTION_ALL, m.ExecutionResult, self._on_result
            ),
            Subscription(
                self.session, keys.PRODUCTION_EVENT, m.ProductionEvent, self._on_production
            ),
            Subscription(self.session, keys.SPEECH_FEEDBACK, m.Feedback, self._on_feedback),
        ]

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self.audio.undeclare()
        self.session.close()  # type: ignore[no-untyped-call]

    # ------------------------------------------------------------ streams

    def _on_event(self, ev: m.LearningEvent, _key: str) -> None:
        self.events.put(ev)

    def _on_command(self, cmd: m.SpeechCommand, _key: str) -> None:
        with self._lock:
            self.heard.append(cmd)

    def _on_state(self, st: m.RobotState, _key: str) -> None:
        with self._lock:
            self._state = st

    def _on_result(self, res: m.ExecutionResult, _key: str) -> None:
        with self._lock:
            self.results[res.execution_id] = res

    def _on_production(self, ev: m.ProductionEvent, _key: str) -> None:
        self.production_events.put(ev)

    def _on_feedback(self, fb: m.Feedback, _key: str) -> None:
        self.feedback.put(fb)

    def listen(self, command: str, trial: Trial, timeout: float = 30.0) -> m.Feedback:
        """The spoken answer to ``command`` on lap/<cell>/speech/feedback; returns once it has
        played (the operator listens: the recogniser ignores commands meanwhile)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                fb = self.feedback.get(timeout=0.1)
            except queue.Empty:
                continue
            if fb.command != command or not fb.spoken:
                continue
            played = len(fb.pcm.array) / fb.sample_rate_hz
            # as long as a speaker takes to play it, from when it was made
            time.sleep(max(0.0, fb.stamp_s + played + 0.5 - time.time()))
            trial.answers.append({"command": command, "spoken": fb.spoken, "text": fb.text,
                                  "duration_s": played})  # fmt: skip
            self.progress(f"    heard back: {fb.spoken!r} ({fb.text})")
            return fb
        raise DemoError(f"no spoken answer to {command!r} on {keys.SPEECH_FEEDBACK} "
                        f"within {timeout} s")  # fmt: skip

    def robot_rate(self) -> float:
        """Robot seconds per wall second, measured over the last half second or so."""
        a = self.state()
        t_a = time.monotonic()
        time.sleep(0.2)
        b = self.state()
        rate = (b.sim_time_s - a.sim_time_s) / max(time.monotonic() - t_a, 1e-3)
        return max(rate, 0.1)

    def state(self) -> m.RobotState:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with self._lock:
                if self._state is not None:
                    return self._state
            time.sleep(0.01)
        raise DemoError("no robot state: is robot-sim running?")

    # ------------------------------------------------------------ actions

    def learning(self, req: Any, timeout: float = 60.0) -> m.LearningReply:
        reply: m.LearningReply = request(
            self.session,
            keys.LEARNING_COMMAND,
            m.LearningCommand(req),
            m.LearningReply,
            timeout=timeout,
        )
        return reply

    def script(self, req: m.OperatorScript) -> m.OperatorScriptReply:
        reply: m.OperatorScriptReply = request(
            self.session, keys.OPERATOR_SCRIPT, req, m.OperatorScriptReply, timeout=30.0
        )
        return reply

    def say(self, command: str, trial: Trial, timeout: float = 30.0) -> float:
        """Speak ``command`` (its clip, on lap/<cell>/audio/demo); the recognition latency, s.

        ``timeout``: how long after the clip to wait for the command (on two cores at a
        load of 15 the recogniser fell 6-10 s behind; idle, it answers in 0.3 s)."""
        with self._lock:
            before = len(self.heard)
        clip = load_clip(command)
        start = time.monotonic()
        # the robot runs faster than the clock: speak faster too (the recogniser does
        # not mind; its clock is the samples'), but not all at once (audio may drop)
        step = int(clip.sample_rate_hz * 0.05)
        for i in range(0, len(clip.pcm), step):
            self.audio.put(clip.pcm[i : i + step], clip.sample_rate_hz)
            time.sleep(0.05 / SPEECH_SPEEDUP)
        end = time.monotonic()
        while time.monotonic() - end < timeout:
            with self._lock:
                new = self.heard[before:]
            for cmd in new:
                if cmd.command.value == command:
                    latency = time.monotonic() - end
                    # from the first sample spoken to the command heard, smoothed
                    total = time.monotonic() - start
                    self.voice_delay_s = 0.5 * self.voice_delay_s + 0.5 * total
                    trial.commands.append(
                        {
                            "command": command,
                            "phrase": cmd.phrase,
                            "confidence": cmd.confidence,
                            "recognised": True,
                            "latency_s": latency,
                        }
                    )
                    self.progress(f"    said {command!r}: heard {cmd.phrase!r} in {latency:.2f} s")
                    return latency
            time.sleep(0.01)
        trial.commands.append({"command": command, "recognised": False})
        raise DemoError(
            f"the speech service did not hear {command!r} within {timeout} s "
            f"(streamed {end - start:.2f} s of audio)"
        )

    def wait_event(
        self, kind: str, timeout: float = 60.0, command: str | None = None
    ) -> m.LearningEvent:
        """The next learning event of ``kind`` (and of ``command``, if given); a refusal
        of a command is an error naming it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                ev = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if ev.kind == "rejected":
                raise DemoError(f"the learning service refused {ev.command}: {ev.message}")
            if ev.kind == kind and (command is None or ev.command == command):
                return ev
        what = kind if command is None else f"{kind} ({command})"
        raise DemoError(f"no {what!r} event from the learning service within {timeout} s")

    def wait_robot_time(self, t: float, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while self.state().sim_time_s < t:
            if time.monotonic() > deadline:
                raise DemoError(f"the robot's clock did not reach {t:.1f} s")
            time.sleep(0.005)

    def wait_progress(self, execution: str, fraction: float, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            st = self.state()
            if st.execution_id == execution and st.progress >= fraction:
                return
            if time.monotonic() > deadline:
                raise DemoError(f"{execution} did not reach {fraction:.0%} within {timeout} s")
            time.sleep(0.002)

    # ------------------------------------------------------------ a trial

    def trial(self, seed: int, splices: tuple[str, ...], task: str = "eight") -> Trial:
        trial = Trial(seed)
        wrong, intended, (t0, t1) = task_paths(task, seed)

        self.progress(f"  trial {seed}: teaching a wrong {task} in free-drive")
        self.move_to(wrong, f"to-start-{seed}")  # the operator starts where the task starts
        self.say("new-skill", trial)  # a skill of its own, whatever the store holds
        skill = self.wait_event("state", command="new-skill").active
        if skill is None:
            raise DemoError("the learning service named no skill for new-skill")
        trial.skill = skill
        # the hand starts at once, while the name is spoken (the robot records: a wait
        # here would be a rest of 8x as much robot time at the start of D1)
        path = m.TrajectoryMsg.from_trajectory(wrong)
        taught = self.script(
            m.OperatorScript(script_id=f"teach-{seed}", kind="teach", path=path, seed=seed)
        )
        assert taught.ends_at_s is not None
        self.listen("new-skill", trial)  # heard to the end before speaking again
        self.wait_robot_time(taught.ends_at_s + 0.3)
        self.say("stop-record", trial)
        learned = self.wait_event("learned")
        self.progress(f"    L1 learned ({learned.message})")
        self.say("status", trial)  # which skill, which version, which state: spoken back
        self.listen("status", trial)

        self.progress(f"  trial {seed}: adaptation run (correcting the lower loop)")
        # the version just learned (a skill of that name may exist from an earlier demo)
        l1_version = learned.version.version if learned.version is not None else None
        l1 = self.learning(m.GetSkillRequest(skill=skill, version=l1_version)).trajectory
        if l1 is None:
            raise DemoError(f"{skill}: the learning service returned no L1")
        # L1 runs on the demonstration's clock: from the start of the recording
        shift = clock_offset(l1.trajectory, wrong)
        wanted = shifted(intended, shift, l1.trajectory.t)
        self.script(
            m.OperatorScript(
                script_id=f"correct-{seed}",
                kind="correct",
                path=m.TrajectoryMsg.from_trajectory(wanted),
                seed=seed,
            )
        )
        self.say("run", trial)  # the adaptation run of the skill just taught (the active one)
        self.wait_event("state", command="run")
        execution = self._running(f"adapt-{skill}-")
        # A person says "impedance" before they start to push and "position" after they
        # have let go: early and late are harmless (D2 is L1 there), a switch inside the
        # correction is not. Speaking takes wall time, which is more of the robot's time.
        lead = 2.0 * self.voice_delay_s * self.robot_rate()
        for command, at_s in (
            ("impedance", t0 - SWITCH_MARGIN_S - lead),
            ("position", t1 + SWITCH_MARGIN_S),
        ):
            self.wait_progress(execution, max(at_s + shift, 0.0) / l1.trajectory.duration_s)
            self.say(command, trial)
        adapted = self.wait_event("adapted")
        trial.live = _figures(adapted)
        self.progress(f"    L2 published ({adapted.message})")
        self._wait_result(execution)
        self.script(m.OperatorScript(script_id=f"cancel-{seed}", kind="cancel"))
        executed = self.results[execution].executed
        if executed is None:
            raise DemoError(f"{execution}: the robot returned no recording")
        trial.adaptations = offline_splices(l1.trajectory, executed.trajectory, splices)
        if self.out is not None:
            folder = self.out / f"trial-{seed}"
            folder.mkdir(parents=True, exist_ok=True)
            write_trajectory(folder / "L1.csv", l1.trajectory)
            write_trajectory(folder / "D2.csv", executed.trajectory)
            write_trajectory(folder / "intended.csv", intended)

        self.progress(f"  trial {seed}: production")
        self.say("accept", trial)
        self.wait_event("accepted")
        self.say("produce", trial)
        trial.production = self._production(skill)
        return trial

    def move_to(self, path: Trajectory, execution_id: str) -> None:
        """The operator places the tool at the first point of ``path``; wait until it is there.

        (An operator script, not ``lap/<cell>/robot/execute``: only learning and the executor
        command the robot, and under ``lap up --secure`` the operator may not.)
        """
        script = m.OperatorScript(
            script_id=execution_id, kind="place", path=m.TrajectoryMsg.from_trajectory(path)
        )
        self.script(script)
        self._wait_result(execution_id)

    def _running(self, prefix: str, timeout: float = 30.0) -> str:
        """The id of the execution the robot runs, once it starts with ``prefix``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            current = self.state().execution_id
            if current is not None and current.startswith(prefix):
                return current
            time.sleep(0.005)
        raise DemoError(f"the robot did not start a run {prefix}* within {timeout} s")

    def _wait_result(self, execution: str, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if execution in self.results:
                    return
            time.sleep(0.02)
        raise DemoError(f"no result of {execution} within {timeout} s")

    def _production(self, skill: str, timeout: float = 120.0) -> dict[str, Any]:
        """Wait for the production run that "produce" started: its plan, then its first
        cycle, on lap/<cell>/production/event (the executor answers the run before it plans)."""
        deadline = time.monotonic() + timeout
        planned: m.ProductionEvent | None = None
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                got = (f"run {planned.run_id} was planned ({planned.speedup:.2f}x) but no cycle "
                       "ended" if planned is not None and planned.speedup is not None else
                       "no plan either: is the executor running?")  # fmt: skip
                raise DemoError(f"no production cycle of {skill} on {keys.PRODUCTION_EVENT} "
                                f"within {timeout:g} s ({got})")  # fmt: skip
            try:
                ev = self.production_events.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if ev.skill != skill:
                continue
            if ev.kind == "planned":
                planned = ev
            elif ev.kind == "finished" and ev.state != "completed":  # before any cycle
                raise DemoError(f"production of {skill} {ev.state}: {ev.message}")
            elif ev.kind == "cycle":
                if ev.status != "completed":
                    raise DemoError(f"production cycle {ev.execution_id} {ev.status}: "
                                    f"{ev.message}")  # fmt: skip
                return {
                    "speedup": ev.speedup,
                    "cycle_time_s": ev.cycle_time_s,
                    "binding": ev.binding,
                    "within_limits": ev.within_limits,
                    "tracking_rms_mm": ev.tracking_rms_mm,
                    "status": ev.status,
                }


def offline_splices(l1: Trajectory, d2: Trajectory, splices: tuple[str, ...]) -> dict[str, Any]:
    """Both splices on the same data: L1 (re-learned from its rollout) and D2, by the core."""
    from lap_common.core import dmp
    from lap_common.core.adaptation import adapt

    model = dmp.learn(l1)
    if l1.orientation is None and d2.orientation is not None:
        d2 = d2.replace(orientation=None)  # a position-only skill: the robot records it all
    out: dict[str, Any] = {}
    for splice in splices:
        r = adapt(model, d2, splice=splice)  # type: ignore[arg-type]
        mt = r.metrics
        out[splice] = {
            "mse_mm2": mt.tables(),
            "outside_rms_mm": mt.outside_rms_mm,
            "segment_s": [r.segment.t_start, r.segment.t_end],
        }
        if mt.orientation is not None:
            out[splice]["orientation_deg"] = mt.orientation.as_dict()
    return out


def _figures(ev: m.LearningEvent) -> dict[str, Any]:
    if ev.version is None:
        raise DemoError(f"the {ev.kind} event carries no version")
    mt = ev.version.metrics
    return {
        "version": ev.version.version,
        "mse_mm2": {
            "L1_vs_D2": {
                "full": list(mt.mse_before_full_mm2),
                "segment": list(mt.mse_before_segment_mm2),
            },
            "L2_vs_D2": {
                "full": list(mt.mse_after_full_mm2),
                "segment": list(mt.mse_after_segment_mm2),
            },
        },
        "outside_rms_mm": mt.outside_rms_mm,
    }
