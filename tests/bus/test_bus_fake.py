"""The in-process fake bus behaves like the runtime on the things services rely on."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import Future

import pytest

from lap_common.bus import keys
from lap_common.bus import messages as m
from lap_common.bus.fake import FakeBus
from lap_common.bus.runtime import NoReplyError, RemoteError, RequestError
from tests.bus.examples import examples

KEY = "lap/test/fake/mode"


@pytest.fixture
def bus() -> Iterator[FakeBus]:
    with FakeBus() as b:
        yield b


def _serve(bus: FakeBus) -> None:
    svc = bus.service("server")

    def on_mode(req: m.ModeRequest) -> m.ModeReply | Future[m.ModeReply]:
        if req.mode is m.RobotMode.FREE_DRIVE:
            raise RequestError("no free-drive here", field="mode", code=m.ErrorCode.BUSY)
        if req.speed_scale == 0.5:
            raise ValueError("a bug")
        if req.speed_scale == 0.25:
            fut: Future[m.ModeReply] = Future()
            threading.Timer(
                0.05, fut.set_result, args=(m.ModeReply(mode=req.mode, previous=req.mode),)
            ).start()
            return fut
        return m.ModeReply(mode=req.mode, previous=m.RobotMode.POSITION)

    svc.queryable(KEY, m.ModeRequest, on_mode)


def test_replies_errors_and_deferred_replies(bus: FakeBus) -> None:
    _serve(bus)
    client = bus.service("client")
    ok = client.request(KEY, m.ModeRequest(mode=m.RobotMode.IMPEDANCE), m.ModeReply)
    assert ok.previous is m.RobotMode.POSITION
    with pytest.raises(RemoteError) as refused:
        client.request(KEY, m.ModeRequest(mode=m.RobotMode.FREE_DRIVE), m.ModeReply)
    assert refused.value.reply.code is m.ErrorCode.BUSY and refused.value.reply.field == "mode"
    with pytest.raises(RemoteError) as bug:
        client.request(KEY, m.ModeRequest(mode=m.RobotMode.POSITION, speed_scale=0.5), m.ModeReply)
    assert bug.value.reply.code is m.ErrorCode.INTERNAL
    later = client.request(
        KEY, m.ModeRequest(mode=m.RobotMode.IMPEDANCE, speed_scale=0.25), m.ModeReply
    )
    assert later.mode is m.RobotMode.IMPEDANCE
    with pytest.raises(RemoteError) as garbage:
        client.request_raw(KEY, b"\x00not json", m.ModeReply)
    assert garbage.value.reply.code is m.ErrorCode.INVALID_PAYLOAD
    with pytest.raises(NoReplyError):
        client.request("lap/test/fake/nobody", m.StopRequest(), m.StopReply, timeout=0.2)
    status = client.request(keys.status("server"), m.StatusRequest(), m.StatusInfo)
    assert status.name == "server"
    assert status.counters[f"{KEY}:handled"] == 2
    assert status.counters[f"{KEY}:errors"] == 1


def test_samples_match_key_expressions_and_refusals_are_counted(bus: FakeBus) -> None:
    sub = bus.service("sub")
    got: list[tuple[str, m.ExecutionResult]] = []

    def on_result(res: m.ExecutionResult, key: str) -> None:
        if res.status == "failed":
            raise RequestError("refused")
        got.append((key, res))

    sub.subscribe(keys.ROBOT_EXECUTION_ALL, m.ExecutionResult, on_result)
    pub = bus.service("pub")
    done = m.ExecutionResult(execution_id="a", status="completed")
    pub.put(keys.robot_execution("a"), done)
    pub.put(keys.robot_execution("b"), done.model_copy(update={"status": "failed"}))
    pub.put_raw(keys.robot_execution("c"), b"garbage")
    pub.put(keys.ROBOT_STATE, examples()[m.RobotState])  # another key: not delivered
    bus.settle()
    assert got == [(keys.robot_execution("a"), done)]
    assert sub.counters.get("rejected", keys.ROBOT_EXECUTION_ALL) == 2
    assert sub.counters.get("handled", keys.ROBOT_EXECUTION_ALL) == 1


def test_liveliness_tokens_come_and_go(bus: FakeBus) -> None:
    bus.service("early")
    watcher = bus.service("watcher")
    seen: list[tuple[str, bool]] = []
    watcher.watch_alive(keys.ALIVE_ALL, lambda name, alive: seen.append((name, alive)))
    assert ("early", True) in seen  # tokens already there are reported (history)
    late = bus.service("late")
    bus.set_alive("early", False)  # a crash
    late.close()
    assert ("late", True) in seen and ("early", False) in seen and ("late", False) in seen
    assert "early" not in bus.alive() and "watcher" in bus.alive()
