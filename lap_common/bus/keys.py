"""Every Zenoh key-expression LAP uses, defined once, with its kind, message and QoS.

The table :data:`KEYS` is the single source of truth: the runtime takes the
quality of service of a stream from it, ``docs/backbone.md`` lists it, and a
test checks that every message type it names exists in :mod:`lap_common.bus.messages`.

Cells (issue 16): every key lives under its cell, ``lap/<cell>/...`` (``lap/default/...``
when none is given). The constants here are the part after ``lap/<cell>/``
(``robot/state``): every LAP session is opened with Zenoh's ``namespace`` set to
``lap/<cell>`` (:func:`namespace`, applied by :mod:`lap_common.bus.zenoh_config`), so
Zenoh itself puts the prefix on everything the session sends (puts, queries, replies,
declarations, liveliness) and strips it from what it receives. A process of one cell
cannot even name another cell's keys; the router, its access control and cross-cell
tools (``lap status``) see the whole keys, :func:`in_cell`.

Kinds: ``pubsub`` (a stream: put / subscribe), ``query`` (a command: a
queryable that always replies, with a result or an error), ``liveliness``
(a token held while a service runs).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final, Literal

import zenoh

from lap_common.bus.messages import is_name

ROOT = "lap"
#: The environment variable that names a process's cell (``lap up --cell`` sets it).
CELL_VAR = "LAP_CELL"
#: The cell of a process that names none.
DEFAULT_CELL = "default"
#: How the key table writes the cell part of every key.
CELL_PREFIX = f"{ROOT}/<cell>"

# -------------------------------------------------------------- robot
#: Robot state stream, 250 Hz of robot time by default, up to 1 kHz (joints, tool pose, mode).
ROBOT_STATE = "robot/state"
#: Switch control mode (position / impedance / free-drive).
ROBOT_MODE = "robot/mode"
#: Start executing a trajectory; the reply says where the result will be published.
ROBOT_EXECUTE = "robot/execute"
#: Stop the current motion now.
ROBOT_STOP = "robot/stop"
#: Start / stop recording the end effector (teaching a demonstration in free-drive).
ROBOT_RECORD = "robot/record"
#: All execution results (subscribe to this to see every one).
ROBOT_EXECUTION_ALL = "robot/execution/*"
#: The operator's wrench on the end effector (simulated hand, or a force sensor).
OPERATOR_WRENCH = "operator/wrench"
#: Give the simulated operator in robot-sim a path to teach or to correct toward.
OPERATOR_SCRIPT = "operator/script"
# -------------------------------------------------------------- speech
#: All audio sources.
AUDIO_ALL = "audio/*"
#: Recognised voice commands.
SPEECH_COMMAND = "speech/command"
#: What the operator hears back: a tone for each command taken or refused, and spoken
#: words where a tone cannot say it (not under lap/<cell>/audio/*, which the recogniser listens to).
SPEECH_FEEDBACK = "speech/feedback"
# -------------------------------------------------------------- learning / production
#: Learning (phases 1-2): learn, adapt, get, list.
LEARNING_COMMAND = "learning/command"
#: Learning events (a new skill version exists).
LEARNING_EVENT = "learning/event"
#: Production (phase 3): run a skill feed-forward, halt, status (answered at once).
PRODUCTION_COMMAND = "production/command"
#: Production progress and results: a run's plan, each cycle, its end (ProductionEvent).
PRODUCTION_EVENT = "production/event"
# -------------------------------------------------------------- services
#: Liveliness tokens of all services.
ALIVE_ALL = "alive/*"
#: Status queryables of all services.
STATUS_ALL = "status/*"
# -------------------------------------------------------------- the skill library
#: The skill library shared by every cell (issue 16 item 2) lives outside the cells, in the
#: space ``lap/library`` (so ``library`` is no cell name). The library service, and the
#: sessions that talk to it, are opened with the namespace ``lap/library``
#: (:data:`LIBRARY_NAMESPACE`); the keys below are relative to it.
LIBRARY: Final = "library"
LIBRARY_NAMESPACE = f"{ROOT}/{LIBRARY}"
#: Every release's provenance, without archives.
LIBRARY_INDEX = "index"
#: What the library serves: publishes of every cell, and every release.
LIBRARY_PUBLISH_ALL = "publish/*/*"
LIBRARY_SKILLS_ALL = "skills/*/*"
# -------------------------------------------------------------- benchmarks
BENCH_ROOT = "bench"


def _chunk(kind: str, value: str) -> str:
    """Validate one key chunk (no ``/``, no wildcards, no ``$``): it is a name, not a pattern."""
    if not is_name(value):
        raise ValueError(
            f"{kind} {value!r} is not a valid name (letters, digits, _ . -, at most 64, "
            "not starting with . or -)"
        )
    return value


def robot_execution(execution_id: str) -> str:
    """Where the result of execution ``execution_id`` is published."""
    return f"robot/execution/{_chunk('execution id', execution_id)}"


def audio(source: str) -> str:
    """The audio stream of one source (a microphone, a WAV file player, …)."""
    return f"audio/{_chunk('audio source', source)}"


def alive(service: str) -> str:
    """The liveliness token a running service holds."""
    return f"alive/{_chunk('service name', service)}"


def status(service: str) -> str:
    """The queryable that answers with a service's :class:`~lap_common.bus.messages.StatusInfo`."""
    return f"status/{_chunk('service name', service)}"


def library_publish(cell: str, skill: str) -> str:
    """Where cell ``cell`` publishes ``skill`` to the library (only that cell's learning
    service may query it: the key's cell is the provenance's source, checked by the ACL)."""
    return f"publish/{_chunk('cell', cell)}/{_chunk('skill name', skill)}"


def library_skill(cell: str, skill: str) -> str:
    """The releases of ``skill`` published by ``cell``, in the library."""
    return f"skills/{_chunk('cell', cell)}/{_chunk('skill name', skill)}"


class CellError(ValueError):
    """A cell name that cannot be a key chunk."""


def check_cell(cell: str) -> str:
    """``cell`` if it is a valid cell name, else :class:`CellError` naming the problem.

    A cell name becomes a key chunk (``lap/<cell>/...``): no ``/``, no wildcards ``*`` and
    ``**``, no ``$``, ``?`` or ``#``, not empty; in short, a name: letters, digits, ``_``,
    ``.``, ``-``, at most 64 characters, not starting with ``.`` or ``-``.
    """
    if not is_name(cell):
        bad = [c for c in "/*$?#" if isinstance(cell, str) and c in cell]
        why = (
            "it is empty" if cell == "" else
            f"it contains {' '.join(repr(c) for c in bad)}" if bad else
            "it is not a name"
        )  # fmt: skip
        raise CellError(
            f"cell {cell!r} is not a valid cell name ({why}): a cell is a key chunk "
            "lap/<cell>/..., use letters, digits, _ . - (at most 64, not starting with . or -)"
        )
    if cell == LIBRARY:
        raise CellError(
            f"cell {cell!r} is not a valid cell name: {LIBRARY_NAMESPACE}/... is the skill "
            "library shared by every cell; name the cell otherwise"
        )
    return cell


def current_cell(env: Mapping[str, str] | None = None) -> str:
    """The cell of this process: ``LAP_CELL``, else :data:`DEFAULT_CELL` (validated)."""
    env = os.environ if env is None else env
    return check_cell(env.get(CELL_VAR) or DEFAULT_CELL)


def namespace(cell: str) -> str:
    """The Zenoh session namespace of ``cell``: ``lap/<cell>``."""
    return f"{ROOT}/{check_cell(cell)}"


def in_cell(key: str, cell: str) -> str:
    """The whole key of cell-relative ``key`` (``robot/state``, ``a`` → ``lap/a/robot/state``).

    ``cell`` may be ``*`` (every cell), for cross-cell observers such as ``lap status``.
    """
    return f"{ROOT}/{cell if cell == '*' else check_cell(cell)}/{key}"


def split_cell(full_key: str) -> tuple[str, str] | None:
    """``lap/a/status/x`` → ``("a", "status/x")``; a key outside any cell → None."""
    parts = str(full_key).split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not is_name(parts[1]):
        return None
    return parts[1], parts[2]


def bench(name: str) -> str:
    return f"{BENCH_ROOT}/{_chunk('bench key', name)}"


def last_chunk(key: str) -> str:
    """``alive/robot-sim`` (or ``lap/a/alive/robot-sim``) → ``robot-sim``."""
    return str(key).rsplit("/", 1)[-1]


# -------------------------------------------------------------- QoS

Kind = Literal["pubsub", "query", "liveliness"]


@dataclass(frozen=True)
class QoS:
    """Quality of service of one stream or command, and how a receiver queues it."""

    congestion: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    #: Largest payload a receiver accepts, bytes; bigger is rejected unparsed.
    max_bytes: int
    #: Items a receiver queues before its handler runs; beyond, a sample is dropped
    #: (counted) or a query answered ``busy``.
    queue: int = 1024
    #: Bytes a receiver queues at most (bounded memory whatever the senders do).
    queue_bytes: int = 64 << 20


#: Commands and control: never dropped (the producer waits), high priority; a burst of
#: 10,000 small commands is queued whole.
CONTROL = QoS(
    zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, True, 1 << 20, 1 << 16
)
#: Commands that carry trajectories (60 s at 1 kHz is about 2 MB of JSON).
BULK_COMMAND = QoS(
    zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH, False, 64 << 20, 1 << 14, 512 << 20
)
#: Emergency stop: highest user priority.
STOP = QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.REAL_TIME, True, 64 << 10, 1 << 14)
#: Telemetry: may drop under congestion, so a slow subscriber never stalls the producer.
#: Batched, not express: an express sample is a batch of its own, so the 16-batch
#: transmission queues (zenoh_config.TX_QUEUE_SIZE) held 16 ms of 1 kHz robot states and
#: a sender descheduled longer on a loaded machine (robot-sim's session, the router)
#: dropped a burst of them; batched, one batch carries some 80 states (the median latency
#: stayed 0.3 ms: a batch goes out as soon as the link is free).
TELEMETRY = QoS(zenoh.CongestionControl.DROP, zenoh.Priority.INTERACTIVE_LOW, False, 64 << 10)
#: Audio: may drop, bulk priority; a chunk at most 1 MiB (about 24 s of 16 kHz mono as
#: base64 JSON; a microphone sends 50 ms), at most 16 MiB queued (over 8 minutes of 16 kHz
#: audio): a flood of big chunks is dropped, counted, not held (the speech service's memory
#: goal, docs/speech.md: 4 MiB chunks decoded at once peaked the service above 600 MB).
AUDIO = QoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA, False, 1 << 20, 1024, 16 << 20)
#: Results and events: reliable, not urgent.
RESULT = QoS(
    zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, False, 64 << 20, 1 << 14, 512 << 20
)
#: Learning events: as results, at most 16 MiB each. An event carries its skill's
#: version history, ~1.3 KB per version (16 MiB: some 12,000 versions); the bound keeps a
#: consumer that only wants the command it names (the speech service's tones) from
#: taking 64 MiB messages.
EVENT = QoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, False, 16 << 20, 1 << 14, 256 << 20)


@dataclass(frozen=True)
class KeySpec:
    """One row of the key-expression table.

    ``key`` is relative to the cell (what the code uses in a session whose namespace is
    ``lap/<cell>``); :attr:`full` is the key on the wire, as the tables write it.
    """

    key: str
    kind: Kind
    #: Message class name in lap_common.bus.messages (request → reply for queries).
    message: str
    reply: str | None
    producer: str
    consumers: str
    qos: QoS
    doc: str
    #: ``cell``: under ``lap/<cell>/``; ``library``: under ``lap/library/``, outside the cells.
    space: Literal["cell", "library"] = "cell"

    @property
    def full(self) -> str:
        """``lap/<cell>/robot/state``, ``lap/library/index``."""
        prefix = LIBRARY_NAMESPACE if self.space == LIBRARY else CELL_PREFIX
        return f"{prefix}/{self.key}"


KEYS: tuple[KeySpec, ...] = (
    KeySpec(ROBOT_STATE, "pubsub", "RobotState", None, "robot-sim",
            "learning, executor, lap status, Rerun", TELEMETRY, "robot state, 250 Hz (<= 1 kHz)"),
    KeySpec(ROBOT_MODE, "query", "ModeRequest", "ModeReply", "learning, executor",
            "robot-sim", CONTROL, "switch position / impedance / free-drive"),
    KeySpec(ROBOT_EXECUTE, "query", "ExecuteRequest", "ExecuteReply", "learning, executor",
            "robot-sim", BULK_COMMAND, "execute a trajectory; reply names the result key"),
    KeySpec("robot/execution/<id>", "pubsub", "ExecutionResult", None, "robot-sim",
            "learning, executor", RESULT, "what was executed (with impedance flags)"),
    KeySpec(ROBOT_STOP, "query", "StopRequest", "StopReply", "executor, learning, clients",
            "robot-sim", STOP, "stop the current motion"),
    KeySpec(ROBOT_RECORD, "query", "RecordRequest", "RecordReply", "learning",
            "robot-sim", CONTROL, "start / stop recording the end effector (teaching)"),
    KeySpec(OPERATOR_WRENCH, "pubsub", "OperatorWrench", None, "operator (sim or sensor)",
            "robot-sim", TELEMETRY, "force/torque the operator applies to the end effector"),
    KeySpec(OPERATOR_SCRIPT, "query", "OperatorScript", "OperatorScriptReply", "lap demo, clients",
            "robot-sim", BULK_COMMAND, "the simulated operator: teach or correct a path"),
    KeySpec("audio/<source>", "pubsub", "AudioChunk", None, "microphone / WAV player",
            "speech", AUDIO, "PCM audio, int16"),
    KeySpec(SPEECH_COMMAND, "pubsub", "SpeechCommand", None, "speech",
            "learning, executor", CONTROL, "a recognised voice command"),
    KeySpec(SPEECH_FEEDBACK, "pubsub", "Feedback", None, "speech",
            "lap speaker, lap demo, Rerun", RESULT,
            "a tone (+ spoken words): a command taken or refused"),
    KeySpec(LEARNING_COMMAND, "query", "LearningCommand", "LearningReply",
            "clients, lap CLI, executor", "learning", BULK_COMMAND,
            "teach / run / correct / accept / undo / get / list skills"),
    KeySpec(LEARNING_EVENT, "pubsub", "LearningEvent", None, "learning",
            "speech (tones, spoken answers), lap demo, clients, Rerun", EVENT,
            "a version was created / state changed / status / rejected"),
    KeySpec(PRODUCTION_COMMAND, "query", "ProductionCommand", "ProductionReply",
            "clients, lap CLI, learning", "executor", BULK_COMMAND,
            "run a skill in production (answered at once), halt, status"),
    KeySpec(PRODUCTION_EVENT, "pubsub", "ProductionEvent", None, "executor",
            "lap demo, clients, Rerun", RESULT, "a run's plan, each cycle, its end or failure"),
    KeySpec("alive/<service>", "liveliness", "-", None, "every service",
            "lap status, lap up", CONTROL, "held while the service runs"),
    KeySpec("status/<service>", "query", "StatusRequest", "StatusInfo", "every service",
            "lap status", CONTROL, "name, version, pid, uptime, counters"),
    # the skill library, outside the cells; <cell> is the querier's own cell
    KeySpec("publish/<cell>/<skill>", "query", "LibraryPublishRequest", "LibraryReply",
            "learning (of that cell only)", "library", BULK_COMMAND,
            "publish an accepted skill with its provenance: a new release", LIBRARY),
    KeySpec("skills/<source>/<skill>", "query", "LibraryFetchRequest", "LibraryReply",
            "learning (any cell)", "library", BULK_COMMAND,
            "one release of a skill with its archive", LIBRARY),
    KeySpec(LIBRARY_INDEX, "query", "LibraryListRequest", "LibraryReply",
            "learning, lap skills library", "library", CONTROL,
            "every release's provenance (no archives)", LIBRARY),
)  # fmt: skip


def spec_for(key: str) -> KeySpec | None:
    """The table row a concrete key belongs to (``audio/mic`` → ``audio/<source>``); a
    whole key (``lap/a/audio/mic``) is read relative to its cell."""
    whole = split_cell(key)
    if whole is not None and not any(
        re.fullmatch(re.sub(r"<[a-z]+>", "[^/]+", s.key), key) for s in KEYS
    ):
        key = whole[1]
    for spec in KEYS:
        pattern = re.sub(r"<[a-z]+>", "[^/]+", spec.key)
        if re.fullmatch(pattern, key):
            return spec
    return None


def qos_for(key: str, default: QoS = CONTROL) -> QoS:
    spec = spec_for(key)
    return spec.qos if spec is not None else default


def qos_text(q: QoS) -> str:
    """The QoS as the key table writes it, e.g. ``block, data, ≤ 16384 KiB``."""
    parts = [str(v).rsplit(".", 1)[-1].lower() for v in (q.congestion, q.priority)]
    if q.express:
        parts.append("express")
    return ", ".join([*parts, f"≤ {q.max_bytes >> 10} KiB"])


def markdown_table(qos: bool = True) -> str:
    """:data:`KEYS` as the Markdown table of docs/backbone.md (with ``qos``) and of the
    README (without); a test checks both agree with this."""
    head = "| key | kind | message (→ reply) | producer | consumers |"
    rows = [head + (" QoS |" if qos else ""), "|---" * (6 if qos else 5) + "|"]
    for s in KEYS:
        msg = f"{s.message} → {s.reply}" if s.reply else s.message
        row = f"| `{s.full}` | {s.kind} | {msg} | {s.producer} | {s.consumers} |"
        rows.append(row + (f" {qos_text(s.qos)} |" if qos else ""))
    return "\n".join(rows)
