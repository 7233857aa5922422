"""An in-process bus with the runtime :class:`~lap_common.bus.runtime.Service`'s API.

For testing a service's logic fast and without a router, as lerobot tests its robots
against a mocked motor bus: :meth:`FakeBus.service` returns a :class:`FakeService` that
a service class (``Learning``, ``Executor``, ``RobotSim``) takes in place of a real
``Service``. It keeps what matters of the real runtime:

- every message goes through its JSON encoding and is validated into its model on the
  receiving side (the real schemas, the real size limits of the key table);
- each queryable and subscriber has its own worker thread and bounded queue, so
  handlers run concurrently with the caller as they do over Zenoh;
- a handler's :class:`RequestError` becomes an error reply with its code and field,
  any other exception an ``internal`` error (counted, traceback logged); a handler may
  return a :class:`~concurrent.futures.Future` (a deferred reply);
- key-expressions match as Zenoh matches them (``zenoh.KeyExpr.intersects``);
- liveliness: every service holds ``lap/<cell>/alive/<name>`` while open;
  :meth:`FakeBus.set_alive` makes a token appear or vanish (a crash).

What it leaves out: the network, QoS priorities and congestion, and recordings
(:attr:`FakeService.recording` raises :class:`OSError`, which services already treat as
"no recording").
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from lap_common.bus import keys
from lap_common.bus import messages as msgs
from lap_common.bus.messages import ErrorCode, ErrorReply, StatusInfo, StatusRequest
from lap_common.bus.runtime import (
    Counters,
    NoReplyError,
    RemoteError,
    RequestError,
    with_key_handler,
)

log = logging.getLogger(__name__)

Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel)
MsgT = TypeVar("MsgT", bound=BaseModel)

_STOP = object()


def _matches(pattern: str, key: str) -> bool:
    return bool(zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key)))


@dataclass
class _Queryable:
    key: str
    owner: FakeService
    request: type[BaseModel]
    handler: Callable[[Any, str], Any]
    limit: int
    allow_empty: bool
    inbox: queue.Queue[Any] = field(default_factory=queue.Queue)


@dataclass
class _Subscriber:
    key: str
    owner: FakeService
    message: type[BaseModel]
    handler: Callable[[Any, str], None]
    limit: int
    maxsize: int
    inbox: queue.Queue[Any] = field(default_factory=queue.Queue)


class FakeBus:
    """The in-process bus: create services on it, then use them like real ones."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._queryables: list[_Queryable] = []
        self._subscribers: list[_Subscriber] = []
        self._watchers: list[tuple[str, Callable[[str, bool], None]]] = []
        self._alive: set[str] = set()
        self._busy = 0  # items taken by workers and not finished yet
        self._idle = threading.Condition(self._lock)
        self._services: list[FakeService] = []

    def service(self, name: str) -> FakeService:
        """An open service named ``name`` (holding its liveliness token)."""
        svc = FakeService(self, name)
        with self._lock:
            self._services.append(svc)
        self.set_alive(name, True)
        svc.queryable(keys.status(name), StatusRequest, svc._status_reply, allow_empty=True)
        return svc

    def set_alive(self, name: str, alive: bool) -> None:
        """Make the token ``lap/<cell>/alive/<name>`` appear or vanish (watchers are told)."""
        key = keys.alive(name)
        with self._lock:
            if alive == (name in self._alive):
                return
            (self._alive.add if alive else self._alive.discard)(name)
            watchers = [cb for pattern, cb in self._watchers if _matches(pattern, key)]
        for cb in watchers:  # like Zenoh's thread: callbacks must not block
            cb(name, alive)

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def settle(self, timeout: float = 10.0) -> None:
        """Wait until every queue is empty and no handler is running (a quiet bus)."""
        deadline = time.monotonic() + timeout
        with self._idle:
            while True:
                entities: list[_Queryable | _Subscriber] = [*self._queryables, *self._subscribers]
                pending = self._busy + sum(e.inbox.qsize() for e in entities)
                if pending == 0:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"the fake bus did not settle in {timeout:g} s")
                self._idle.wait(min(left, 0.01))

    def close(self) -> None:
        for svc in list(self._services):
            svc.close()

    def __enter__(self) -> FakeBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ routing

    def _declare(self, entity: _Queryable | _Subscriber) -> None:
        with self._lock:
            if isinstance(entity, _Queryable):
                self._queryables.append(entity)
            else:
                self._subscribers.append(entity)
        worker = threading.Thread(
            target=self._work, args=(entity,), name=f"fake:{entity.key}", daemon=True
        )
        entity.owner._threads.append((entity.inbox, worker))
        worker.start()

    def _watch(self, pattern: str, cb: Callable[[str, bool], None]) -> None:
        with self._lock:
            self._watchers.append((pattern, cb))
            present = [n for n in self._alive if _matches(pattern, keys.alive(n))]
        for name in present:  # like a liveliness subscriber with history
            cb(name, True)

    def _publish(self, key: str, data: bytes) -> None:
        with self._lock:
            subs = [s for s in self._subscribers if _matches(s.key, key)]
        for sub in subs:
            if len(data) <= sub.limit:
                sub.owner._arrived[sub.key] = time.monotonic()
            if sub.inbox.qsize() >= sub.maxsize:
                sub.owner.counters.inc(sub.key, "dropped")
                continue
            sub.inbox.put((key, data))

    def _query(self, key: str, data: bytes, timeout: float) -> bytes | ErrorReply:
        with self._lock:
            targets = [q for q in self._queryables if _matches(q.key, key)]
        if not targets:
            raise NoReplyError(f"no reply on {key} within {timeout:g} s (is the service running?)")
        answer: Future[bytes | ErrorReply] = Future()
        targets[0].inbox.put((key, data, answer))
        try:
            return answer.result(timeout=timeout)
        except TimeoutError:
            raise NoReplyError(f"no reply on {key} within {timeout:g} s") from None

    def _work(self, entity: _Queryable | _Subscriber) -> None:
        while True:
            item = entity.inbox.get()
            if item is _STOP:
                return
            with self._lock:
                self._busy += 1
            try:
                if isinstance(entity, _Queryable):
                    self._answer(entity, *item)
                else:
                    self._deliver(entity, *item)
            finally:
                with self._idle:
                    self._busy -= 1
                    self._idle.notify_all()

    def _answer(
        self, q: _Queryable, key: str, data: bytes, answer: Future[bytes | ErrorReply]
    ) -> None:
        counters = q.owner.counters
        counters.inc(q.key, "received")

        def refuse(code: ErrorCode, message: str, fld: str | None = None) -> None:
            counters.inc(q.key, "rejected")
            answer.set_result(ErrorReply(code=code, message=message, field=fld, key=key))

        def fail(exc: BaseException) -> None:
            if isinstance(exc, RequestError):
                refuse(exc.code, str(exc), exc.field)
                return
            log.error("%s: handler for %s failed", q.owner.name, key, exc_info=exc)
            counters.inc(q.key, "errors")
            text = f"{q.owner.name} failed to handle the request (a bug)"
            answer.set_result(ErrorReply(code=ErrorCode.INTERNAL, key=key, message=text))

        def send(reply: BaseModel) -> None:
            counters.inc(q.key, "handled")
            answer.set_result(msgs.encode(reply))

        if len(data) > q.limit:
            refuse(ErrorCode.OVERSIZED, f"payload of {len(data)} bytes; the limit on "
                   f"{q.key} is {q.limit}")  # fmt: skip
            return
        if not data and q.allow_empty:
            data = b"{}"
        try:
            req = q.request.model_validate_json(data)
        except ValidationError as exc:
            text, path = msgs.describe_error(exc)
            refuse(ErrorCode.INVALID_PAYLOAD, f"invalid {q.request.__name__}: {text}", path)
            return
        try:
            reply = q.handler(req, key)
        except Exception as exc:  # noqa: BLE001 - mapped like the runtime maps it
            fail(exc)
            return
        if not isinstance(reply, Future):
            send(reply)
            return

        def done(fut: Future[BaseModel]) -> None:
            if fut.cancelled():
                refuse(ErrorCode.BUSY, "the request was cancelled")
            elif fut.exception() is not None:
                fail(fut.exception())  # type: ignore[arg-type]
            else:
                send(fut.result())

        reply.add_done_callback(done)

    def _deliver(self, sub: _Subscriber, key: str, data: bytes) -> None:
        counters = sub.owner.counters
        counters.inc(sub.key, "received")
        if len(data) > sub.limit:
            counters.inc(sub.key, "rejected")
            return
        try:
            msg = sub.message.model_validate_json(data)
        except ValidationError:
            counters.inc(sub.key, "rejected")
            return
        try:
            sub.handler(msg, key)
        except RequestError as exc:
            counters.inc(sub.key, "rejected")
            log.warning("%s: rejected sample on %s: %s", sub.owner.name, key, exc)
            return
        except Exception:
            counters.inc(sub.key, "errors")
            log.exception("%s: handler for %s failed", sub.owner.name, key)
            return
        counters.inc(sub.key, "handled")


class FakePublisher(Generic[MsgT]):
    """A typed publisher on the fake bus (the runtime's ``TypedPublisher`` API)."""

    def __init__(self, service: FakeService, key: str, message: type[MsgT]) -> None:
        self.key = key
        self.message = message
        self._service = service

    def put(self, msg: MsgT) -> None:
        if not isinstance(msg, self.message):
            raise TypeError(f"{self.key} carries {self.message.__name__}, not {type(msg).__name__}")
        self._service.put(self.key, msg)

    def undeclare(self) -> None:
        pass


class FakeService:
    """One process on the fake bus; the methods are the runtime ``Service``'s."""

    def __init__(self, bus: FakeBus, name: str) -> None:
        keys.alive(name)  # validates the name
        self.bus = bus
        self.name = name
        self.counters = Counters()
        self._stop = threading.Event()
        self._threads: list[tuple[queue.Queue[Any], threading.Thread]] = []
        self._started = time.monotonic()
        self._arrived: dict[str, float] = {}

    # ---------------------------------------------------------- lifecycle

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()

    def run(self, *, install_signals: bool = True) -> None:
        while not self._stop.wait(0.05):
            pass

    def close(self) -> None:
        """Leave the bus: the token vanishes, the workers stop."""
        self._stop.set()
        self.bus.set_alive(self.name, False)
        with self.bus._lock:
            self.bus._queryables = [q for q in self.bus._queryables if q.owner is not self]
            self.bus._subscribers = [s for s in self.bus._subscribers if s.owner is not self]
        for inbox, _ in self._threads:
            inbox.put(_STOP)
        for _, worker in self._threads:
            worker.join(timeout=5.0)

    def __enter__(self) -> FakeService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def recording(self) -> Any:
        raise OSError("no Rerun recording on the fake bus")

    def last_arrival(self, key: str) -> float | None:
        """When a sample last arrived on the subscribed ``key`` (``time.monotonic()``)."""
        return self._arrived.get(key)

    def _status_reply(self, _req: StatusRequest) -> StatusInfo:
        return StatusInfo(name=self.name, version="fake", pid=0, host="fake-bus",
                          started_s=0.0, uptime_s=time.monotonic() - self._started,
                          counters=self.counters.snapshot())  # fmt: skip

    # ---------------------------------------------------------- declarations

    def queryable(
        self,
        key: str,
        request: type[Req],
        handler: Callable[..., BaseModel | Future[Any]],
        *,
        max_bytes: int | None = None,
        allow_empty: bool = False,
        queue_size: int | None = None,
        with_key: bool = False,
    ) -> None:
        limit = max_bytes if max_bytes is not None else keys.qos_for(key).max_bytes
        call = with_key_handler(handler, with_key)
        self.bus._declare(_Queryable(key, self, request, call, limit, allow_empty))

    def subscribe(
        self,
        key: str,
        message: type[MsgT],
        handler: Callable[[MsgT, str], None],
        *,
        max_bytes: int | None = None,
        queue_size: int | None = None,
    ) -> None:
        qos = keys.qos_for(key)
        limit = max_bytes if max_bytes is not None else qos.max_bytes
        self.bus._declare(_Subscriber(key, self, message, handler, limit, queue_size or qos.queue))

    def publisher(
        self, key: str, message: type[MsgT], qos: keys.QoS | None = None
    ) -> FakePublisher[MsgT]:
        return FakePublisher(self, key, message)

    def put(self, key: str, msg: BaseModel) -> None:
        self.bus._publish(key, msgs.encode(msg))
        self.counters.inc(key, "published")

    def put_raw(self, key: str, data: bytes) -> None:
        """Publish bytes as they are (a test sending garbage)."""
        self.bus._publish(key, data)

    def watch_alive(
        self, key: str, on_change: Callable[[str, bool], None], *, history: bool = True
    ) -> None:
        """As :meth:`Service.watch_alive`; the tokens present are always reported (the
        fake's watch has history whatever ``history`` says)."""
        del history
        self.bus._watch(key, on_change)

    # ---------------------------------------------------------- client side

    def request(self, key: str, msg: BaseModel, reply: type[Rep], *, timeout: float = 5.0) -> Rep:
        """Query ``key``; the reply decoded as ``reply``, or :class:`RemoteError`."""
        return self.request_raw(key, msgs.encode(msg), reply, timeout=timeout)

    def request_raw(self, key: str, data: bytes, reply: type[Rep], *, timeout: float = 5.0) -> Rep:
        got = self.bus._query(key, data, timeout)
        if isinstance(got, ErrorReply):
            raise RemoteError(got)
        return reply.model_validate_json(got)
