"""Load scenarios: many adaptation cycles (memory), command bursts (loss), a slow subscriber.

Memory growth is measured after a warm-up (the first ``warmup`` cycles fill caches,
allocator arenas and lazily imported modules), as the relative growth of the resident
set from there to the end: ``(rss_end - rss_warm) / rss_warm``.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import Subscription, request, rss_bytes
from lap_common.core import dmp
from lap_common.core.adaptation import adapt
from lap_common.core.examples import CorrectionSpec, EightSpec, eight_correction, eight_demo
from lap_common.core.trajectory import Trajectory
from lap_common.tools.reliability.faults import client, status


@dataclass
class Cycles:
    """``cycles`` adaptation cycles and the resident memory along them."""

    where: str
    cycles: int
    warmup: int
    rss_warm_mb: float
    rss_end_mb: float
    seconds: float

    @property
    def growth(self) -> float:
        """Relative RSS growth after the warm-up (0.05 = 5 %)."""
        return (self.rss_end_mb - self.rss_warm_mb) / self.rss_warm_mb

    @property
    def mb_per_cycle(self) -> float:
        """RSS growth per cycle after the warm-up, MB."""
        return (self.rss_end_mb - self.rss_warm_mb) / max(1, self.cycles - self.warmup)


def _mb(n: int | None) -> float:
    return 0.0 if n is None else n / 2**20


def adapt_offline(cycles: int = 200, warmup: int = 20, rate_hz: float = 1000.0) -> Cycles:
    """In this process: learn an eight, then adapt ``cycles`` times, each L(n+1) from L(n).

    The corrections take turns among seven variants (loop sizes and sensor noise).
    """
    spec = EightSpec(duration_s=10.0, rate_hz=rate_hz)
    ln = dmp.learn(eight_demo(spec))
    corrections = _corrections(spec)
    t0 = time.perf_counter()
    warm = rss_bytes()
    for i in range(cycles):
        ln = adapt(ln, corrections[i % len(corrections)]).after
        if i + 1 == warmup:
            warm = rss_bytes()
    return Cycles("offline", cycles, warmup, _mb(warm), _mb(rss_bytes()),
                  time.perf_counter() - t0)  # fmt: skip


def adapt_over_zenoh(
    session: zenoh.Session, cycles: int = 200, warmup: int = 20, rate_hz: float = 500.0
) -> Cycles:
    """``cycles`` adapt commands to the learning service; its RSS from its status."""
    spec = EightSpec(duration_s=10.0, rate_hz=rate_hz)
    learn = m.LearningCommand(
        m.LearnRequest(
            skill="load", demonstration=m.TrajectoryMsg.from_trajectory(eight_demo(spec))
        )
    )
    request(session, keys.LEARNING_COMMAND, learn, m.LearningReply, timeout=60)
    corrections = [
        m.LearningCommand(
            m.AdaptRequest(skill="load", correction=m.TrajectoryMsg.from_trajectory(d2))
        )
        for d2 in _corrections(spec)
    ]
    t0 = time.perf_counter()
    warm = None
    for i in range(cycles):
        request(session, keys.LEARNING_COMMAND, corrections[i % 7], m.LearningReply, timeout=60)
        if i + 1 == warmup:
            warm = _rss_of(session, "learning")
    end = _rss_of(session, "learning")
    return Cycles("learning service", cycles, warmup, _mb(warm), _mb(end),
                  time.perf_counter() - t0)  # fmt: skip


def _corrections(spec: EightSpec) -> list[Trajectory]:
    """Seven different correction runs D2 of the eight (loop sizes, noise seeds)."""
    return [
        eight_correction(spec, CorrectionSpec(target_scale=0.7 + 0.05 * k, seed=k))[0]
        for k in range(7)
    ]


def _rss_of(session: zenoh.Session, name: str, settle_s: float = 1.0) -> int | None:
    """``name``'s resident memory once its queues drained: the least of three readings
    over ``settle_s`` (a reading under a burst of telemetry counts the queue, not a leak)."""
    readings = []
    for _ in range(3):
        st = status(session, name)
        if st is not None and st.rss_bytes is not None:
            readings.append(st.rss_bytes)
        time.sleep(settle_s / 3)
    return min(readings) if readings else None


# ------------------------------------------------------------------ bursts


@dataclass
class Burst:
    """``sent`` messages as fast as possible on one command key."""

    key: str
    sent: int
    seconds: float
    #: per consumer: how many it received (its status counter), and how many it dropped
    received: dict[str, int]
    dropped: dict[str, int]
    #: queries only: the error replies by their message (a query's timeout is one), and
    #: the service's own count of the queries it answered (None: its status was not read)
    errors: dict[str, int] = field(default_factory=dict)
    handled: int | None = None

    @property
    def lost(self) -> int:
        """The worst consumer's shortfall."""
        return max((self.sent - n for n in self.received.values()), default=self.sent)


def _counter(session: zenoh.Session, name: str, key: str, what: str) -> int:
    st = status(session, name, timeout=5.0)
    return 0 if st is None else st.counters.get(f"{key}:{what}", 0)


def speech_command_burst(
    session: zenoh.Session,
    n: int = 10_000,
    consumers: Sequence[str] = ("learning", "executor"),
    timeout: float = 60.0,
) -> Burst:
    """``n`` voice commands on ``lap/<cell>/speech/command`` back to back.

    The command is ``undo`` with no active skill: every consumer must receive and
    handle each one (the learning service rejects it with an event), none may drop one.
    """
    key = keys.SPEECH_COMMAND
    before = {c: _counter(session, c, key, "received") for c in consumers}
    drop0 = {c: _counter(session, c, key, "dropped") for c in consumers}
    qos = keys.qos_for(key)
    pub = session.declare_publisher(
        key,
        encoding=m.encoding_of(m.SpeechCommand),
        congestion_control=qos.congestion,
        priority=qos.priority,
        express=qos.express,
    )
    t0 = time.perf_counter()
    try:
        for i in range(n):
            cmd = m.SpeechCommand(command=m.VoiceCommand.UNDO, phrase=f"burst {i}",
                                  confidence=1.0, language="ko", t_start_s=0.0, t_end_s=0.1,
                                  source="burst", stamp_s=time.time())  # fmt: skip
            pub.put(m.encode(cmd))
    finally:
        pub.undeclare()  # type: ignore[no-untyped-call]
    seconds = time.perf_counter() - t0
    received: dict[str, int] = {}
    deadline = time.monotonic() + timeout
    for c in consumers:  # wait until each has counted them all (or stopped counting)
        last, still = -1, 0
        while time.monotonic() < deadline:
            got = _counter(session, c, key, "received") - before[c]
            if got >= n:
                break
            still = still + 1 if got == last else 0
            if still >= 20:  # no progress for ~2 s
                break
            last = got
            time.sleep(0.1)
        received[c] = got
    dropped = {c: _counter(session, c, key, "dropped") - drop0[c] for c in consumers}
    return Burst(key, n, seconds, received, dropped)


def status_query_burst(
    session: zenoh.Session,
    name: str = "learning",
    n: int = 10_000,
    timeout: float = 600.0,
    stall_s: float = 10.0,
) -> Burst:
    """``n`` status queries to one service issued without waiting; count the answers, the
    error replies (by message) and what the service says it answered, so a shortfall
    tells a slow service (``handled`` short too) from answers lost on the way back.

    It waits until every query is answered, or no answer came for ``stall_s``, or
    ``timeout`` (each query's own timeout, s) has passed: a loaded machine answers slower
    (10,000 took 4-6 s alone, 45 s beside four busy processes), which is not a loss.
    """
    key = keys.status(name)
    answered = 0
    errors: Counter[str] = Counter()
    lock = threading.Lock()
    done = threading.Event()

    def on_reply(reply: zenoh.Reply) -> None:
        nonlocal answered
        with lock:
            if reply.ok is not None:
                answered += 1
            else:
                errors[reply.err.payload.to_string()[:200] if reply.err else "?"] += 1
            if answered + errors.total() == n:
                done.set()

    qos = keys.qos_for(key)
    handled0 = _counter(session, name, key, "handled")
    t0 = time.perf_counter()
    for _ in range(n):
        session.get(key, on_reply, timeout=timeout, congestion_control=qos.congestion,
                    priority=qos.priority)  # fmt: skip
    deadline, last, quiet_since = time.monotonic() + timeout, -1, time.monotonic()
    while not done.wait(0.1) and time.monotonic() < deadline:
        with lock:
            got = answered + errors.total()
        if got != last:
            last, quiet_since = got, time.monotonic()
        elif time.monotonic() - quiet_since >= stall_s:
            break
    seconds = time.perf_counter() - t0
    # one reading for both counters; it holds the first reading's query (-1), not its own
    st = status(session, name, timeout=5.0)
    counters = {} if st is None else st.counters
    dropped = counters.get(f"{key}:dropped", 0)
    handled = None if st is None else counters.get(f"{key}:handled", 0) - handled0 - 1
    with lock:
        return Burst(key, n, seconds, {name: answered}, {name: dropped}, dict(errors), handled)


# ------------------------------------------------------------------ slow subscriber


@dataclass
class SlowSubscriber:
    """The robot's state stream seen by a healthy client, without and with a slow one."""

    seconds: float
    #: robot state messages per second the healthy client received
    rate_alone_hz: float
    rate_with_slow_hz: float
    #: simulated seconds per wall second, without and with the slow subscriber
    rtf_alone: float
    rtf_with_slow: float
    #: samples the slow subscriber managed to take (it sleeps ``delay_s`` in each)
    slow_received: int

    @property
    def ratio(self) -> float:
        """rtf with the slow subscriber / rtf alone (1 = not affected at all)."""
        return self.rtf_with_slow / self.rtf_alone if self.rtf_alone else 0.0


def _watch(endpoint: str, seconds: float) -> tuple[float, float]:
    """(messages per second, simulated s per wall s) of lap/<cell>/robot/state for ``seconds``."""
    samples: list[tuple[float, float]] = []

    def on_state(st: m.RobotState, _key: str) -> None:
        samples.append((time.monotonic(), st.sim_time_s))

    with (
        client(endpoint) as session,
        Subscription(session, keys.ROBOT_STATE, m.RobotState, on_state),
    ):
        time.sleep(seconds)
    if len(samples) < 2:
        return 0.0, 0.0
    wall = samples[-1][0] - samples[0][0]
    return (len(samples) - 1) / wall, (samples[-1][1] - samples[0][1]) / wall


def slow_subscriber(endpoint: str, seconds: float = 3.0, delay_s: float = 0.05) -> SlowSubscriber:
    """A client whose state callback sleeps ``delay_s`` per sample (it blocks its own
    Zenoh thread): the robot's loop and the other subscribers must not notice.

    The robot records meanwhile (so a ``--fast`` robot-sim runs unpaced, as it does while
    anything moves; idle, it would pace itself to real time)."""
    count = 0

    def slow(sample: zenoh.Sample) -> None:
        nonlocal count
        count += 1
        time.sleep(delay_s)

    with client(endpoint) as control:
        record = m.RecordRequest(action="start")
        request(control, keys.ROBOT_RECORD, record, m.RecordReply, timeout=10.0)
        try:
            rate0, rtf0 = _watch(endpoint, seconds)
            with client(endpoint) as session:
                handler = zenoh.handlers.Callback(slow, indirect=False)  # in Zenoh's thread
                sub = session.declare_subscriber(keys.ROBOT_STATE, handler)
                time.sleep(0.5)
                rate1, rtf1 = _watch(endpoint, seconds)
                sub.undeclare()  # type: ignore[no-untyped-call]
        finally:
            stop = m.RecordRequest(action="stop")
            request(control, keys.ROBOT_RECORD, stop, m.RecordReply, timeout=10.0)
    return SlowSubscriber(seconds, rate0, rate1, rtf0, rtf1, count)
