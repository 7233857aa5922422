"""The shared service runtime: what every LAP service needs, written once.

A :class:`Service` opens the Zenoh session (a context manager; its namespace is its
cell's, ``lap/<cell>``), holds the liveliness token ``alive/<name>``, answers
``status/<name>`` with its :class:`~lap_common.bus.messages.StatusInfo`, and declares
typed queryables,
subscribers and publishers:

- Zenoh callbacks only hand the query or sample to a bounded queue (never
  blocking, never raising); a worker thread per entity decodes, validates and
  calls the handler.
- Every payload is size-checked, then validated into its pydantic model. A bad
  query gets an error reply (:class:`~lap_common.bus.messages.ErrorReply`, naming the
  field); a bad sample is logged and counted. Either way the service keeps running.
- A query always gets a reply: the handler's result, or an error.
- SIGINT/SIGTERM (in :meth:`Service.run`) stop the service: everything is
  undeclared and the session closed.
"""

from __future__ import annotations

import functools
import logging
import os
import queue
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import pydantic_core
import zenoh
from pydantic import BaseModel, ValidationError

from lap_common import __version__
from lap_common.bus import keys
from lap_common.bus import messages as msgs
from lap_common.bus.messages import ErrorCode, ErrorReply, StatusInfo, StatusRequest
from lap_common.bus.session import current_session, recordings_dir
from lap_common.bus.zenoh_config import client_config

if TYPE_CHECKING:
    import rerun as rr

log = logging.getLogger(__name__)

Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel)
MsgT = TypeVar("MsgT", bound=BaseModel)

_STOP = object()
#: Warnings about bad input logged per key and second, at most (the rest are summarised).
WARNINGS_PER_S = 5


class RequestError(ValueError):
    """A refusal: the request (or sample) is well-formed but cannot be done.

    The one typed domain error the runtime maps to an error reply with :attr:`code` and
    :attr:`field` (a sample handler raising it counts the sample as ``rejected``). Any
    other exception from a handler, ``ValueError`` included, is a bug: its traceback is
    logged and the query is answered ``internal``. Services turn their own domain errors
    into it (or subclass it), never by matching message text.
    """

    def __init__(
        self, message: str, *, code: ErrorCode = ErrorCode.INVALID_REQUEST, field: str | None = None
    ):
        super().__init__(message)
        self.code = code
        self.field = field


class RemoteError(RuntimeError):
    """A query got an error reply."""

    def __init__(self, reply: ErrorReply):
        super().__init__(f"{reply.key}: {reply.code.value}: {reply.message}")
        self.reply = reply


class NoReplyError(TimeoutError):
    """A query got no reply at all (nobody serves the key, or the timeout elapsed)."""


def rss_bytes() -> int | None:
    """This process's resident memory now, bytes (Linux ``/proc``; None elsewhere)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def peak_rss_bytes() -> int | None:
    """The largest resident memory this process has had, bytes."""
    try:
        import resource
    except ImportError:  # not POSIX
        return None
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # KiB on Linux


@functools.cache
def _glibc() -> Any:
    """The C library through ctypes when it is glibc, else None."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None or not name.startswith("libc.so"):
        return None
    try:
        return ctypes.CDLL(name)
    except OSError:
        return None


def bound_allocator() -> None:
    """glibc only (a no-op elsewhere): keep the resident memory near the live data.

    A fixed mmap threshold (1 MiB) hands every large transient buffer (a 64 MiB payload,
    a decoded trajectory) back to the OS when it is freed (glibc's dynamic threshold
    would move such buffers into the heap, where they stay), and two malloc arenas
    instead of eight per core keep freed memory of many worker threads from piling up.
    Measured with the bad-input fuzzing (lap_common.tools.reliability.fuzz): the first pass
    over every key grows a service by ~60-110 MiB instead of ~200-470 MiB.
    """
    libc = _glibc()
    if libc is None:
        return
    try:
        m_mmap_threshold, m_arena_max = -3, -8  # <malloc.h>
        libc.mallopt(m_mmap_threshold, 1 << 20)
        libc.mallopt(m_arena_max, 2)
    except AttributeError:
        pass


#: A payload at least this large is followed by :func:`release_freed_memory` once it is
#: handled and freed.
TRIM_AFTER_BYTES = 4 << 20


def _large(item: zenoh.Query | zenoh.Sample) -> bool:
    """Does the query or sample carry a payload of at least :data:`TRIM_AFTER_BYTES`?"""
    payload = item.payload
    return payload is not None and len(payload) >= TRIM_AFTER_BYTES


def release_freed_memory() -> None:
    """glibc only (a no-op elsewhere): hand the freed pages inside the heap back to the OS.

    A large payload arrives from Zenoh as many 64 KiB fragments, below the mmap threshold,
    so they, and the Python objects decoded from them, are carved out of the heap; freed,
    they leave holes that stay resident (glibc trims only the top of the heap). Called
    after such a payload, ``malloc_trim`` releases them: measured with the bad-input
    fuzzing, robot-sim's second pass grew ~35 MiB without it (a fresh high-water mark of
    up to 52 MiB: the plateau test's limit is 50).
    """
    import ctypes

    trim = getattr(_glibc(), "malloc_trim", None)
    if trim is not None:
        trim(ctypes.c_size_t(0))


def configure_logging(service: str, level: str | None = None) -> None:
    """Service logging on stderr; level from ``LAP_LOG_LEVEL`` (default INFO)."""
    level = (level or os.environ.get("LAP_LOG_LEVEL", "INFO")).upper()
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format=f"%(asctime)s %(levelname)s {service}[%(process)d] %(name)s: %(message)s",
    )


class Counters:
    """Thread-safe per-key counters: received, rejected, handled, errors, dropped, published."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, int] = {}

    def inc(self, key: str, what: str, n: int = 1) -> None:
        with self._lock:
            self._c[f"{key}:{what}"] = self._c.get(f"{key}:{what}", 0) + n
            self._c[what] = self._c.get(what, 0) + n

    def get(self, what: str, key: str | None = None) -> int:
        with self._lock:
            return self._c.get(what if key is None else f"{key}:{what}", 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


class _BoundedQueue:
    """A hand-off queue bounded in items and in bytes, on :class:`queue.SimpleQueue`.

    ``offer`` never blocks: it refuses the item when ``maxsize`` items or ``max_bytes``
    bytes wait, so memory stays bounded whatever the senders do.
    """

    def __init__(self, maxsize: int, max_bytes: int = 64 << 20):
        self._q: queue.SimpleQueue[tuple[Any, int]] = queue.SimpleQueue()
        self.maxsize = maxsize
        self.max_bytes = max_bytes
        self._bytes = 0
        self._lock = threading.Lock()

    def offer(self, item: Any, nbytes: int = 0) -> bool:
        with self._lock:
            if self._q.qsize() >= self.maxsize or self._bytes + nbytes > self.max_bytes:
                return False
            self._bytes += nbytes
        self._q.put((item, nbytes))
        return True

    def put(self, item: Any) -> None:
        self._q.put((item, 0))

    def get(self) -> Any:
        return self._took(self._q.get())

    def get_nowait(self) -> Any:
        return self._took(self._q.get_nowait())

    def _took(self, entry: tuple[Any, int]) -> Any:
        item, nbytes = entry
        if nbytes:
            with self._lock:
                self._bytes -= nbytes
        return item


@dataclass
class _Entity:
    key: str
    undeclare: Callable[[], None]
    queue: _BoundedQueue | None = None
    thread: threading.Thread | None = None


class TypedPublisher(Generic[MsgT]):
    """A publisher of one message type with the stream's QoS from :data:`keys.KEYS`."""

    def __init__(self, service: Service, key: str, message: type[MsgT], qos: keys.QoS):
        self.key = key
        self.message = message
        self._service = service
        self._pub = service.session.declare_publisher(
            key,
            encoding=msgs.encoding_of(message),
            congestion_control=qos.congestion,
            priority=qos.priority,
            express=qos.express,
        )

    def put(self, msg: MsgT) -> None:
        if not isinstance(msg, self.message):
            raise TypeError(f"{self.key} carries {self.message.__name__}, not {type(msg).__name__}")
        self._pub.put(msgs.encode(msg))
        self._service.counters.inc(self.key, "published")

    def put_fields(self, fields: dict[str, Any]) -> None:
        """Publish a message given as its fields (in the model's order, JSON values) without
        building and validating the model: for a producer that computed every value itself
        at a high rate (robot-sim's state, 250 Hz of robot time; it saves a third of the
        cost of a state). Its tests check that what it sends decodes as the message."""
        # non-finite floats as null, as the models' serialiser writes them
        self._pub.put(pydantic_core.to_json(fields, inf_nan_mode="null"))
        self._service.counters.inc(self.key, "published")

    def undeclare(self) -> None:
        self._pub.undeclare()  # type: ignore[no-untyped-call]


@dataclass
class _Status:
    started_s: float = field(default_factory=time.time)
    started_mono: float = field(default_factory=time.monotonic)


class Service:
    """One LAP process on the Zenoh backbone. Use as a context manager."""

    def __init__(
        self,
        name: str,
        *,
        version: str = __version__,
        config: zenoh.Config | None = None,
        queue_size: int | None = None,
        announce: bool = True,
    ):
        """``announce``: declare the liveliness token in :meth:`open` (default), or only
        when :meth:`announce` / :meth:`run` is called, once every key is declared."""
        keys.alive(name)  # validates the name
        self._announce_on_open = announce
        self._announced = False
        self.name = name
        self.version = version
        self.counters = Counters()
        self._config = config
        self._queue_size = queue_size
        self._session: zenoh.Session | None = None
        self._entities: list[_Entity] = []
        self._stop = threading.Event()
        self._status = _Status()
        self._lock = threading.Lock()
        self._recording: rr.RecordingStream | None = None
        #: per key: (start of the current second, warnings logged in it, warnings hidden)
        self._warned: dict[str, tuple[float, int, int]] = {}
        #: per subscribed key: when a sample last arrived (time.monotonic())
        self._arrived: dict[str, float] = {}

    # ---------------------------------------------------------- lifecycle

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"service {self.name} is not open")
        return self._session

    def open(self) -> Service:
        bound_allocator()  # before zenoh and the workers start their threads
        cfg = self._config if self._config is not None else client_config()
        self._session = zenoh.open(cfg)
        try:
            self.queryable(
                keys.status(self.name), StatusRequest, self._status_reply, allow_empty=True
            )
            if self._announce_on_open:
                self.announce()
        except BaseException:
            self.close()
            raise
        log.info("service %s %s up (pid %d)", self.name, self.version, os.getpid())
        return self

    def announce(self) -> None:
        """Declare the liveliness token ``lap/<cell>/alive/<name>``: "this service is ready".

        A service that declares its queryables after :meth:`open` is built with
        ``announce=False`` and announces once they are declared (:meth:`run` does it),
        so that whoever waits for the token (``lap up``, tests, a commander) never finds
        the service alive but its keys not yet served. Idempotent."""
        with self._lock:
            if self._announced:
                return
            self._announced = True
        token = self.session.liveliness().declare_token(keys.alive(self.name))
        self._add(_Entity(keys.alive(self.name), token.undeclare))

    def close(self) -> None:
        """Undeclare everything (newest first), stop the workers, close the session; from
        here on :attr:`stopping` is true (a service's own threads that watch it end)."""
        self._stop.set()
        with self._lock:
            entities, self._entities = self._entities, []
        for ent in reversed(entities):
            try:
                ent.undeclare()
            except zenoh.ZError as exc:
                log.warning("undeclaring %s: %s", ent.key, exc)
        for ent in entities:
            if ent.queue is not None:
                _drain(ent.queue)
                ent.queue.put(_STOP)
        for ent in entities:
            if ent.thread is not None:
                ent.thread.join(timeout=5.0)
                if ent.thread.is_alive():
                    log.warning("worker for %s did not stop within 5 s", ent.key)
        if self._recording is not None:
            from lap_common.bus.recording import close_recording

            rec, self._recording = self._recording, None
            close_recording(rec)
        if self._session is not None:
            session, self._session = self._session, None
            session.close()  # type: ignore[no-untyped-call]
            log.info("service %s closed", self.name)
        self._stop.set()

    def __enter__(self) -> Service:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def stop(self) -> None:
        """Make :meth:`run` return (safe from any thread and from signal handlers)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self, *, install_signals: bool = True) -> None:
        """Announce the service (if not yet), then block until :meth:`stop`, SIGINT or
        SIGTERM."""
        self.announce()
        previous: dict[signal.Signals, Any] = {}
        if install_signals and threading.current_thread() is threading.main_thread():

            def _on_signal(signum: int, frame: FrameType | None) -> None:
                log.info("%s: %s, stopping", self.name, signal.Signals(signum).name)
                self._stop.set()

            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, _on_signal)
        try:
            while not self._stop.wait(0.5):
                pass
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @property
    def recording(self) -> rr.RecordingStream:
        """This service's Rerun recording (``<recordings>/<session>/<name>.rrd``), opened on
        first use and closed by :meth:`close`."""
        from lap_common.bus import recording  # rerun is a heavy import: only when used

        with self._lock:
            if self._recording is None:
                # one owner of the views: the learning service sends the blueprint (a tab
                # per skill version); the others' files would race it when opened together
                self._recording = recording.open_recording(
                    self.name, blueprint=self.name == "learning"
                )
            return self._recording

    # ---------------------------------------------------------- status

    def status(self) -> StatusInfo:
        session = current_session()  # not session_id(): a status must not pick one
        return StatusInfo(
            name=self.name,
            version=self.version,
            pid=os.getpid(),
            host=socket.gethostname(),
            started_s=self._status.started_s,
            uptime_s=time.monotonic() - self._status.started_mono,
            session=session,
            recordings=None if session is None else str(recordings_dir(session)),
            counters=self.counters.snapshot(),
            rss_bytes=rss_bytes(),
            peak_rss_bytes=peak_rss_bytes(),
        )

    def _status_reply(self, _req: StatusRequest) -> StatusInfo:
        return self.status()

    def last_arrival(self, key: str) -> float | None:
        """When a sample last arrived on the subscribed ``key`` (``time.monotonic()``, s),
        taken as Zenoh hands it over, before it waits for its handler: a handler held up
        (behind a lock, a slow step) does not make the sender look silent. None: none yet.
        One bigger than the key's limit does not count."""
        return self._arrived.get(key)

    # ---------------------------------------------------------- declarations

    def _add(self, ent: _Entity) -> None:
        with self._lock:
            self._entities.append(ent)

    def watch_alive(
        self, key: str, on_change: Callable[[str, bool], None], *, history: bool = False
    ) -> None:
        """Call ``on_change(name, alive)`` when a liveliness token under ``key`` (e.g.
        ``lap/<cell>/alive/*``) appears or vanishes; a crashed or disconnected holder's token
        vanishes within the lease. ``history``: the tokens alive when the watch is declared
        are reported too (``alive=True``), so a watcher that keeps a set of live names
        starts from the right one. Runs in Zenoh's thread: ``on_change`` must not block."""

        def on_sample(sample: zenoh.Sample) -> None:
            on_change(keys.last_chunk(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(key, _direct(on_sample), history=history)
        self._add(_Entity(key, sub.undeclare))

    def publisher(
        self, key: str, message: type[MsgT], qos: keys.QoS | None = None
    ) -> TypedPublisher[MsgT]:
        pub = TypedPublisher(self, key, message, qos or keys.qos_for(key))
        self._add(_Entity(key, pub.undeclare))
        return pub

    def put(self, key: str, msg: BaseModel) -> None:
        """Publish one message on a key of its own (e.g. ``lap/<cell>/robot/execution/<id>``),
        with the QoS the key table gives that key."""
        qos = keys.qos_for(key)
        self.session.put(
            key,
            msgs.encode(msg),
            encoding=msgs.encoding_of(type(msg)),
            congestion_control=qos.congestion,
            priority=qos.priority,
            express=qos.express,
        )
        self.counters.inc(key, "published")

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
        """Serve ``key``: each query is validated into ``request`` and answered by ``handler``
        (``with_key``: ``handler(request, key)``, the key the query came on, for a
        key-expression with wildcards whose chunks say what is asked).

        The handler returns the reply model, or raises :class:`RequestError` (an error
        reply naming the problem). It runs in this queryable's worker thread. Work that
        takes long (a trajectory check, planning) must not hold that worker: the handler
        then returns a :class:`~concurrent.futures.Future` of the reply and completes it
        from another thread; the worker goes on to the next query at once and the reply
        (or the error the future holds, mapped like a raised one) is sent when the future
        is done. A future that is cancelled is answered ``busy``.
        """
        qos = keys.qos_for(key)
        limit = max_bytes if max_bytes is not None else qos.max_bytes
        q = _BoundedQueue(queue_size or self._queue_size or qos.queue, qos.queue_bytes)
        call = with_key_handler(handler, with_key)

        def on_query(query: zenoh.Query) -> None:  # zenoh thread: never block, never raise
            payload = query.payload
            if not q.offer(query, 0 if payload is None else len(payload)):
                self.counters.inc(key, "dropped")
                _reply_error(query, key, ErrorCode.BUSY, f"{self.name} is busy; retry later")
                query.drop()  # type: ignore[no-untyped-call]

        worker = threading.Thread(
            target=self._query_worker,
            args=(key, q, request, call, limit, allow_empty, with_key),
            name=f"{self.name}:{key}",
            daemon=True,
        )
        worker.start()
        qa = self.session.declare_queryable(key, _direct(on_query), complete=True)
        self._add(_Entity(key, qa.undeclare, q, worker))

    def subscribe(
        self,
        key: str,
        message: type[MsgT],
        handler: Callable[[MsgT, str], None],
        *,
        max_bytes: int | None = None,
        queue_size: int | None = None,
    ) -> None:
        """Subscribe to ``key``; valid samples go to ``handler(msg, key)`` in a worker thread.

        Samples wait in a queue bounded by the key's QoS (items and bytes); when the
        handler falls that far behind, new samples are dropped and counted (``dropped``):
        a slow subscriber never stalls the producer, and memory stays bounded.
        """
        qos = keys.qos_for(key)
        limit = max_bytes if max_bytes is not None else qos.max_bytes
        items = queue_size or self._queue_size or qos.queue
        # never more bytes waiting than ``items`` samples at the limit could take
        q = _BoundedQueue(items, min(qos.queue_bytes, items * limit))

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread: never block, never raise
            size = len(sample.payload)
            if size > limit:  # refused here, so Zenoh's buffer is freed at once, not queued
                self.counters.inc(key, "received")
                self.counters.inc(key, "rejected")
                self._warn(key, "%s: dropped %d-byte sample on %s (limit %d)", self.name,
                           size, str(sample.key_expr), limit)  # fmt: skip
                return
            self._arrived[key] = time.monotonic()
            if not q.offer(sample, size):
                self.counters.inc(key, "dropped")

        worker = threading.Thread(
            target=self._sample_worker,
            args=(key, q, message, handler, limit),
            name=f"{self.name}:{key}",
            daemon=True,
        )
        worker.start()
        sub = self.session.declare_subscriber(key, _direct(on_sample))
        self._add(_Entity(key, sub.undeclare, q, worker))

    # ---------------------------------------------------------- workers

    def _query_worker(
        self,
        key: str,
        q: _BoundedQueue,
        request: type[Req],
        handler: Callable[[Req, str], BaseModel | Future[Any]],
        limit: int,
        allow_empty: bool,
        with_key: bool = False,
    ) -> None:
        for query in _items(q, release=True):
            deferred = self._answer(key, query, request, handler, limit, allow_empty, with_key)
            if deferred is None:
                query.drop()  # the final reply
            else:  # the query stays open (the callback holds it) until its future is done
                deferred.add_done_callback(functools.partial(self._finish, key, query, with_key))
            del query, deferred  # before the next item: _items frees a large one's memory

    def _finish(self, key: str, query: zenoh.Query, with_key: bool, fut: Future[BaseModel]) -> None:
        """Answer a deferred query (in whichever thread completed its future)."""
        big = _large(query)
        try:
            if fut.cancelled():
                self._reject(query, key, ErrorCode.BUSY, "the request was cancelled")
                return
            exc = fut.exception()
            if exc is None:
                self._send(key, query, fut.result(), with_key)
            else:
                self._fail(key, query, exc)
        finally:
            query.drop()  # type: ignore[no-untyped-call]  # frees Zenoh's buffer of it
            if big:
                release_freed_memory()

    def _answer(
        self,
        key: str,
        query: zenoh.Query,
        request: type[Req],
        handler: Callable[[Req, str], BaseModel | Future[Any]],
        limit: int,
        allow_empty: bool,
        with_key: bool = False,
    ) -> Future[BaseModel] | None:
        """Validate and handle one query; the future of a deferred reply, else None."""
        self.counters.inc(key, "received")
        payload = query.payload
        size = 0 if payload is None else len(payload)
        if size > limit:  # refused before copying it out of Zenoh's buffer
            self._reject(query, key, ErrorCode.OVERSIZED, f"payload of {size} bytes; the "
                         f"limit on {key} is {limit}")  # fmt: skip
            return None
        data = payload.to_bytes() if payload is not None else b""
        if not data and allow_empty:
            data = b"{}"
        try:
            req = request.model_validate_json(data)
        except ValidationError as exc:
            text, path = msgs.describe_error(exc)
            self._reject(query, key, ErrorCode.INVALID_PAYLOAD,
                         f"invalid {request.__name__}: {text}", path)  # fmt: skip
            return None
        try:
            reply = handler(req, str(query.key_expr))
        except Exception as exc:  # noqa: BLE001 - mapped: a refusal, or a bug (traceback logged)
            self._fail(key, query, exc)
            return None
        if isinstance(reply, Future):
            return reply
        self._send(key, query, reply, with_key)
        return None

    def _send(
        self, key: str, query: zenoh.Query, reply: BaseModel, on_query_key: bool = False
    ) -> None:
        """Reply on the served key ``key``, or (``on_query_key``: a ``with_key`` queryable,
        whose key has wildcards the query fills in) on the query's own key: the access
        control matches a reply's key, and a querier granted ``lap/library/publish/a/*``
        receives a reply on ``lap/library/publish/a/eight``, not on ``.../publish/*/*``
        (measured: that reply was dropped). Counters stay per served key."""
        where = str(query.key_expr) if on_query_key else key
        try:
            query.reply(where, msgs.encode(reply), encoding=msgs.encoding_of(type(reply)))
        except zenoh.ZError as exc:
            log.warning("%s: could not reply on %s: %s", self.name, key, exc)
            return
        self.counters.inc(key, "handled")

    def _fail(self, key: str, query: zenoh.Query, exc: BaseException) -> None:
        """Answer a handler's exception: a :class:`RequestError` with its code; anything
        else is a bug, logged with its traceback and answered ``internal``."""
        if isinstance(exc, RequestError):
            self._reject(query, key, exc.code, str(exc), exc.field)
            return
        log.error("%s: handler for %s failed", self.name, key, exc_info=exc)
        self.counters.inc(key, "errors")
        _reply_error(query, key, ErrorCode.INTERNAL, f"{self.name} failed to handle the "
                     "request (a bug; see its log)")  # fmt: skip

    def _warn(self, key: str, fmt: str, *args: Any) -> None:
        """A warning about bad input on ``key``, at most :data:`WARNINGS_PER_S` per second
        per key (a flood of bad input must not flood the log; the counters count all)."""
        now = time.monotonic()
        with self._lock:
            start, n, hidden = self._warned.get(key, (now, 0, 0))
            if now - start >= 1.0:
                if hidden:
                    log.warning("%s: %d more warning(s) about %s were not logged",
                                self.name, hidden, key)  # fmt: skip
                start, n, hidden = now, 0, 0
            if n >= WARNINGS_PER_S:
                self._warned[key] = (start, n, hidden + 1)
                return
            self._warned[key] = (start, n + 1, hidden)
        log.warning(fmt, *args)

    def _reject(
        self,
        query: zenoh.Query,
        key: str,
        code: ErrorCode,
        message: str,
        field: str | None = None,
    ) -> None:
        self.counters.inc(key, "rejected")
        self._warn(key, "%s: rejected query on %s: %s", self.name, key, message)
        _reply_error(query, key, code, message, field)

    def _sample_worker(
        self,
        key: str,
        q: _BoundedQueue,
        message: type[MsgT],
        handler: Callable[[MsgT, str], None],
        limit: int,
    ) -> None:
        for sample in _items(q, release=True):
            self._handle_sample(key, sample, message, handler)  # never raises
            del sample  # before the next item: _items frees a large one's memory

    def _handle_sample(
        self,
        key: str,
        sample: zenoh.Sample,
        message: type[MsgT],
        handler: Callable[[MsgT, str], None],
    ) -> None:
        sample_key = str(sample.key_expr)
        self.counters.inc(key, "received")
        data = sample.payload.to_bytes()  # within the limit: on_sample refused the rest
        try:
            msg = message.model_validate_json(data)
        except ValidationError as exc:
            self.counters.inc(key, "rejected")
            text, _ = msgs.describe_error(exc)
            self._warn(key, "%s: rejected sample on %s: invalid %s: %s", self.name, sample_key,
                       message.__name__, text)  # fmt: skip
            return
        try:
            handler(msg, sample_key)
        except RequestError as exc:
            self.counters.inc(key, "rejected")
            self._warn(key, "%s: rejected sample on %s: %s", self.name, sample_key, exc)
            return
        except Exception:  # a bug in the handler: log the traceback, keep serving
            self.counters.inc(key, "errors")
            log.exception("%s: handler for %s failed", self.name, sample_key)
            return
        self.counters.inc(key, "handled")

    # ---------------------------------------------------------- client side

    def request(
        self,
        key: str,
        msg: BaseModel,
        reply: type[Rep],
        *,
        timeout: float = 5.0,
    ) -> Rep:
        """Query ``key`` with ``msg``; the reply decoded as ``reply``, or :class:`RemoteError`."""
        return request(self.session, key, msg, reply, timeout=timeout)


class Subscription(Generic[MsgT]):
    """A client's typed subscription: Zenoh's callback only hands the sample to a bounded
    queue; a worker thread decodes it and calls ``handler(msg, key)``.

    For tools that are no service (the demo, benches, reliability scenarios): the same
    rule as :meth:`Service.subscribe` — a Zenoh callback never decodes, blocks or raises.
    A sample that does not decode is counted in :attr:`rejected` and skipped. Close it
    (or use it as a context manager) before closing the session.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        message: type[MsgT],
        handler: Callable[[MsgT, str], None],
        *,
        queue_size: int | None = None,
    ) -> None:
        qos = keys.qos_for(key)
        self.key = key
        self.rejected = 0
        self.dropped = 0
        self._q = _BoundedQueue(queue_size or qos.queue, qos.queue_bytes)
        self._message = message
        self._handler = handler
        self._limit = qos.max_bytes
        self._worker = threading.Thread(target=self._work, name=f"sub:{key}", daemon=True)
        self._worker.start()
        self._sub = session.declare_subscriber(key, _direct(self._offer))

    def _offer(self, sample: zenoh.Sample) -> None:  # zenoh thread: never block, never raise
        if not self._q.offer(sample, len(sample.payload)):
            self.dropped += 1

    def _work(self) -> None:
        for sample in _items(self._q):
            if len(sample.payload) > self._limit:
                self.rejected += 1
                continue
            try:
                msg = self._message.model_validate_json(sample.payload.to_bytes())
            except ValidationError as exc:
                self.rejected += 1
                log.warning(
                    "rejected sample on %s: %s", sample.key_expr, msgs.describe_error(exc)[0]
                )
                continue
            try:
                self._handler(msg, str(sample.key_expr))
            except RequestError as exc:
                self.rejected += 1
                log.warning("rejected sample on %s: %s", sample.key_expr, exc)
            except Exception:  # a bug in the handler: log the traceback, keep receiving
                log.exception("handler for %s failed", sample.key_expr)

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]
        self._q.put(_STOP)
        self._worker.join(timeout=5.0)

    def __enter__(self) -> Subscription[MsgT]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def request(
    session: zenoh.Session,
    key: str,
    msg: BaseModel | bytes | None,
    reply: type[Rep],
    *,
    timeout: float = 5.0,
) -> Rep:
    """One command: query, wait for the first reply, decode it (or raise the error reply)."""
    qos = keys.qos_for(key)
    if isinstance(msg, BaseModel):
        payload: bytes | None = msgs.encode(msg)
        encoding: zenoh.Encoding | None = msgs.encoding_of(type(msg))
    else:
        payload, encoding = msg, None
    replies = session.get(
        key,
        payload=payload,
        encoding=encoding,
        timeout=timeout,
        congestion_control=qos.congestion,
        priority=qos.priority,
        express=qos.express,
    )
    for r in replies:
        if r.ok is not None:
            return reply.model_validate_json(r.ok.payload.to_bytes())
        if r.err is not None:
            raise RemoteError(_error_from(key, r.err.payload.to_bytes()))
    raise NoReplyError(f"no reply on {key} within {timeout:g} s (is the service running?)")


def _error_from(key: str, data: bytes) -> ErrorReply:
    try:
        return ErrorReply.model_validate_json(data)
    except ValidationError:
        text = data.decode("utf-8", "replace")[:500]
        return ErrorReply(code=ErrorCode.INTERNAL, message=text or "(empty error)", key=key)


def _reply_error(
    query: zenoh.Query, key: str, code: ErrorCode, message: str, field: str | None = None
) -> None:
    err = ErrorReply(code=code, message=message, field=field, key=key)
    try:
        query.reply_err(msgs.encode(err), encoding=msgs.encoding_of(ErrorReply))
    except zenoh.ZError as exc:
        log.warning("could not send error reply on %s: %s", key, exc)


def _items(q: _BoundedQueue, release: bool = False) -> Iterator[Any]:
    """The queue's items until it is stopped. With ``release``: once the consumer asks for
    the next item after a :func:`_large` one (and holds no reference to it), the heap's
    freed pages go back to the OS (:func:`release_freed_memory`)."""
    while True:
        item = q.get()
        if item is _STOP:
            return
        big = release and _large(item)
        yield item
        del item  # Zenoh's buffers go with the last reference
        if big:
            release_freed_memory()


def _drain(q: _BoundedQueue) -> None:
    """Empty a queue at shutdown: queued queries get an error reply (not silence)."""
    while True:
        try:
            item = q.get_nowait()
        except queue.Empty:
            return
        if isinstance(item, zenoh.Query):
            key = str(item.key_expr)
            _reply_error(item, key, ErrorCode.BUSY, "the service is shutting down; retry later")
            item.drop()  # type: ignore[no-untyped-call]


def with_key_handler(
    handler: Callable[..., BaseModel | Future[Any]], with_key: bool
) -> Callable[[Any, str], BaseModel | Future[Any]]:
    """``handler`` as ``(request, key)``: itself (``with_key``), or dropping the key."""
    if with_key:
        return handler
    return lambda req, _key: handler(req)


def _direct(fn: Callable[[Any], None]) -> zenoh.handlers.Callback[Any]:
    """Run ``fn`` in Zenoh's own thread (no extra Python thread hop).

    Safe because every callback of this module only hands its argument to a bounded
    queue: it never blocks and never raises.
    """
    return zenoh.handlers.Callback(fn, indirect=False)
