"""The service runtime on real Zenoh sessions: replies, error replies, counters, liveliness."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.runtime import NoReplyError, RemoteError, RequestError, Service, request
from tests.bus.examples import examples, trajectory

MODE = "lap/test/rt/mode"
EXEC = "lap/test/rt/execute"
STATE = "lap/test/rt/state"


@pytest.fixture
def service(cfg: zenoh.Config) -> Iterator[Service]:
    svc = Service("rt-test", config=cfg)
    received: list[m.RobotState] = []

    def on_mode(req: m.ModeRequest) -> m.ModeReply:
        if req.mode is m.RobotMode.FREE_DRIVE:
            raise RequestError("free-drive is not allowed while executing", field="mode")
        if req.speed_scale == 0.25:
            raise RequestError("speed_scale 0.25 is outside the robot's limits")
        if req.speed_scale == 0.125:
            raise ZeroDivisionError("a bug")  # the runtime must survive this
        if req.speed_scale == 0.375:
            np.zeros(3) @ np.zeros(4)  # numpy's shape error: a bug, not the client's fault
        return m.ModeReply(mode=req.mode, previous=m.RobotMode.POSITION)

    def on_exec(req: m.ExecuteRequest) -> m.ExecuteReply:
        return m.ExecuteReply(
            execution_id=req.execution_id,
            result_key=keys.robot_execution(req.execution_id),
            expected_duration_s=req.trajectory.trajectory.duration_s,
        )

    def on_state(msg: m.RobotState, key: str) -> None:
        if msg.seq == 13:
            raise RequestError("unlucky sample")
        if msg.seq == 14:
            raise ValueError("a bug in the handler")  # not a refusal: counted as an error
        received.append(msg)

    with svc:
        svc.queryable(MODE, m.ModeRequest, on_mode, max_bytes=4096)
        svc.queryable(EXEC, m.ExecuteRequest, on_exec)
        svc.subscribe(STATE, m.RobotState, on_state)
        svc.received = received  # type: ignore[attr-defined]
        time.sleep(0.2)
        yield svc


def _raw_error(session: zenoh.Session, key: str, payload: bytes | None) -> m.ErrorReply:
    with pytest.raises(RemoteError) as info:
        request(session, key, payload, m.ModeReply, timeout=3.0)
    return info.value.reply


def test_valid_command_gets_a_reply(service: Service, session: zenoh.Session) -> None:
    reply = request(session, MODE, m.ModeRequest(mode=m.RobotMode.IMPEDANCE), m.ModeReply)
    assert reply == m.ModeReply(mode=m.RobotMode.IMPEDANCE, previous=m.RobotMode.POSITION)
    traj = trajectory(300)
    req = m.ExecuteRequest(
        execution_id="t-1", trajectory=m.TrajectoryMsg.from_trajectory(traj), owner="test"
    )
    rep = request(session, EXEC, req, m.ExecuteReply)
    assert rep.result_key == "robot/execution/t-1"
    assert rep.expected_duration_s == pytest.approx(traj.duration_s)


GARBAGE: list[tuple[str, bytes | None, str, str | None]] = [
    ("empty", None, "invalid_payload", None),
    ("not json", b"\x00\x01\x02garbage", "invalid_payload", None),
    ("not utf-8", b"\xff\xfe\xfa", "invalid_payload", None),
    ("json list", b"[1, 2, 3]", "invalid_payload", None),
    ("wrong schema", json.dumps({"speed": 3}).encode(), "invalid_payload", "mode"),
    ("wrong version", b'{"schema_version": 7, "mode": "position"}', "invalid_payload",
     "schema_version"),
    ("unknown mode", b'{"mode": "turbo"}', "invalid_payload", "mode"),
    ("NaN", b'{"mode": "position", "speed_scale": NaN}', "invalid_payload", "speed_scale"),
    ("extra field", b'{"mode": "position", "colour": 1}', "invalid_payload", "colour"),
    ("oversized", b'{"mode": "position", "pad": "' + b"x" * 5000 + b'"}', "oversized", None),
    ("refused", b'{"mode": "free_drive"}', "invalid_request", "mode"),
    ("out of limits", b'{"mode": "position", "speed_scale": 0.25}', "invalid_request", None),
    ("handler bug", b'{"mode": "position", "speed_scale": 0.125}', "internal", None),
    ("numpy bug", b'{"mode": "position", "speed_scale": 0.375}', "internal", None),
]  # fmt: skip


@pytest.mark.parametrize(("case", "payload", "code", "field"), GARBAGE, ids=[g[0] for g in GARBAGE])
def test_bad_queries_get_error_replies_and_the_service_stays_up(
    service: Service,
    session: zenoh.Session,
    case: str,
    payload: bytes | None,
    code: str,
    field: str | None,
) -> None:
    err = _raw_error(session, MODE, payload)
    assert err.code.value == code, err
    assert err.key == MODE
    assert err.message
    if field is not None:
        assert err.field == field, err
    # still serving, data intact
    assert request(session, MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)


def test_every_queryable_rejects_garbage(service: Service, session: zenoh.Session) -> None:
    for key in (MODE, EXEC, keys.status("rt-test")):
        for junk in (b"\x00garbage", b'{"schema_version": 99}', b"[]"):
            err = _raw_error(session, key, junk)
            assert err.code is m.ErrorCode.INVALID_PAYLOAD, (key, junk, err)
    nan = np.ones((30, 3))
    bad = json.loads(m.encode(examples()[m.ExecuteRequest]))
    bad["trajectory"]["y"] = {"dtype": "<f8", "shape": [200, 3], "data": "AAAA"}
    err = _raw_error(session, EXEC, json.dumps(bad).encode())
    assert err.field is not None
    assert err.field.startswith("trajectory.y")
    nan[3, 1] = np.inf
    bad["trajectory"]["y"] = m.Float64Array.model_construct(
        dtype="<f8", shape=(30, 3), data=m.pybase64.b64encode(nan.tobytes()).decode()
    ).model_dump()
    err = _raw_error(session, EXEC, json.dumps(bad).encode())
    assert "not a finite number" in err.message
    assert service.counters.get("rejected", EXEC) == 2 + 3
    assert request(session, MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)


def test_bad_samples_are_counted_and_dropped(service: Service, session: zenoh.Session) -> None:
    pub = session.declare_publisher(STATE)
    state = examples()[m.RobotState]
    try:
        pub.put(b"garbage")
        pub.put(b'{"schema_version": 2}')
        pub.put(m.encode(state.model_copy(update={"seq": 13})))  # handler refuses it
        pub.put(m.encode(state.model_copy(update={"seq": 14})))  # handler has a bug
        pub.put(m.encode(state))
        deadline = time.monotonic() + 5.0
        while not service.received and time.monotonic() < deadline:  # type: ignore[attr-defined]
            time.sleep(0.02)
    finally:
        pub.undeclare()
    assert service.received == [state]  # type: ignore[attr-defined]
    assert service.counters.get("received", STATE) == 5
    assert service.counters.get("rejected", STATE) == 3
    assert service.counters.get("errors", STATE) == 1
    assert service.counters.get("handled", STATE) == 1


def test_a_large_payload_s_memory_is_handed_back_once_it_is_handled(
    service: Service, session: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    from lap_common.bus import runtime

    runtime.release_freed_memory()  # the real call (glibc's malloc_trim) works here
    calls: list[int] = []
    monkeypatch.setattr(runtime, "release_freed_memory", lambda: calls.append(1))
    small = _raw_error(session, EXEC, b"[" * 1000)
    assert small.code is m.ErrorCode.INVALID_PAYLOAD
    time.sleep(0.2)
    assert calls == []  # small payloads: no trim
    big = _raw_error(session, EXEC, b" " * runtime.TRIM_AFTER_BYTES + b"[")
    assert big.code is m.ErrorCode.OVERSIZED  # this key's limit is 1 MiB: Zenoh held it all
    deadline = time.monotonic() + 5.0
    while not calls and time.monotonic() < deadline:
        time.sleep(0.02)
    assert calls == [1]  # once, after the reply, with the worker back on the queue
    assert _raw_error(session, EXEC, b"{}").code is m.ErrorCode.INVALID_PAYLOAD
    time.sleep(0.2)
    assert calls == [1]


def test_a_large_deferred_query_s_memory_is_handed_back_when_it_is_answered(
    cfg: zenoh.Config, session: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    from concurrent.futures import Future

    from lap_common.bus import runtime

    calls: list[str] = []
    monkeypatch.setattr(runtime, "release_freed_memory", lambda: calls.append("trim"))
    key = "lap/test/rt/deferred-big"
    release = threading.Event()

    def on_mode(req: m.ModeRequest) -> Future[m.ModeReply]:
        fut: Future[m.ModeReply] = Future()

        def later() -> None:
            release.wait(10.0)
            calls.append("answered")
            fut.set_result(m.ModeReply(mode=req.mode, previous=m.RobotMode.POSITION))

        threading.Thread(target=later, daemon=True).start()
        return fut

    svc = Service("rt-deferred-big", config=cfg)
    with svc:
        svc.queryable(key, m.ModeRequest, on_mode, max_bytes=2 * runtime.TRIM_AFTER_BYTES)
        time.sleep(0.2)
        # valid JSON, padded with whitespace past the threshold
        big = b" " * runtime.TRIM_AFTER_BYTES + m.encode(m.ModeRequest(mode=m.RobotMode.POSITION))
        got: list[object] = []
        asker = threading.Thread(
            target=lambda: got.append(request(session, key, big, m.ModeReply, timeout=20.0))
        )
        asker.start()
        time.sleep(0.5)
        assert calls.count("trim") <= 1  # the worker's (the payload still held by the query)
        release.set()
        asker.join(20.0)
        assert got and isinstance(got[0], m.ModeReply)
        deadline = time.monotonic() + 5.0
        while calls[-1:] != ["trim"] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert calls[-2:] == ["answered", "trim"]  # once more, after the query is dropped


def test_deferred_replies_free_the_worker(cfg: zenoh.Config, session: zenoh.Session) -> None:
    """A handler returning a Future does not hold its queryable's worker: a second query
    on the same key is answered while the first one's work goes on, and the first is
    answered (reply or mapped error) when its future completes."""
    from concurrent.futures import Future

    key = "lap/test/rt/deferred"
    release = threading.Event()
    pending: list[Future[m.ModeReply]] = []

    def work(fut: Future[m.ModeReply], req: m.ModeRequest) -> None:
        release.wait(10.0)
        if req.speed_scale == 0.5:
            fut.set_exception(RequestError("refused later", field="speed_scale"))
        elif req.speed_scale == 0.75:
            fut.set_exception(KeyError("a bug later"))
        else:
            fut.set_result(m.ModeReply(mode=req.mode, previous=m.RobotMode.POSITION))

    def on_mode(req: m.ModeRequest) -> m.ModeReply | Future[m.ModeReply]:
        if req.speed_scale is None:  # answered at once
            return m.ModeReply(mode=req.mode, previous=m.RobotMode.IMPEDANCE)
        fut: Future[m.ModeReply] = Future()
        pending.append(fut)
        threading.Thread(target=work, args=(fut, req), daemon=True).start()
        return fut

    svc = Service("rt-deferred", config=cfg)
    results: dict[float, object] = {}

    def ask(scale: float) -> None:
        req = m.ModeRequest(mode=m.RobotMode.IMPEDANCE, speed_scale=scale)
        try:
            results[scale] = request(session, key, req, m.ModeReply, timeout=20.0)
        except RemoteError as exc:
            results[scale] = exc.reply

    with svc:
        svc.queryable(key, m.ModeRequest, on_mode)
        time.sleep(0.2)
        askers = [threading.Thread(target=ask, args=(s,)) for s in (0.25, 0.5, 0.75)]
        for a in askers:
            a.start()
        deadline = time.monotonic() + 10.0
        while len(pending) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(pending) == 3  # all three reached the handler: none waits for another
        quick = request(session, key, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)
        assert quick.previous is m.RobotMode.IMPEDANCE  # served while three are pending
        release.set()
        for a in askers:
            a.join(20.0)
        assert isinstance(results[0.25], m.ModeReply)
        refused = results[0.5]
        assert isinstance(refused, m.ErrorReply)
        assert refused.code is m.ErrorCode.INVALID_REQUEST and refused.field == "speed_scale"
        bug = results[0.75]
        assert isinstance(bug, m.ErrorReply) and bug.code is m.ErrorCode.INTERNAL
        assert svc.counters.get("handled", key) == 2
        assert svc.counters.get("errors", key) == 1


def test_a_flood_of_bad_samples_is_counted_in_full_but_logged_sparingly(
    service: Service, session: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    from lap_common.bus.runtime import WARNINGS_PER_S

    before = service.counters.get("rejected", STATE)
    pub = session.declare_publisher(STATE)
    with caplog.at_level(logging.WARNING, logger="lap_common.bus.runtime"):
        try:
            for i in range(200):
                pub.put(f"garbage {i}".encode())
            deadline = time.monotonic() + 5.0
            while service.counters.get("rejected", STATE) - before < 200:
                assert time.monotonic() < deadline, "the bad samples were not all counted"
                time.sleep(0.02)
        finally:
            pub.undeclare()
    flood = [r for r in caplog.records if "rejected sample" in r.getMessage()]
    assert 1 <= len(flood) <= 2 * WARNINGS_PER_S  # at most two one-second windows


def test_status_reports_counters(service: Service, session: zenoh.Session) -> None:
    request(session, MODE, m.ModeRequest(mode=m.RobotMode.POSITION), m.ModeReply)
    info = request(session, keys.status("rt-test"), None, m.StatusInfo)
    assert info.name == "rt-test"
    assert info.pid > 0
    assert info.uptime_s >= 0.0
    assert info.counters[f"{MODE}:handled"] >= 1


def test_liveliness_appears_and_disappears(cfg: zenoh.Config, session: zenoh.Session) -> None:
    events: list[tuple[str, str]] = []
    changed = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        with changed:
            events.append((str(sample.kind), keys.last_chunk(str(sample.key_expr))))
            changed.notify_all()

    sub = session.liveliness().declare_subscriber(keys.ALIVE_ALL, on_token)
    try:
        with Service("alive-test", config=cfg):
            with changed:
                assert changed.wait_for(lambda: ("SampleKind.PUT", "alive-test") in events, 5.0)
            # zenoh 1.10.2: a liveliness get right after the token appeared can still miss it
            # (a ~10 ms window); it is there on the next query.
            deadline = time.monotonic() + 5.0
            names: list[str] = []
            while "alive-test" not in names and time.monotonic() < deadline:
                names = [
                    keys.last_chunk(str(r.ok.key_expr))
                    for r in session.liveliness().get(keys.ALIVE_ALL, timeout=2.0)
                    if r.ok is not None
                ]
            assert "alive-test" in names
        with changed:
            assert changed.wait_for(lambda: ("SampleKind.DELETE", "alive-test") in events, 5.0)
    finally:
        sub.undeclare()


def test_a_service_announced_late_is_alive_only_once_its_keys_are_served(
    cfg: zenoh.Config, session: zenoh.Session
) -> None:
    """announce=False: no token until announce(); whoever sees the token finds the keys."""

    def alive() -> bool:
        return any(
            r.ok is not None for r in session.liveliness().get(keys.alive("late"), timeout=1.0)
        )

    with Service("late", config=cfg, announce=False) as svc:
        time.sleep(0.3)
        assert not alive()
        svc.queryable(
            MODE + "/late", m.ModeRequest, lambda r: m.ModeReply(mode=r.mode, previous=r.mode)
        )
        svc.announce()
        svc.announce()  # idempotent
        deadline = time.monotonic() + 5.0
        while not alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert alive()
        req = m.ModeRequest(mode=m.RobotMode.POSITION)
        assert request(session, MODE + "/late", req, m.ModeReply).mode is m.RobotMode.POSITION


def test_no_server_means_no_reply_error(session: zenoh.Session) -> None:
    with pytest.raises(NoReplyError, match="no reply"):
        request(session, "lap/test/nobody", m.StopRequest(), m.StopReply, timeout=0.5)


def test_publisher_checks_the_type(cfg: zenoh.Config) -> None:
    with Service("pub-test", config=cfg) as svc:
        pub = svc.publisher(STATE, m.RobotState)
        with pytest.raises(TypeError, match="carries RobotState"):
            pub.put(m.StopRequest())  # type: ignore[arg-type]
        pub.put(examples()[m.RobotState])
        assert svc.counters.get("published", STATE) == 1


def test_put_fields_sends_the_message_s_own_bytes(
    cfg: zenoh.Config, session: zenoh.Session
) -> None:
    """A message published as its fields (robot-sim's state) arrives as the bytes the model
    would have sent, non-finite floats included (null, as the models write them)."""
    state = examples()[m.RobotState].model_copy(update={"pen_force": float("nan")})
    got: list[bytes] = []
    sub = session.declare_subscriber(STATE, lambda s: got.append(s.payload.to_bytes()))
    try:
        with Service("fields-test", config=cfg) as svc:
            pub = svc.publisher(STATE, m.RobotState)
            deadline = time.monotonic() + 5.0
            while not got and time.monotonic() < deadline:  # until the route is in place
                pub.put_fields(state.model_dump(mode="python"))
                time.sleep(0.05)
            assert svc.counters.get("published", STATE) >= 1
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
    assert got and got[0] == m.encode(state)
    assert b'"pen_force":null' in got[0]


def test_a_slow_subscriber_does_not_stall_the_producer(cfg: zenoh.Config) -> None:
    gate = threading.Event()
    with Service("slow-test", config=cfg, queue_size=4) as slow:
        slow.subscribe(STATE, m.RobotState, lambda msg, key: gate.wait(10.0), queue_size=4)
        with Service("fast-test", config=cfg) as fast:
            pub = fast.publisher(STATE, m.RobotState, keys.TELEMETRY)
            state = examples()[m.RobotState]
            deadline = time.monotonic() + 5.0  # until the subscription is in place
            while slow.counters.get("received", STATE) == 0 and time.monotonic() < deadline:
                pub.put(state)
                time.sleep(0.05)
            t0 = time.perf_counter()
            for i in range(500):
                pub.put(state.model_copy(update={"seq": i}))
            elapsed = time.perf_counter() - t0
            gate.set()
        assert elapsed < 2.0
        deadline = time.monotonic() + 3.0
        while slow.counters.get("dropped", STATE) == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert slow.counters.get("dropped", STATE) > 0


def _quiet_arrival(svc: Service, key: str, quiet_s: float = 0.3) -> float | None:
    """``svc.last_arrival(key)`` once it has not changed for ``quiet_s``."""
    seen, since = svc.last_arrival(key), time.monotonic()
    while time.monotonic() - since < quiet_s:
        time.sleep(0.02)
        now = svc.last_arrival(key)
        if now != seen:
            seen, since = now, time.monotonic()
    return seen


def test_last_arrival_is_when_zenoh_hands_a_sample_over_not_when_it_is_handled(
    cfg: zenoh.Config,
) -> None:
    """What the learning service's robot watch reads (a run's states stopped?): a handler
    held up does not make the sender look silent; a sample over the key's limit does not
    count; a closed service is stopping."""
    gate = threading.Event()
    with Service("arrival-test", config=cfg) as svc:
        svc.subscribe(STATE, m.RobotState, lambda msg, key: gate.wait(10.0), max_bytes=4096)
        assert svc.last_arrival(STATE) is None and not svc.stopping
        with Service("sender-test", config=cfg) as sender:
            pub = sender.publisher(STATE, m.RobotState, keys.TELEMETRY)
            state = examples()[m.RobotState]
            deadline = time.monotonic() + 5.0  # until the subscription is in place
            while svc.last_arrival(STATE) is None:
                assert time.monotonic() < deadline, "no sample arrived"
                pub.put(state)
                time.sleep(0.05)
            first = _quiet_arrival(svc, STATE)  # no earlier state still on its way
            pub.put(state)  # the handler is still held up by the first sample
            deadline = time.monotonic() + 5.0
            while svc.last_arrival(STATE) == first:
                assert time.monotonic() < deadline, "the second sample's arrival was not seen"
                time.sleep(0.01)
            assert svc.counters.get("handled", STATE) == 0  # none handled yet
            seen = _quiet_arrival(svc, STATE)
            pub.put_fields({"payload": "x" * 5000})  # over the key's 4096-byte limit
            deadline = time.monotonic() + 5.0
            while svc.counters.get("rejected", STATE) == 0:
                assert time.monotonic() < deadline, "the big sample was not refused"
                time.sleep(0.01)
            assert svc.last_arrival(STATE) == seen
            gate.set()
    assert svc.stopping


def test_service_closes_cleanly_from_run(cfg: zenoh.Config) -> None:
    svc = Service("run-test", config=cfg).open()
    threading.Timer(0.2, svc.stop).start()
    t0 = time.monotonic()
    svc.run(install_signals=False)
    svc.close()
    assert time.monotonic() - t0 < 3.0
    with pytest.raises(RuntimeError, match="not open"):
        _ = svc.session


def test_a_full_command_queue_answers_busy(cfg: zenoh.Config, session: zenoh.Session) -> None:
    gate = threading.Event()

    def slow(req: m.StopRequest) -> m.StopReply:
        gate.wait(10.0)
        return m.StopReply(stopped=False)

    with Service("busy-test", config=cfg) as svc:
        svc.queryable("lap/test/busy", m.StopRequest, slow, queue_size=1)
        time.sleep(0.2)
        results: list[object] = []

        def ask() -> None:
            try:
                results.append(request(session, "lap/test/busy", m.StopRequest(), m.StopReply))
            except RemoteError as exc:
                results.append(exc.reply.code)

        threads = [threading.Thread(target=ask) for _ in range(4)]
        for t in threads:
            t.start()
            time.sleep(0.1)
        deadline = time.monotonic() + 5.0
        while m.ErrorCode.BUSY not in results and time.monotonic() < deadline:
            time.sleep(0.02)
        gate.set()
        for t in threads:
            t.join(10.0)
    assert m.ErrorCode.BUSY in results
    assert any(isinstance(r, m.StopReply) for r in results)
    assert len(results) == 4  # every query got an answer


def test_service_recording_is_opened_on_use_and_finalised(
    cfg: zenoh.Config, clean_env: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pathlib import Path

    from lap_common.bus import recording

    monkeypatch.setenv("LAP_SESSION", "svc-rec")
    with Service("rec-test", config=cfg) as svc:
        recording.log_command(svc.recording, "hello")
        assert svc.recording is svc.recording
    path = Path(str(clean_env)) / "recordings" / "svc-rec" / "rec-test.rrd"
    assert recording.read_rrd([path]).texts() == ["hello"]


def test_a_client_subscription_decodes_off_the_zenoh_thread(session: zenoh.Session) -> None:
    from lap_common.bus.runtime import Subscription

    key = "lap/test/rt/client-sub"
    got: list[tuple[str, threading.Thread]] = []
    state = examples()[m.RobotState]

    def handler(msg: m.RobotState, k: str) -> None:
        if msg.seq == 7:
            raise KeyError("a bug in the handler")  # logged; the worker goes on
        got.append((k, threading.current_thread()))

    with Subscription(session, key, m.RobotState, handler) as sub:
        time.sleep(0.1)
        session.put(key, b"garbage")
        session.put(key, m.encode(state.model_copy(update={"seq": 7})))
        session.put(key, m.encode(state))
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
    assert [k for k, _ in got] == [key]
    assert got[0][1].name == f"sub:{key}"  # decoded and handled in the subscription's worker
    assert sub.rejected == 1
