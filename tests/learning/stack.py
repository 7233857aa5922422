"""Real processes on 127.0.0.1 for the learning and executor tests: router, robot-sim
(--fast), learning, executor; helpers to query them and to collect their events."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, request
from lap_common.bus.zenoh_config import client_config
from lap_common.core.trajectory import Trajectory
from lap_common.tools.demo.stack import DEMO_MAX_RATE
from lap_common.tools.supervisor import Router, clean_env, router_process

REPO = Path(__file__).resolve().parents[2]
#: robot-sim's speed in these stacks, simulated seconds per wall second (--max-rate): a
#: demo's, as commands (spoken, or queries) land during the motions ...
ROBOT_RATE = DEMO_MAX_RATE
#: ... and slower where a test corrects a run between two commands, so that a loaded
#: machine's command latency stays a small part of the correction
CORRECTION_RATE = 2.0


@dataclass
class Stack:
    router: Router
    session: zenoh.Session
    tmp: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def env(self) -> dict[str, str]:
        env = clean_env()
        env.update(
            LAP_ZENOH_CONNECT=self.router.endpoint,
            LAP_SESSION="test-learning",
            LAP_RECORDINGS_DIR=str(self.tmp / "recordings"),
            LAP_DATA_DIR=str(self.tmp / "data"),
        )
        return env

    def start(self, name: str, module: str, *args: str, timeout: float = 60.0) -> None:
        log = open(self.tmp / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            cwd=REPO,
            env=self.env(),
            start_new_session=True,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        self.procs[name] = proc
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = list(self.session.liveliness().get(keys.alive(name), timeout=1.0))
            if any(r.ok is not None for r in replies) and self._ready(name):
                return
            assert proc.poll() is None, f"{name} exited during start-up: {self.log(name)}"
            time.sleep(0.1)
        raise AssertionError(f"{name} did not come up within {timeout} s")

    def _ready(self, name: str) -> bool:
        """The service's own queryable answers (its token comes up before the service has
        declared its keys: a query in between finds nobody)."""
        probe: tuple[str, Any, type[Any]] | None = {
            "learning": (keys.LEARNING_COMMAND, m.LearningCommand(m.ListSkillsRequest()),
                         m.LearningReply),
            "executor": (keys.PRODUCTION_COMMAND, m.ProductionCommand(command="status"),
                         m.ProductionReply),
        }.get(name)  # fmt: skip
        if probe is None:
            return True
        try:
            request(self.session, *probe, timeout=2.0)
        except NoReplyError:
            return False
        return True

    def log(self, name: str) -> str:
        p = self.tmp / f"{name}.log"
        return p.read_text(errors="replace")[-4000:] if p.exists() else ""

    def kill(self, name: str, sig: signal.Signals = signal.SIGKILL) -> None:
        proc = self.procs.pop(name)
        if proc.poll() is None:
            os.killpg(proc.pid, sig)
        proc.wait(timeout=15)

    def stop_all(self) -> None:
        for name in list(self.procs)[::-1]:
            proc = self.procs.pop(name)
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()

    def learning(self, req: Any, timeout: float = 30.0) -> m.LearningReply:
        return request(
            self.session,
            keys.LEARNING_COMMAND,
            m.LearningCommand(req),
            m.LearningReply,
            timeout=timeout,
        )

    def production(self, timeout: float = 60.0, **kw: Any) -> m.ProductionReply:
        return request(
            self.session,
            keys.PRODUCTION_COMMAND,
            m.ProductionCommand(**kw),
            m.ProductionReply,
            timeout=timeout,
        )

    def say(self, command: m.VoiceCommand) -> None:
        msg = m.SpeechCommand(
            command=command,
            phrase=command.value,
            confidence=1.0,
            language="en",
            t_start_s=0.0,
            t_end_s=0.5,
            source="test",
            stamp_s=time.time(),
        )
        self.session.put(keys.SPEECH_COMMAND, m.encode(msg))


@contextmanager
def stack(
    tmp: Path,
    services: tuple[str, ...] = ("learning", "executor"),
    *,
    robot_rate: float = ROBOT_RATE,
) -> Iterator[Stack]:
    with router_process(env=clean_env()) as router:
        session = zenoh.open(client_config([router.endpoint], env={}))
        st = Stack(router, session, tmp)
        try:
            st.start("robot-sim", "services.robot_sim", "--fast", "--max-rate",
                     str(robot_rate), "--state-hz", "500")  # fmt: skip
            if "learning" in services:
                st.start("learning", "services.learning")
            if "executor" in services:
                st.start("executor", "services.executor")
            yield st
        finally:
            st.stop_all()
            session.close()  # type: ignore[no-untyped-call]


class Collector:
    """Collects the decoded samples of one key."""

    def __init__(self, session: zenoh.Session, key: str, model: type[Any]) -> None:
        self.items: list[Any] = []
        self._cv = threading.Condition()
        self._model = model
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        item = m.decode(self._model, sample.payload.to_bytes())
        with self._cv:
            self.items.append(item)
            self._cv.notify_all()

    def wait(self, pred: Callable[[Any], bool], timeout: float = 30.0, start: int = 0) -> Any:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for item in self.items[start:]:
                    if pred(item):
                        return item
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no matching sample within {timeout} s: {self.items}")
                self._cv.wait(left)

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]


def operator(
    st: Stack, kind: str, path: Trajectory | None = None, **kw: Any
) -> m.OperatorScriptReply:
    """robot-sim's simulated operator: ``teach`` along ``path`` (free-drive), ``correct``
    toward it (impedance mode, on the executing trajectory's clock), or ``cancel``."""
    script = m.OperatorScript(
        script_id="test-hand",
        kind=kind,  # type: ignore[arg-type]
        path=None if path is None else m.TrajectoryMsg.from_trajectory(path),
        **kw,
    )
    return request(st.session, keys.OPERATOR_SCRIPT, script, m.OperatorScriptReply, timeout=30)


def push(session: zenoh.Session, force: tuple[float, float, float], seconds: float) -> None:
    """The operator's hand: a constant wrench at 200 Hz for ``seconds`` (wall time)."""
    pub = session.declare_publisher(keys.OPERATOR_WRENCH)
    try:
        seq = 0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pub.put(m.encode(m.OperatorWrench(seq=seq, stamp_s=time.time(), force=force)))
            seq += 1
            time.sleep(0.005)
    finally:
        pub.undeclare()  # type: ignore[no-untyped-call]
