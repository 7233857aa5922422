"""Bad input for every key a LAP service serves or consumes: deterministic cases and a runner.

Targets (:func:`targets`) are the rows of :data:`lap_common.bus.keys.KEYS` that a service
serves (queries) or subscribes to (streams), each bound to a concrete key, the message
its consumer validates and the services that consume it. :func:`uncovered` names the
rows no target covers (only the liveliness row). The skill library's keys
(``lap/library/publish/<cell>/<skill>``, ``skills/<source>/<skill>``, ``index`` and its
``status/library``, served by ``lap up --library``) are targets in the library's space
(``Target.space``): the runner sends them on a session opened with
``client_config(..., cell=keys.LIBRARY)``.

Cases (:func:`cases_for`) are deterministic for a seed. They are built from one *valid*
message per key (or per sub-command of ``lap/<cell>/learning/command``), so that each case
carries one problem:

``random_bytes``, ``empty``, ``json_scalar``, ``truncated``, ``non_utf8``,
``deep_nesting``, ``huge_json``, ``oversized``
    the payload itself (noise, a cut valid message, bytes that are not UTF-8, nesting
    beyond any parser's depth, a 100 000-key object, a valid message padded with
    whitespace to one byte above the key's ``max_bytes``);
``schema_version``, ``extra_field``, ``missing_field``, ``wrong_type``, ``non_finite``,
``out_of_range``, ``bad_enum``, ``bad_string``, ``wrong_length``, ``bad_array``
    one field of the valid message changed, driven by its JSON Schema: NaN and
    ±Infinity as JSON tokens, values just beyond each bound and ±1e308, numbers as
    strings, unknown enum values, names that break the pattern, tuples of the wrong
    length, encoded arrays with a wrong dtype, bad base64 or a shape that does not
    match the data. Only mutations the schema rejects are kept (checked locally with
    the same model the service uses); the others are listed as ``schema_valid``;
``trajectory``
    a trajectory (execute, operator script, learn, adapt, execution result) with NaN
    or infinite samples, non-increasing or negative time, mismatched lengths, wrong
    dimensions, too few or 10^6 samples, an absurd duration, points far outside the
    workspace or below the table, a path too fast for the joints or with a
    high-frequency wiggle between the samples a coarse check looks at;
``semantic`` / ``forged``
    schema-valid messages the service must refuse by its own checks (the state it is
    in, unknown skills, zip-bomb and path-traversal archives; for streams: robot states
    beyond the joint ranges or the workspace, audio at the wrong rate or naming another
    source). For the library (each case on its own concrete key where the key is the
    point): a release published under another cell's or skill's key, under the cell
    ``library`` or the chunks ``..``; a size or SHA-256 that is not the archive's, an
    archive altered on the way; a lineage not accepted, not from a learned L1, broken or
    ending before the published version; archives that are not base64 or no zip, without
    or with a bad ``skill.json`` (a list, not JSON, nested 100 000 deep, another skill,
    another current version, other versions), without L1's file, with path-traversal or
    absolute members, a member twice, 10 002 members, a 136 MiB zip bomb; version files
    that are no npz, hold no trajectory, a pickled array, a header claiming 10^12 samples,
    an inner zip bomb; and (family ``trajectory``) a version whose trajectory is one of
    the trajectory cases above. Fetches of skills and cells nobody published (or the cell
    ``library``, or ``..``).

Runner (:func:`run_fuzz`): each query case is sent and must get an error reply
(:class:`~lap_common.bus.messages.ErrorReply`) whose ``field`` or ``message`` names the
problem; each stream case is published and the consumers' counters
(``lap/<cell>/status/<service>``) must show it ``rejected``. After each key the consumers'
pids are compared (a crash is a pid that changed or a status query nobody answers),
and the resident memory of every service is read before and after. The report
(:class:`FuzzReport`, :meth:`FuzzReport.as_dict` for JSON) gives per key the cases
tried, error replies, acceptances (justified by design or not), silences, crashes and
memory growth.

Acceptances justified by design (``FuzzCase.accept_reason``; everything else accepted is
a failure): an empty payload on the keys that take one (status, a bare stop, the
library's index: every release); the result of an execution nobody runs (ignored); and a
library release whose trajectory a robot cannot run (beyond its reach, below its table,
through its base, shorter than its shortest motion: :data:`ROBOT_ONLY_VARIANTS`). The
library runs no robot: it checks a release's trajectories as trajectories (what any
:class:`~lap_common.bus.messages.TrajectoryMsg` must be), and the cell that fetches a
release checks it against its own robot and refuses it naming why
(:data:`UNRUNNABLE_REASON`; tests/reliability/test_fuzz.py checks that refusal live).
Speeds are not in those cases: production scales a skill's timing to the robot's limits.
"""

from __future__ import annotations

import base64
import copy
import dataclasses
import functools
import hashlib
import io
import json
import math
import random
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from dataclasses import field as _field
from typing import Any

import numpy as np
import zenoh
from pydantic import BaseModel, ValidationError

from lap_common.bus import keys
from lap_common.bus import library as lib
from lap_common.bus import messages as m
from lap_common.core.examples import EightSpec, eight_demo
from lap_common.core.trajectory import Trajectory
from lap_common.robot.iiwa14 import HOME_POSTURE
from lap_common.tools.reliability import SERVICE_NAMES

#: Case families, in the order :func:`cases_for` samples them.
FAMILIES: tuple[str, ...] = (
    "random_bytes",
    "empty",
    "json_scalar",
    "truncated",
    "non_utf8",
    "deep_nesting",
    "huge_json",
    "oversized",
    "schema_version",
    "extra_field",
    "missing_field",
    "wrong_type",
    "non_finite",
    "out_of_range",
    "bad_enum",
    "bad_string",
    "wrong_length",
    "bad_array",
    "trajectory",
    "semantic",
    "forged",
)

#: The robot's resting posture in robot-sim (joints 1..7, rad): a plausible forged state.
_POSTURE = tuple(HOME_POSTURE.tolist())  # the robot layer's posture
#: Above the plate centre, where robot-sim starts (m).
_HOME = (0.55, 0.0, 0.132)
#: The owner the fuzzer's execute requests name (the fuzzing client holds its token).
FUZZ_OWNER = "fuzz"
#: The skill library's service (``lap up --library``), in the space ``lap/library``.
LIBRARY_SERVICE: str = keys.LIBRARY
#: Every service whose keys :func:`targets` knows: a cell's, and the library.
FUZZ_SERVICES: tuple[str, ...] = (*SERVICE_NAMES, LIBRARY_SERVICE)


# ================================================================== targets


@dataclass(frozen=True)
class Target:
    """One key under test: where cases go, what validates them, who must refuse them.

    spec : the row of :data:`lap_common.bus.keys.KEYS`; key : the concrete key cases are sent
    to; model : what the consumer validates the payload into; consumers : the services
    that serve (query) or subscribe to (stream) it; counter_key : the key-expression they
    count it under in ``StatusInfo.counters``; allow_empty : an empty payload is a valid
    request (status, stop); noisy : live traffic moves the counters (the robot state
    stream), so only ``rejected`` can be attributed to a case; space : where ``key`` is,
    ``cell`` (``lap/<cell>/``, the fuzzing session's cell) or ``library`` (``lap/library/``,
    sent on a session in the library's space).
    """

    spec: keys.KeySpec
    key: str
    model: type[BaseModel]
    consumers: tuple[str, ...]
    counter_key: str
    allow_empty: bool = False
    noisy: bool = False
    space: str = "cell"

    @property
    def name(self) -> str:
        """The table row's key (``lap/<cell>/audio/<source>``)."""
        return self.spec.key

    @property
    def kind(self) -> str:
        return self.spec.kind

    @property
    def max_bytes(self) -> int:
        return self.spec.qos.max_bytes

    @property
    def timeout_s(self) -> float:
        """How long a query case waits for its reply."""
        return 60.0 if self.max_bytes > keys.CONTROL.max_bytes else 10.0


def _spec(key: str) -> keys.KeySpec:
    for s in keys.KEYS:
        if s.key == key:
            return s
    raise KeyError(key)


def targets(services: Sequence[str] = FUZZ_SERVICES, *, tag: str = "fuzz") -> list[Target]:
    """Every key a service in ``services`` serves or consumes (plus unconsumed streams).

    ``tag`` names the concrete keys of the parametrised rows (``lap/<cell>/audio/<tag>``,
    ``lap/<cell>/robot/execution/<tag>``, ``lap/library/publish/<tag>/<tag>-skill``).
    The library's keys (``services`` naming :data:`LIBRARY_SERVICE`) are in its space.
    """
    rows: list[Target] = [
        Target(_spec(keys.ROBOT_MODE), keys.ROBOT_MODE, m.ModeRequest, ("robot-sim",),
               keys.ROBOT_MODE),
        Target(_spec(keys.ROBOT_EXECUTE), keys.ROBOT_EXECUTE, m.ExecuteRequest, ("robot-sim",),
               keys.ROBOT_EXECUTE),
        Target(_spec(keys.ROBOT_STOP), keys.ROBOT_STOP, m.StopRequest, ("robot-sim",),
               keys.ROBOT_STOP, allow_empty=True),
        Target(_spec(keys.ROBOT_RECORD), keys.ROBOT_RECORD, m.RecordRequest, ("robot-sim",),
               keys.ROBOT_RECORD),
        Target(_spec(keys.OPERATOR_SCRIPT), keys.OPERATOR_SCRIPT, m.OperatorScript,
               ("robot-sim",), keys.OPERATOR_SCRIPT),
        Target(_spec(keys.LEARNING_COMMAND), keys.LEARNING_COMMAND, m.LearningCommand,
               ("learning",), keys.LEARNING_COMMAND),
        Target(_spec(keys.PRODUCTION_COMMAND), keys.PRODUCTION_COMMAND, m.ProductionCommand,
               ("executor",), keys.PRODUCTION_COMMAND),
    ]  # fmt: skip
    rows += [
        Target(_spec("status/<service>"), keys.status(s), m.StatusRequest, (s,),
               keys.status(s), allow_empty=True,
               space=keys.LIBRARY if s == LIBRARY_SERVICE else "cell")
        for s in services
    ]  # fmt: skip
    lib_ = LIBRARY_SERVICE
    rows += [
        # the library (lap/library, outside the cells): a publish of the fuzzer's cell, a
        # fetch of a skill nobody published (every case is refused, none finds a release)
        Target(_spec("publish/<cell>/<skill>"), keys.library_publish(tag, f"{tag}-skill"),
               m.LibraryPublishRequest, (lib_,), keys.LIBRARY_PUBLISH_ALL, space=keys.LIBRARY),
        Target(_spec("skills/<source>/<skill>"), keys.library_skill(tag, f"{tag}-none"),
               m.LibraryFetchRequest, (lib_,), keys.LIBRARY_SKILLS_ALL, allow_empty=True,
               space=keys.LIBRARY),
        Target(_spec(keys.LIBRARY_INDEX), keys.LIBRARY_INDEX, m.LibraryListRequest, (lib_,),
               keys.LIBRARY_INDEX, allow_empty=True, space=keys.LIBRARY),
    ]  # fmt: skip
    rows += [
        Target(_spec(keys.ROBOT_STATE), keys.ROBOT_STATE, m.RobotState,
               ("learning", "executor"), keys.ROBOT_STATE, noisy=True),
        Target(_spec(keys.OPERATOR_WRENCH), keys.OPERATOR_WRENCH, m.OperatorWrench,
               ("robot-sim",), keys.OPERATOR_WRENCH),
        Target(_spec("audio/<source>"), keys.audio(tag), m.AudioChunk, ("speech",),
               keys.AUDIO_ALL),
        Target(_spec(keys.SPEECH_COMMAND), keys.SPEECH_COMMAND, m.SpeechCommand,
               ("learning", "executor"), keys.SPEECH_COMMAND),
        Target(_spec("robot/execution/<id>"), keys.robot_execution(tag), m.ExecutionResult,
               ("learning",), keys.ROBOT_EXECUTION_ALL),
        # the speech service answers learning events with a tone (clients and Rerun take
        # them too)
        Target(_spec(keys.LEARNING_EVENT), keys.LEARNING_EVENT, m.LearningEvent, ("speech",),
               keys.LEARNING_EVENT),
        # no service subscribes to the tones (lap speaker does): published, liveness checked
        Target(_spec(keys.SPEECH_FEEDBACK), keys.SPEECH_FEEDBACK, m.Feedback, (),
               keys.SPEECH_FEEDBACK),
        # likewise production events (the demo, clients and Rerun take them)
        Target(_spec(keys.PRODUCTION_EVENT), keys.PRODUCTION_EVENT, m.ProductionEvent, (),
               keys.PRODUCTION_EVENT),
    ]  # fmt: skip
    chosen = set(services)
    out: list[Target] = []
    for t in rows:
        consumers = tuple(c for c in t.consumers if c in chosen)
        if t.consumers and not consumers:
            continue
        out.append(dataclasses.replace(t, consumers=consumers))
    return out


def uncovered(chosen: Sequence[Target]) -> list[str]:
    """Rows of :data:`lap_common.bus.keys.KEYS` (other than liveliness) no target covers."""
    covered = {t.name for t in chosen}
    return [s.key for s in keys.KEYS if s.kind != "liveliness" and s.key not in covered]


# ================================================================== cases


@dataclass(frozen=True)
class FuzzCase:
    """One bad input for one key.

    family : one of :data:`FAMILIES`; description : what is wrong with it; expect : an
    error naming the problem contains one of these (in its ``field`` or ``message``,
    case-insensitive; empty: any error); accept_reason : set when accepting the input is
    right by design (documented), e.g. an empty stop request.
    """

    target: str
    key: str
    family: str
    description: str
    make: Callable[[], bytes] = _field(repr=False, compare=False)
    expect: tuple[str, ...] = ()
    accept_reason: str | None = None

    def payload(self) -> bytes:
        """The bytes to send (built on demand: a few cases are tens of megabytes)."""
        return self.make()


def _const(data: bytes) -> Callable[[], bytes]:
    return lambda: data


def _dumps(doc: Any) -> bytes:
    """JSON with NaN / Infinity tokens where the document holds them."""
    return json.dumps(doc, allow_nan=True, separators=(",", ":")).encode()


def _doc(msg: BaseModel) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(m.encode(msg))
    return out


def _traj(duration_s: float = 10.0, rate_hz: float = 50.0) -> Trajectory:
    """The eight on the plate: reachable, within the joint ranges and speeds."""
    return eight_demo(EightSpec(duration_s=duration_s, rate_hz=rate_hz))


def _traj_msg(duration_s: float = 10.0, rate_hz: float = 50.0) -> m.TrajectoryMsg:
    return m.TrajectoryMsg.from_trajectory(_traj(duration_s, rate_hz))


def _enc(a: np.ndarray[Any, Any], dtype: str = "<f8") -> dict[str, Any]:
    """An encoded array straight from bytes: NaN, any shape, no checks."""
    arr = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(arr.shape),
            "data": base64.b64encode(arr.tobytes()).decode("ascii")}  # fmt: skip


def _traj_doc(
    t: np.ndarray[Any, Any], y: np.ndarray[Any, Any], imp: np.ndarray[Any, Any] | None = None
) -> dict[str, Any]:
    doc = {"t": _enc(t), "y": _enc(y)}
    if imp is not None:
        doc["impedance"] = _enc(imp, "|u1")
    return doc


def _examples(target: Target, tag: str) -> list[BaseModel]:
    """Valid messages for ``target``: each case changes one thing in one of them."""
    tm = _traj_msg()
    n = target.name
    if n == keys.ROBOT_MODE:
        stiff = m.Stiffness(translational=(300.0,) * 3, rotational=(30.0,) * 3)
        return [m.ModeRequest(mode=m.RobotMode.IMPEDANCE, stiffness=stiff, speed_scale=0.5)]
    if n == keys.ROBOT_EXECUTE:
        return [
            m.ExecuteRequest(
                execution_id=f"{tag}-run", trajectory=tm, speed_scale=1.0, owner=FUZZ_OWNER
            )
        ]
    if n == keys.ROBOT_STOP:
        return [m.StopRequest(reason=f"{tag}: stop")]
    if n == keys.ROBOT_RECORD:
        return [m.RecordRequest(action="stop")]
    if n == keys.OPERATOR_SCRIPT:
        return [m.OperatorScript(script_id=f"{tag}-script", kind="teach", path=_line_msg())]
    if n == keys.LEARNING_COMMAND:
        s = f"{tag}-skill"
        return [
            m.LearnRequest(skill=s, demonstration=tm, n_kernels=50),
            m.AdaptRequest(skill=s, correction=tm, splice=m.Splice.HARD, region=(1.0, 2.0)),
            m.GetSkillRequest(skill=s, version=1),
            m.ListSkillsRequest(),
            m.RecordCommand(skill=s, n_kernels=50),
            m.RunRequest(skill=s, correction_speed=0.5),
            m.ActionRequest(command="accept", skill=s),
            m.ConfigureRequest(skill=s, splice=m.Splice.HARD),
            m.DeleteSkillRequest(skill=s),
            m.ExportSkillRequest(skill=s),
            m.ImportSkillRequest(archive=_empty_zip(), skill=s),
        ]
    if n == keys.PRODUCTION_COMMAND:
        return [m.ProductionCommand(command="run", skill=f"{tag}-skill", cycles=1, speed=1.5)]
    if n == "status/<service>":
        return [m.StatusRequest()]
    if n == keys.ROBOT_STATE:
        return [_state()]
    if n == keys.OPERATOR_WRENCH:
        return [m.OperatorWrench(seq=1, stamp_s=1.7e9, force=(0.0, 5.0, 0.0))]
    if n == "audio/<source>":
        pcm = m.Int16Array.encode(np.zeros(320, dtype=np.int16))
        return [m.AudioChunk(source=keys.last_chunk(target.key), seq=0, stamp_s=1.7e9,
                             sample_rate_hz=16000, pcm=pcm)]  # fmt: skip
    if n == keys.SPEECH_COMMAND:
        return [m.SpeechCommand(command=m.VoiceCommand.ACCEPT, phrase="accept", confidence=0.9,
                                language="en", t_start_s=1.0, t_end_s=1.5, source=tag,
                                stamp_s=1.7e9)]  # fmt: skip
    if n == "robot/execution/<id>":
        return [m.ExecutionResult(execution_id=keys.last_chunk(target.key), status="completed",
                                  executed=tm)]  # fmt: skip
    if n == keys.LEARNING_EVENT:
        return [m.LearningEvent(kind="state", message=f"{tag}", stamp_s=1.7e9)]
    if n == keys.SPEECH_FEEDBACK:
        pcm = m.Int16Array.encode(np.zeros(160, dtype=np.int16))
        return [m.Feedback(kind="taken", command="run", text=tag, stamp_s=1.7e9,
                           sample_rate_hz=16000, pcm=pcm)]  # fmt: skip
    if n == keys.PRODUCTION_EVENT:
        return [m.ProductionEvent(run_id=f"{tag}-run", kind="finished", state="completed",
                                  skill="eight", version=1, cycles=1, cycles_done=1)]  # fmt: skip
    if n == "publish/<cell>/<skill>":
        cell, skill = target.key.split("/")[-2:]
        return [release_request(cell, skill)]
    if n == "skills/<source>/<skill>":
        return [m.LibraryFetchRequest(release=1)]
    if n == keys.LIBRARY_INDEX:
        return [m.LibraryListRequest(source_cell=tag, skill=f"{tag}-skill")]
    raise KeyError(n)


# ------------------------------------------------------------------ library releases


def _npz(arrays: dict[str, np.ndarray[Any, Any]]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def _index(skill: str, versions: Sequence[int] = (1,), current: int = 1) -> dict[str, Any]:
    """A skill store's index (``skill.json``) holding ``versions``, as the library reads it."""
    return {"format": 1, "name": skill, "created_s": 1.7e9, "splice": "smooth",
            "n_kernels": None, "current": current, "redo": [], "demos": [],
            "versions": [{"version": v, "created_s": 1.7e9, "parent": v - 1 if v > 1 else None,
                          "demonstration": "d0001", "duration_s": 10.0, "accepted": True}
                         for v in versions]}  # fmt: skip


@functools.lru_cache(maxsize=1)
def _eight_dmp() -> dict[str, np.ndarray[Any, Any]]:
    """The DMP of the eight, as a version file holds it (``dmp/...``)."""
    from lap_common.core.approximators import BSplineLS
    from lap_common.core.dmp import learn
    from lap_common.core.serialize import dmp_to_arrays

    return {f"dmp/{k}": v for k, v in dmp_to_arrays(learn(_traj(), BSplineLS(50))).items()}


def release_files(
    skill: str, t: np.ndarray[Any, Any] | None = None, y: np.ndarray[Any, Any] | None = None
) -> dict[str, bytes]:
    """The members of a release of ``skill`` with one version, L1, the eight on the plate
    (its DMP and rollout, as a cell's store writes it: a cell can fetch it), or the eight's
    DMP with the trajectory ``t``, ``y``."""
    base = _traj()
    arrays = {**_eight_dmp(), "traj/t": base.t if t is None else t,
              "traj/y": base.y if y is None else y}  # fmt: skip
    return {"skill.json": json.dumps(_index(skill)).encode(), "v0001.npz": _npz(arrays)}


def provenance_doc(cell: str, skill: str, raw: bytes, **changes: Any) -> dict[str, Any]:
    """The provenance of ``raw`` as release L1 of ``skill`` of ``cell`` (JSON), changed."""
    v1 = m.VersionInfo(version=1, created_s=1.7e9, demonstration="d0001", duration_s=10.0,
                       accepted=True, accepted_s=1.7e9, cell=cell, software="fuzz")  # fmt: skip
    prov = m.SkillProvenance(source_cell=cell, skill=skill, version=1, software="fuzz",
                             taught_s=1.7e9, accepted_s=1.7e9, published_s=1.7e9,
                             lineage=(v1,), archive_bytes=len(raw),
                             content_sha256=hashlib.sha256(raw).hexdigest())  # fmt: skip
    return {**_doc(prov), **changes}


def release_request(cell: str, skill: str) -> m.LibraryPublishRequest:
    """A valid publish of ``skill`` of ``cell`` (the library stores it as a release)."""
    raw = lib.pack(release_files(skill))
    return m.LibraryPublishRequest.model_validate(
        {"provenance": provenance_doc(cell, skill, raw),
         "archive": base64.b64encode(raw).decode("ascii")})  # fmt: skip


def _publish_doc(
    cell: str, skill: str, raw: bytes, archive: str | None = None, **changes: Any
) -> dict[str, Any]:
    """A publish of the archive ``raw`` whose provenance matches it (size, SHA-256), changed."""
    text = base64.b64encode(raw).decode("ascii") if archive is None else archive
    return {"provenance": provenance_doc(cell, skill, raw, **changes), "archive": text}


def _zipped(members: dict[str, bytes] | list[tuple[str, bytes]]) -> bytes:
    """A zip of exactly these members (any names, duplicates included)."""
    buf = io.BytesIO()
    items = members.items() if isinstance(members, dict) else members
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        warnings.simplefilter("ignore")  # "Duplicate name": on purpose
        for name, data in items:
            info = zipfile.ZipInfo(name, date_time=lib.ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, data)
    return buf.getvalue()


def _npy_claiming(shape: tuple[int, ...], body: bytes, descr: str = "<f8") -> bytes:
    """An ``.npy`` whose header says ``shape`` and ``descr`` whatever ``body`` holds."""
    header = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (63 - (len(header) + 10) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + body


@functools.lru_cache(maxsize=4)
def _bad_releases(cell: str, skill: str) -> tuple[tuple[str, str, bytes], ...]:
    """(description, words the refusal names, the publish's JSON) of schema-valid publishes
    whose archive the library must refuse; each provenance matches its archive (size and
    SHA-256), so that the check reached is the archive's."""
    files = release_files(skill)
    index = json.loads(files["skill.json"])
    npz = files["v0001.npz"]

    def publish(desc: str, members: dict[str, bytes] | list[tuple[str, bytes]] | bytes,
                *words: str) -> tuple[str, str, bytes]:  # fmt: skip
        raw = members if isinstance(members, bytes) else _zipped(members)
        return desc, "|".join(words), _dumps(_publish_doc(cell, skill, raw))

    def with_index(**changes: Any) -> dict[str, bytes]:
        return {**files, "skill.json": json.dumps({**index, **changes}).encode()}

    eight = _traj()
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        z.writestr("skill.json", files["skill.json"])
        with z.open("v0001.npz", "w", force_zip64=True) as f:
            block = bytes(1 << 20)
            for _ in range((lib.MAX_UNPACKED_BYTES >> 20) + 8):
                f.write(block)
    inner_bomb = io.BytesIO()
    with zipfile.ZipFile(inner_bomb, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        z.writestr("traj/t.npy", b"")
        with z.open("traj/y.npy", "w", force_zip64=True) as f:
            block = bytes(1 << 20)
            for _ in range((lib.MAX_UNPACKED_BYTES >> 20) + 8):
                f.write(block)
    t_npy = io.BytesIO()
    np.save(t_npy, eight.t)
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    many = [("skill.json", files["skill.json"]), ("v0001.npz", npz)]
    many += [(f"demos/d{i:04d}.npz", b"") for i in range(1, lib.MAX_MEMBERS + 1)]
    return (
        publish("a zip without skill.json", {"v0001.npz": npz}, "skill.json"),
        publish("whose skill.json is a list", {**files, "skill.json": b"[1, 2, 3]"},
                "skill.json", "object"),
        publish("whose skill.json is not JSON", {**files, "skill.json": b"\xff\x00{"},
                "skill.json", "json"),
        publish("whose skill.json is nested 100000 deep",
                {**files, "skill.json": b"[" * 100_000 + b"]" * 100_000}, "skill.json"),
        publish("whose skill.json names another skill", with_index(name=f"{skill}-other"),
                "skill.json", "names"),
        publish("whose current version is not the published one", with_index(current=2),
                "current"),
        publish("whose current version is an object", with_index(current={}), "current"),
        publish("whose versions are not the lineage's", with_index(versions=[]), "versions"),
        publish("without the version file of L1", {"skill.json": files["skill.json"]},
                "v0001.npz", "missing"),
        publish("with a path-traversal member", {**files, "../../escape.npz": npz},
                "member", "../"),
        publish("with an absolute-path member", {**files, "/etc/cron.d/lap": b"x"},
                "member", "/etc"),
        publish("with a member twice", [*files.items(), ("v0001.npz", npz)], "twice"),
        publish(f"with {len(many)} members", many, "files"),
        publish(f"with {(lib.MAX_UNPACKED_BYTES >> 20) + 8} MiB of zeros (a zip bomb)",
                bomb.getvalue(), "unpacked"),
        publish("whose version file is not an npz", {**files, "v0001.npz": b"not a zip"},
                "v0001.npz", "npz"),
        publish("whose version file holds no trajectory",
                {**files, "v0001.npz": _npz({"x": np.zeros(3)})}, "v0001.npz", "traj"),
        publish("whose version file holds a pickled object",
                {**files, "v0001.npz": _zipped({"traj/t.npy": t_npy.getvalue(),
                                                "traj/y.npy": pickled.getvalue()})},
                "traj/y", "dtype"),
        publish("whose version file's header claims 10^12 samples",
                {**files, "v0001.npz": _zipped({"traj/t.npy": _npy_claiming((10**12,), b""),
                                                "traj/y.npy": b""})},
                "traj/t", "shape"),
        publish("whose version file is a zip bomb",
                {**files, "v0001.npz": inner_bomb.getvalue()}, "v0001.npz", "unpacked"),
    )  # fmt: skip


def _state(**changes: Any) -> m.RobotState:
    base: dict[str, Any] = {
        "seq": 1, "stamp_s": 1.7e9, "mode": m.RobotMode.POSITION, "q": _POSTURE,
        "dq": (0.0,) * 7, "tau": (0.0,) * 7, "ee_position": _HOME,
        "ee_orientation": (0.0, 0.0, 1.0, 0.0), "ee_velocity": (0.0, 0.0, 0.0),
        "external_force": (0.0, 0.0, 0.0), "sim_time_s": 10.0,
    }  # fmt: skip
    base.update(changes)
    return m.RobotState(**base)


def _line_msg() -> m.TrajectoryMsg:
    """A 2 s, 4 cm line over the plate, from where robot-sim rests (a teach path)."""
    t = np.linspace(0.0, 2.0, 101)
    s = 0.5 - 0.5 * np.cos(np.pi * t / 2.0)
    y = np.asarray(_HOME) + s[:, None] * np.array([0.0, 0.04, 0.0])
    return m.TrajectoryMsg.from_trajectory(Trajectory(t, y))


def _empty_zip() -> str:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w"):
        pass
    return base64.b64encode(buf.getvalue()).decode("ascii")


# ------------------------------------------------------------------ local verdict


def local_verdict(target: Target, data: bytes) -> tuple[bool, str | None, str]:
    """What the consumer's runtime decides before its handler: (valid, field, problem).

    Mirrors :mod:`lap_common.bus.runtime`: the size limit, the empty payload of
    ``allow_empty`` keys, then validation into ``target.model``.
    """
    if len(data) > target.max_bytes:
        return False, None, f"payload of {len(data)} bytes; the limit is {target.max_bytes}"
    if not data and target.allow_empty:
        data = b"{}"
    try:
        target.model.model_validate_json(data)
    except ValidationError as exc:
        text, path = m.describe_error(exc)
        return False, path, text
    return True, None, ""


# ------------------------------------------------------------------ payload families


def _payload_cases(target: Target, base: bytes, rng: random.Random) -> list[FuzzCase]:
    """Byte-level cases: noise, empty, scalars, truncation, encodings, nesting, size."""
    out: list[FuzzCase] = []

    def add(family: str, desc: str, make: Callable[[], bytes], expect: tuple[str, ...] = (),
            accept: str | None = None) -> None:  # fmt: skip
        out.append(FuzzCase(target.name, target.key, family, desc, make, expect, accept))

    parse = ("json", "payload", "invalid")
    for i in range(8):
        n = rng.choice((1, 2, 7, 64, 512, 4096, 65_000)) if i else 1
        n = min(n, target.max_bytes)
        data = rng.randbytes(n)
        if i % 3 == 2:  # printable noise, more JSON-looking
            data = bytes(rng.choice(b'{}[]":,0123456789.eE+-nultrfasNIy \n') for _ in range(n))
        add("random_bytes", f"{n} random bytes (#{i})", _const(data), parse)
    if target.allow_empty:
        add("empty", "empty payload", _const(b""), (),
            accept=f"an empty payload is a {target.model.__name__} with defaults (allow_empty; "
            "documented: `curl .../lap/<cell>/status/*`, a bare stop)")  # fmt: skip
    else:
        add("empty", "empty payload", _const(b""), parse)
    add("empty", "only whitespace", _const(b" \n\t "), parse)
    for label, data in (("null", b"null"), ("a number", b"1"), ("a string", b'"lap"'),
                        ("an array", b"[]"), ("true", b"true"), ("NaN token", b"NaN"),
                        ("an array of the message", b"[" + base + b"]")):  # fmt: skip
        add("json_scalar", f"JSON {label} instead of an object", _const(data), (*parse, "object"))
    cuts = sorted(
        {1, len(base) // 2, len(base) - 1, *(rng.randrange(1, len(base)) for _ in range(3))}
    )
    for c in cuts:
        add("truncated", f"valid message cut after {c} of {len(base)} bytes", _const(base[:c]),
            parse)  # fmt: skip
    add("non_utf8", "valid message with a \\xff byte in a string",
        _const(_spoil_string(base, b"\xff\xfe")), (*parse, "unicode", "utf"))  # fmt: skip
    add("non_utf8", "valid message with an overlong UTF-8 sequence",
        _const(_spoil_string(base, b"\xc0\xaf")), (*parse, "unicode", "utf"))  # fmt: skip
    add("non_utf8", "valid message in UTF-16", _const(base.decode().encode("utf-16")), parse)
    add(
        "non_utf8",
        "valid message after a UTF-8 byte-order mark",
        _const(b"\xef\xbb\xbf" + base),
        parse,
    )
    for depth in (1000, 100_000):
        add("deep_nesting", f"arrays nested {depth} deep", _const(b"[" * depth + b"]" * depth),
            (*parse, "recursion"))  # fmt: skip
    add("deep_nesting", "objects nested 100000 deep, never closed",
        _const(b'{"a":' * 100_000), (*parse, "recursion"))  # fmt: skip
    n_keys = max(10, min(100_000, (target.max_bytes - len(base)) // 16))
    add("huge_json", f"the message with {n_keys} extra keys",
        lambda: base[:-1] + b"".join(b',"x%d":0' % i for i in range(n_keys)) + b"}",
        ("extra", "x0"))  # fmt: skip
    n_items = max(10, min(200_000, (target.max_bytes - len(base)) // 4))
    add(
        "huge_json",
        f"the message with an extra {n_items}-element array",
        lambda: base[:-1] + b',"fuzz":[' + b",".join([b"0"] * n_items) + b"]}",
        ("fuzz", "extra"),
    )
    limit = target.max_bytes
    add(
        "oversized",
        f"a valid message padded to {limit + 1} bytes (limit {limit})",
        lambda: base + b" " * (limit + 1 - len(base)),
        ("oversized", "limit", "bytes"),
    )
    add(
        "oversized",
        f"{limit + 1} bytes of JSON string",
        lambda: b'"' + b"x" * (limit - 1) + b'"',
        ("oversized", "limit", "bytes"),
    )
    return out


def _spoil_string(base: bytes, junk: bytes) -> bytes:
    """Put ``junk`` inside the first string value of the JSON ``base``."""
    i = base.find(b'":"')
    if i < 0:
        i = base.find(b'"')
        return base[: i + 1] + junk + base[i + 1 :]
    return base[: i + 3] + junk + base[i + 3 :]


# ------------------------------------------------------------------ schema-driven mutations

_ABSENT = object()
_DELETE = object()


def _resolve(s: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in s:
        s = root["$defs"][s["$ref"].rsplit("/", 1)[1]]
    return s


def _main(s: dict[str, Any], root: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """The non-null branch of an optional field, and whether null is allowed."""
    s = _resolve(s, root)
    if "anyOf" not in s:
        return s, False
    branches = [_resolve(b, root) for b in s["anyOf"]]
    real = [b for b in branches if b.get("type") != "null"]
    nullable = len(real) < len(branches)
    if len(real) == 1:
        merged = dict(real[0])
        for k in ("title", "description"):
            if k in s:
                merged.setdefault(k, s[k])
        return merged, nullable
    return s, nullable


def _is_encoded(s: dict[str, Any]) -> bool:
    return set(s.get("properties", {})) == {"dtype", "shape", "data"}


FieldPath = tuple[str | int, ...]


def _walk(
    value: Any, schema: dict[str, Any], root: dict[str, Any], path: FieldPath = ()
) -> Iterator[tuple[FieldPath, dict[str, Any], bool, Any]]:
    """(path, schema, nullable, value) of every field of a JSON document; ``_ABSENT`` for
    optional properties the document leaves out."""
    s, nullable = _main(schema, root)
    yield path, s, nullable, value
    if value is _ABSENT or _is_encoded(s):
        return
    if s.get("type") == "object" and isinstance(value, dict):
        for name, sub in s.get("properties", {}).items():
            yield from _walk(value.get(name, _ABSENT), sub, root, (*path, name))
    elif s.get("type") == "array" and isinstance(value, list) and value:
        # homogeneous tuples and lists: the first element stands for all
        items = s.get("prefixItems") or [s.get("items", {})]
        yield from _walk(value[0], items[0], root, (*path, 0))


def _above(x: float, integer: bool) -> float | int:
    return int(x) + 1 if integer else x + max(abs(x) * 1e-6, 1e-6)


def _below(x: float, integer: bool) -> float | int:
    return int(x) - 1 if integer else x - max(abs(x) * 1e-6, 1e-6)


def _mutations(
    s: dict[str, Any], nullable: bool, value: Any, name: str | int
) -> list[tuple[str, str, Any]]:
    """(family, label, bad value) for one field (``name``: its last path element)."""
    t = s.get("type")
    out: list[tuple[str, str, Any]] = []
    if "const" in s and name == "schema_version":
        c = s["const"]
        return [("schema_version", "another version", 2), ("schema_version", "version 0", 0),
                ("schema_version", "as a string", str(c)), ("schema_version", "true", True),
                ("schema_version", "null", None), ("schema_version", "1.5", 1.5),
                ("schema_version", "-1", -1), ("schema_version", "1e308", 1e308)]  # fmt: skip
    if "const" in s or "enum" in s:
        v = value if isinstance(value, str) else s.get("const", (s.get("enum") or [""])[0])
        out += [("bad_enum", "unknown value", "fuzz-unknown"),
                ("bad_enum", "upper case", str(v).upper()),
                ("bad_enum", "with a trailing space", f"{v} "),
                ("bad_enum", "a number", 1)]  # fmt: skip
    elif t in ("number", "integer"):
        integer = t == "integer"
        out += [("non_finite", "NaN", math.nan), ("non_finite", "Infinity", math.inf),
                ("non_finite", "-Infinity", -math.inf),
                ("wrong_type", "a numeric string", "1"), ("wrong_type", "true", True),
                ("wrong_type", "an array", [0])]  # fmt: skip
        if integer:
            out.append(("wrong_type", "a fraction", 1.5))
        huge: float | int = 10**40 if integer else 1e308
        if "maximum" in s:
            out += [("out_of_range", "just above the maximum", _above(s["maximum"], integer)),
                    ("out_of_range", "absurdly large", huge)]  # fmt: skip
        if "exclusiveMaximum" in s:
            out += [("out_of_range", "at the exclusive maximum", s["exclusiveMaximum"]),
                    ("out_of_range", "absurdly large", huge)]  # fmt: skip
        if "minimum" in s:
            out += [("out_of_range", "just below the minimum", _below(s["minimum"], integer)),
                    ("out_of_range", "absurdly negative", -huge)]  # fmt: skip
        if "exclusiveMinimum" in s:
            out += [("out_of_range", "at the exclusive minimum", s["exclusiveMinimum"]),
                    ("out_of_range", "absurdly negative", -huge)]  # fmt: skip
    elif t == "string":
        out += [("wrong_type", "a number", 123), ("wrong_type", "an object", {})]
        if "pattern" in s:
            out += [
                ("bad_string", "empty", ""),
                ("bad_string", "a path", "../../etc/passwd"),
                ("bad_string", "a key-expression wildcard", "a/*"),
                ("bad_string", "with a space", "a b"),
                ("bad_string", "65 characters", "x" * 65),
            ]
        if "maxLength" in s:
            out.append(("bad_string", "one character too long", "x" * (s["maxLength"] + 1)))
    elif t == "boolean":
        out += [("wrong_type", "a string", "true"), ("wrong_type", "a number", 1)]
    elif t == "array":
        out += [("wrong_type", "a string", "[0, 0, 0]"), ("wrong_type", "an object", {})]
        if isinstance(value, list) and "prefixItems" in s:
            out += [("wrong_length", "one element short", value[:-1]),
                    ("wrong_length", "one element too many", [*value, value[-1]]),
                    ("wrong_length", "empty", [])]  # fmt: skip
        if "maxItems" in s and "prefixItems" not in s:
            out.append(("wrong_length", "too many elements", [0] * (s["maxItems"] + 1)))
    elif t == "object":
        out += [("wrong_type", "an array", []), ("wrong_type", "a string", "{}")]
        if isinstance(value, dict) and s.get("additionalProperties") is False:
            out.append(("extra_field", "an unknown field inside", {**value, "fuzz_extra": 1}))
    if not nullable and value is not _ABSENT:
        out.append(("wrong_type", "null", None))
    return out


def _set(doc: Any, path: FieldPath, value: Any) -> Any:
    out = copy.deepcopy(doc)
    if not path:
        return value
    cur = out
    for p in path[:-1]:
        cur = cur[p]
    if value is _DELETE:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return out


def _dotted(path: FieldPath) -> str:
    return ".".join(str(p) for p in path) or "(message)"


def _encoded_mutations(value: Any) -> list[tuple[str, str, Any]]:
    """Bad encoded arrays (``{"dtype", "shape", "data"}``)."""
    if not isinstance(value, dict):
        return []
    data = str(value.get("data", ""))
    shape = list(value.get("shape", []))
    raw = base64.b64decode(data) if data else b""
    return [
        ("bad_array", "another dtype", {**value, "dtype": "<f4"}),
        ("bad_array", "a dtype that is not one", {**value, "dtype": "object"}),
        ("bad_array", "data that is not base64", {**value, "data": "!!" + data[2:]}),
        ("bad_array", "data one element short",
         {**value, "data": base64.b64encode(raw[:-8]).decode()}),
        ("bad_array", "a negative shape", {**value, "shape": [-1, *shape[1:]]}),
        ("bad_array", "a shape of 5 dimensions", {**value, "shape": [*shape, 1, 1, 1, 1][:5]}),
        ("bad_array", "a shape of 10^18 elements", {**value, "shape": [10**18, *shape[1:]]}),
        ("bad_array", "no data", {k: v for k, v in value.items() if k != "data"}),
    ]  # fmt: skip


def _schema_cases(target: Target, msg: BaseModel, schema_valid: list[str]) -> list[FuzzCase]:
    """One field of ``msg`` changed at a time, as its JSON Schema says it must not be."""
    doc = _doc(msg)
    root = type(msg).model_json_schema()
    sub = type(msg).__name__
    out: list[FuzzCase] = []

    def add(family: str, desc: str, new: Any) -> None:
        data = _dumps(new)
        valid, path, text = local_verdict(target, data)
        label = f"{sub}: {desc}"
        if valid:
            schema_valid.append(label)
            return
        expect = (path,) if path else ("json",) if "json" in text.lower() else ()
        out.append(FuzzCase(target.name, target.key, family, label, _const(data), expect))

    add("extra_field", "an unknown field", {**doc, "fuzz_extra": 1})
    add("extra_field", "an unknown field named like a prototype", {**doc, "__proto__": {}})
    for path, s, nullable, value in _walk(doc, root, root):
        if not path:
            continue
        where = _dotted(path)
        if _is_encoded(s):
            for family, label, bad in _encoded_mutations(value):
                add(family, f"{where}: {label}", _set(doc, path, bad))
            continue
        for family, label, bad in _mutations(s, nullable, value, path[-1]):
            if value is _ABSENT and family == "extra_field":
                continue
            add(family, f"{where}: {label} ({_short(bad)})", _set(doc, path, bad))
    for path, s, _, value in _walk(doc, root, root):
        if not isinstance(value, dict) or s.get("type") != "object" or _is_encoded(s):
            continue
        for req in s.get("required", ()):
            if req in value:
                add("missing_field", f"{_dotted((*path, req))}: missing",
                    _set(doc, (*path, req), _DELETE))  # fmt: skip
    return out


def _short(v: Any) -> str:
    text = json.dumps(v, allow_nan=True) if not isinstance(v, float) else repr(v)
    return text if len(text) <= 24 else text[:21] + "..."


# ------------------------------------------------------------------ trajectories

#: Where a trajectory sits in a key's message (target name, or learning sub-command), and
#: whether the robot's own checks (workspace, joint limits and speeds) apply to it.
_TRAJECTORY_FIELDS: dict[str, tuple[str, bool]] = {
    keys.ROBOT_EXECUTE: ("trajectory", True),
    keys.OPERATOR_SCRIPT: ("path", True),
    "learn": ("demonstration", False),
    "adapt": ("correction", False),
    "robot/execution/<id>": ("executed", False),
}


def _trajectory_variants(
    base: Trajectory, robot: bool
) -> list[tuple[str, Callable[[], dict[str, Any]], tuple[str, ...]]]:
    """(description, builder of the trajectory JSON, words the error should contain)."""
    t, y = base.t, base.y
    n = t.size
    v: list[tuple[str, Callable[[], dict[str, Any]], tuple[str, ...]]] = []

    def put(desc: str, fn: Callable[[], dict[str, Any]], *words: str) -> None:
        v.append((desc, fn, words))

    def with_t(k: int, value: float) -> dict[str, Any]:
        tt = t.copy()
        tt[k] = value
        return _traj_doc(tt, y)

    def with_y(k: int, value: float) -> dict[str, Any]:
        yy = y.copy()
        yy[k, 0] = value
        return _traj_doc(t, yy)

    put("t[5] is NaN", lambda: with_t(5, math.nan), "finite", "nan")
    put("t[-1] is +inf", lambda: with_t(n - 1, math.inf), "finite", "inf")
    put("y[7, 0] is NaN", lambda: with_y(7, math.nan), "finite", "nan")
    put("y[3, 0] is -inf", lambda: with_y(3, -math.inf), "finite", "inf")
    put("time repeats a sample", lambda: with_t(10, float(t[9])), "increas")
    put("time runs backwards", lambda: _traj_doc(t[::-1].copy(), y), "increas", "start")
    put("time starts at -1 s", lambda: _traj_doc(t - 1.0, y), "start", "time")
    put("time starts at 5 s", lambda: _traj_doc(t + 5.0, y), "start", "time")
    put("y has one row fewer than t", lambda: _traj_doc(t, y[:-1]), "shape", "positions")
    put("t is 2-D", lambda: _traj_doc(t[:, None], y), "dimension", "shape")
    put("y is 1-D", lambda: _traj_doc(t, y[:, 0].copy()), "shape", "positions", "dimension")
    put("y is 3-D", lambda: _traj_doc(t, y[:, :, None]), "shape", "positions", "dimension")
    put(
        "impedance flags one short",
        lambda: _traj_doc(t, y, np.zeros(n - 1, dtype=np.uint8)),
        "impedance",
        "shape",
    )
    put("impedance flag of 2", lambda: _traj_doc(t, y, np.full(n, 2, dtype=np.uint8)),
        "impedance", "boolean")  # fmt: skip
    put("10 samples", lambda: _traj_doc(t[:10], y[:10]), "samples")
    put("no samples", lambda: _traj_doc(t[:0], y[:0]), "samples")
    put("10^6 samples (1000 s at 1 kHz)", _million, "samples", "limit", "most")
    put("lasts 10^5 s", lambda: _traj_doc(t * (1e5 / t[-1]), y), "duration", "long", "s")
    put("1e308 m away", lambda: with_y(20, 1e308), "position", "workspace", "m")
    put("1000 m away", lambda: _traj_doc(t, y + 1000.0), "position", "workspace", "m")
    put("one point 5 m away", lambda: with_y(30, 5.0), "workspace", "reach", "base")
    put("2 position columns", lambda: _traj_doc(t, y[:, :2].copy()), "3", "column", "dim")
    put("7 position columns", lambda: _traj_doc(t, np.hstack([y, y, y[:, :1]])), "3", "column",
        "dim")  # fmt: skip
    put("lasts 10 ms", lambda: _traj_doc(t * (0.01 / t[-1]), y), "short", "least")
    put("samples 1e-300 s apart", lambda: _traj_doc(t * (1e-300 / t[1]), y), "short", "least")
    if robot:
        put("dips 0.5 m below the table", lambda: _traj_doc(t, y - [0.0, 0.0, 0.5]),
            "workspace")  # fmt: skip
        put("passes through the robot's base", _through_base, "workspace")
        put("the eight in 0.5 s (too fast)", lambda: _traj_doc(t * (0.5 / t[-1]), y),
            "would move", "limit")  # fmt: skip
        put("a 2 cm wiggle at 100 Hz between the 50 Hz samples", _wiggle, "would move", "limit")
    return v


def _million() -> dict[str, Any]:
    n = 1_000_000
    t = np.arange(n) / 1000.0
    th = 2 * np.pi * t / t[-1]
    y = np.column_stack([0.55 + 0.05 * np.sin(th), 0.05 * np.cos(th), np.full(n, 0.12)])
    return _traj_doc(t, y)


def _through_base() -> dict[str, Any]:
    """From the plate to behind the robot, straight through its base column."""
    t = np.linspace(0.0, 20.0, 1001)
    x = 0.55 - 1.1 * (0.5 - 0.5 * np.cos(np.pi * t / 20.0))
    y = np.column_stack([x, np.zeros_like(x), np.full_like(x, 0.15)])
    return _traj_doc(t, y)


def _wiggle() -> dict[str, Any]:
    """A slow line with a 2 cm, 100 Hz zig-zag sampled at 1 kHz: 50 Hz samples miss it."""
    t = np.arange(0, 10001) / 1000.0
    x = 0.55 + 0.01 * np.sign(np.sin(2 * np.pi * 100.0 * t + 0.1))
    y = np.column_stack([x, 0.04 * t / 10.0, np.full_like(t, 0.12)])
    return _traj_doc(t, y)


def _trajectory_cases(target: Target, msg: BaseModel, sub: str) -> list[FuzzCase]:
    spec = _TRAJECTORY_FIELDS.get(sub or target.name)
    if spec is None:
        return []
    fld, robot = spec
    doc = _doc(msg)
    out: list[FuzzCase] = []
    for desc, build, words in _trajectory_variants(_traj(), robot):

        def make(build: Callable[[], dict[str, Any]] = build) -> bytes:
            return _dumps(_set(doc, (fld,), build()))

        if target.kind == "pubsub" and local_verdict(target, make())[0]:
            continue  # a stream's consumer checks the schema only: skip what it allows
        label = f"{type(msg).__name__}.{fld}: {desc}"
        out.append(FuzzCase(target.name, target.key, "trajectory", label, make, (fld, *words)))
    return out


# ------------------------------------------------------------------ semantic / forged


def _semantic_cases(target: Target, tag: str) -> list[FuzzCase]:
    """Schema-valid inputs the service must refuse by its own checks."""
    n = target.name
    none = f"{tag}-none"
    out: list[FuzzCase] = []

    def add(desc: str, msg: BaseModel | dict[str, Any] | bytes, *expect: str,
            family: str = "semantic", accept: str | None = None) -> None:  # fmt: skip
        data = msg if isinstance(msg, bytes) else _dumps(msg) if isinstance(msg, dict) else \
            m.encode(msg)  # fmt: skip
        out.append(FuzzCase(n, target.key, family, desc, _const(data), expect, accept))

    def lc(req: BaseModel) -> bytes:
        return m.encode(req)  # a sub-command's JSON is the LearningCommand's

    def forged(msg: BaseModel, **changes: Any) -> dict[str, Any]:
        return {**_doc(msg), **changes}

    if n == keys.ROBOT_MODE:
        stiff = {"translational": [300.0] * 3, "rotational": [30.0] * 3}
        add("stiffness in position mode", {"mode": "position", "stiffness": stiff}, "stiffness")
        add(
            "zero translational stiffness",
            {
                "mode": "impedance",
                "stiffness": {"translational": [0.0] * 3, "rotational": [30.0] * 3},
            },
            "stiffness",
        )
        add(
            "1e6 N/m translational stiffness",
            {
                "mode": "impedance",
                "stiffness": {"translational": [1e6] * 3, "rotational": [30.0] * 3},
            },
            "stiffness",
        )
        add("1e308 N·m/rad rotational stiffness",
            {"mode": "impedance", "stiffness": {"translational": [300.0] * 3,
                                                "rotational": [1e308] * 3}},
            "stiffness", "rotational")  # fmt: skip
    elif n == keys.ROBOT_EXECUTE:
        tm = _traj_msg()
        add("the eight at 10x (too fast for the joints)",
            m.ExecuteRequest(execution_id=f"{tag}-fast", trajectory=tm, speed_scale=10.0,
                             owner=FUZZ_OWNER),
            "would move", "limit")  # fmt: skip
        add("the eight slowed 10^6x (lasts 4 months)",
            {**_doc(m.ExecuteRequest(execution_id=f"{tag}-slow", trajectory=tm, owner=FUZZ_OWNER)),
             "speed_scale": 1e-5}, "speed", "long", "duration")  # fmt: skip
    elif n == keys.ROBOT_RECORD:
        add("stop while not recording", m.RecordRequest(action="stop"), "recording")
    elif n == keys.OPERATOR_SCRIPT:
        add("a teach script without a path", {"script_id": "x", "kind": "teach"}, "path")
        add("a correct script without a path", {"script_id": "x", "kind": "correct"}, "path")
        line = _line_msg().trajectory
        for desc, offset in (("5 m away", (5.0, 0.0, 0.0)),
                             ("behind the robot (the approach crosses its base)",
                              (-1.05, 0.0, 0.02))):  # fmt: skip
            far = m.TrajectoryMsg.from_trajectory(Trajectory(line.t, line.y + np.array(offset)))
            add(f"place the tool {desc}",
                m.OperatorScript(script_id=f"{tag}-place", kind="place", path=far),
                "path", "workspace")  # fmt: skip
    elif n == keys.LEARNING_COMMAND:
        tm = _traj_msg()
        add("adapt an unknown skill", lc(m.AdaptRequest(skill=none, correction=tm)), "skill")
        add("get an unknown skill", lc(m.GetSkillRequest(skill=none)), "skill")
        add("get version 10^6 of an unknown skill",
            lc(m.GetSkillRequest(skill=none, version=10**6)), "skill")  # fmt: skip
        add("run an unknown skill", lc(m.RunRequest(skill=none)), "skill")
        add("impedance while idle", lc(m.ActionRequest(command="impedance")), "impedance")
        add("position while idle", lc(m.ActionRequest(command="position")), "position")
        add("stop-record while idle", lc(m.ActionRequest(command="stop-record")), "stop-record")
        add("accept an unknown skill", lc(m.ActionRequest(command="accept", skill=none)), "skill")
        add("undo an unknown skill", lc(m.ActionRequest(command="undo", skill=none)), "skill")
        add("configure an unknown skill", lc(m.ConfigureRequest(skill=none)), "skill")
        add("delete an unknown skill", lc(m.DeleteSkillRequest(skill=none)), "skill")
        add("export an unknown skill", lc(m.ExportSkillRequest(skill=none)), "skill")
        add(
            "learn with 10^4 kernels from a 20 000-sample demonstration (a 10^4 x 10^4 system)",
            {
                "command": "learn",
                "skill": f"{tag}-kernels",
                "n_kernels": 10_000,
                "demonstration": _doc(_traj_msg(20.0, 1000.0)),
            },
            "n_kernels",
            "kernels",
        )
        for desc, archive in _archives():
            add(
                f"import {desc}",
                {"command": "import", "archive": archive, "skill": f"{tag}-import"},
                "archive",
            )
    elif n == keys.PRODUCTION_COMMAND:
        add("run an unknown skill", m.ProductionCommand(skill=none), "skill")
        add(
            "run an unknown skill at 10x with margin 1",
            m.ProductionCommand(skill=none, speed=10.0, margin=1.0),
            "skill",
        )
    elif n == keys.ROBOT_STATE:
        f, st = "forged", _state()
        add("q1 at 10 rad (beyond its ±170°)", forged(st, q=[10.0, *_POSTURE[1:]]), family=f)
        add("every joint at 1e300 rad", forged(st, q=[1e300] * 7), family=f)
        add("the tool 50 m from the base", forged(st, ee_position=[50.0, 0.0, 0.1]), family=f)
        add("the tool at 1e300 m", forged(st, ee_position=[1e300, 0.0, 0.1]), family=f)
        add("joint speeds of 1e300 rad/s", forged(st, dq=[1e300] * 7), family=f)
        add("torques of 1e300 N·m", forged(st, tau=[1e300] * 7), family=f)
        add("a zero quaternion", forged(st, ee_orientation=[0.0] * 4), family=f)
        add("a stamp of 1e300 s", forged(st, stamp_s=1e300), family=f)
        add("a negative stamp", forged(st, stamp_s=-1.0), family=f)
        add("robot time of 1e300 s", forged(st, sim_time_s=1e300), family=f)
    elif n == keys.OPERATOR_WRENCH:
        f = "forged"
        w = m.OperatorWrench(seq=2, stamp_s=1.7e9, force=(0.0, 0.0, 0.0))
        add("a 10^5 N push", forged(w, force=[1e5, 0.0, 0.0]), family=f)
        add("a 1e300 N push", forged(w, force=[0.0, 1e300, 0.0]), family=f)
        add("a 1e300 N·m twist", forged(w, torque=[0.0, 0.0, 1e300]), family=f)
        add("a negative stamp", forged(w, stamp_s=-1.0), family=f)
    elif n == "audio/<source>":
        f = "forged"
        src = keys.last_chunk(target.key)
        pcm = m.Int16Array.encode(np.zeros(320, dtype=np.int16))
        add("a chunk naming another source than its key",
            m.AudioChunk(source=f"{src}-other", seq=1, stamp_s=1.7e9, sample_rate_hz=16000,
                         pcm=pcm), family=f)  # fmt: skip
        add("8 kHz audio (below the model's 16 kHz)",
            m.AudioChunk(source=src, seq=2, stamp_s=1.7e9, sample_rate_hz=8000, pcm=pcm),
            family=f)  # fmt: skip
        add("192 kHz audio",
            m.AudioChunk(source=src, seq=3, stamp_s=1.7e9, sample_rate_hz=192_000, pcm=pcm),
            family=f)  # fmt: skip
        add("stereo audio",
            m.AudioChunk(source=src, seq=4, stamp_s=1.7e9, sample_rate_hz=16000, channels=2,
                         pcm=pcm), family=f)  # fmt: skip
    elif n == "robot/execution/<id>":
        add("the result of an execution nobody runs",
            m.ExecutionResult(execution_id=keys.last_chunk(target.key), status="stopped"),
            family="forged",
            accept="results of executions the learning service did not start are ignored "
            "(no effect); who may publish results is access control's concern")  # fmt: skip
    return out + _library_cases(target, tag)


#: Why the library stores a release whose trajectory a robot cannot run (documented in
#: lap_common.bus.library and the module docstring).
UNRUNNABLE_REASON = (
    "the library runs no robot: a release's trajectories are checked as trajectories "
    "(finite, increasing time, within ±100 m, x y z), a robot's reach, workspace and "
    "shortest motion by the cell that fetches it, against its own robot, which refuses it "
    "naming why (tests/library, tests/reliability/test_fuzz.py)"
)
#: The trajectory variants a robot's own checks refuse, not a trajectory message's (the
#: library stores them: :data:`UNRUNNABLE_REASON`): beyond the robot's reach, below its
#: table, through its base, shorter than its shortest motion
#: (:data:`lap_common.robot.checks.MIN_DURATION_S`). Speeds are left out: production
#: scales a skill's timing to the robot's limits, so a fast release is a valid one.
ROBOT_ONLY_VARIANTS = ("one point 5 m away", "dips 0.5 m below the table",
                       "passes through the robot's base", "lasts 10 ms",
                       "samples 1e-300 s apart")  # fmt: skip
_SPEED_VARIANTS = ("the eight in 0.5 s (too fast)",
                   "a 2 cm wiggle at 100 Hz between the 50 Hz samples")  # fmt: skip


def _dec(enc: dict[str, Any]) -> np.ndarray[Any, Any]:
    raw = base64.b64decode(enc["data"])
    return np.frombuffer(raw, dtype=np.dtype(enc["dtype"])).reshape(enc["shape"])


def _library_cases(target: Target, tag: str) -> list[FuzzCase]:
    """The library's own checks: a release that is not what its key and provenance say, an
    archive that is no skill store's, a version whose trajectory is none; unknown skills."""
    n = target.name
    out: list[FuzzCase] = []

    def add(desc: str, data: bytes | dict[str, Any], *expect: str, key: str | None = None,
            family: str = "semantic", accept: str | None = None) -> None:  # fmt: skip
        raw = data if isinstance(data, bytes) else _dumps(data)
        out.append(FuzzCase(n, key or target.key, family, desc, _const(raw), expect, accept))

    if n == "publish/<cell>/<skill>":
        cell, skill = target.key.split("/")[-2:]
        raw = lib.pack(release_files(skill))
        good = _publish_doc(cell, skill, raw)
        prov = good["provenance"]
        v1 = prov["lineage"][0]
        f = "forged"
        add(
            "a release of this cell published under another cell's key",
            good,
            "source_cell",
            key=keys.library_publish(f"{cell}-other", skill),
            family=f,
        )
        add(
            "a release published under another skill's key",
            good,
            "provenance.skill",
            key=keys.library_publish(cell, f"{skill}-other"),
            family=f,
        )
        add(
            "a release under the cell 'library' (no cell's name)",
            _publish_doc("library", skill, raw),
            "cell name",
            key=keys.library_publish("library", skill),
            family=f,
        )
        add(
            "a release under the key chunks '..'",
            good,
            "cell and skill",
            key="publish/../..",
            family=f,
        )
        add("archive_bytes one byte off", _publish_doc(cell, skill, raw,
            archive_bytes=len(raw) + 1), "archive_bytes", family=f)  # fmt: skip
        add("the SHA-256 of other content", _publish_doc(cell, skill, raw,
            content_sha256=hashlib.sha256(b"other").hexdigest()), "sha-256", family=f)  # fmt: skip
        altered = bytearray(raw)
        altered[len(altered) // 2] ^= 0xFF
        add(
            "an archive altered on the way (one byte)",
            {**good, "archive": base64.b64encode(bytes(altered)).decode()},
            "sha-256",
            family=f,
        )
        add("a published version that is not accepted", _publish_doc(cell, skill, raw,
            lineage=[{**v1, "accepted": False}]), "not accepted", family=f)  # fmt: skip
        add("a lineage that starts at an adapted version", _publish_doc(cell, skill, raw,
            lineage=[{**v1, "parent": 3}]), "lineage", family=f)  # fmt: skip
        add("a lineage whose L2 is not adapted from L1", _publish_doc(cell, skill, raw,
            version=2, lineage=[v1, {**v1, "version": 2, "parent": None}]), "lineage",
            family=f)  # fmt: skip
        add("a lineage that ends before the published version", _publish_doc(cell, skill, raw,
            version=2), "lineage", family=f)  # fmt: skip
        add("an archive that is not base64", _publish_doc(cell, skill, raw,
            archive="not base64 at all!"), "archive", "base64", family=f)  # fmt: skip
        add(
            "an archive that is not a zip",
            _publish_doc(cell, skill, b"hello world"),
            "zip",
            family=f,
        )
        for desc, words, data in _bad_releases(cell, skill):
            add(f"an archive {desc}", data, *words.split("|"), family=f)
        # a version whose trajectory is no trajectory, or one a robot cannot run
        for desc, build, _words in _trajectory_variants(_traj(), robot=True):
            if desc in _SPEED_VARIANTS or "impedance" in desc or desc.startswith("10^6"):
                continue  # no impedance in a version file; 10^6 samples: beyond 32 MiB
            doc = build()
            t, y = _dec(doc["t"]), _dec(doc["y"])
            if desc in ROBOT_ONLY_VARIANTS:  # one skill each: a second pass adds nothing
                name = f"{tag}-unrunnable-{ROBOT_ONLY_VARIANTS.index(desc) + 1}"
                raw_bad = lib.pack(release_files(name, t, y))
                add(f"L1's trajectory: {desc} (a robot cannot run it)",
                    _publish_doc(cell, name, raw_bad), key=keys.library_publish(cell, name),
                    family="trajectory", accept=UNRUNNABLE_REASON)  # fmt: skip
                continue
            raw_bad = lib.pack(release_files(skill, t, y))
            add(
                f"L1's trajectory: {desc}",
                _publish_doc(cell, skill, raw_bad),
                "v0001.npz",
                family="trajectory",
            )
    elif n == "skills/<source>/<skill>":
        cell, skill = target.key.split("/")[-2:]
        add("the latest release of a skill nobody published", {}, "skill")
        add("release 10^6 of a skill nobody published", {"release": 10**6}, "skill")
        add(
            "a skill of a cell that published none",
            {},
            "cell",
            key=keys.library_skill(f"{cell}-none", skill),
        )
        add(
            "a skill of the cell 'library' (no cell's name)",
            {},
            "cell name",
            key=keys.library_skill("library", skill),
        )
        add("the key chunks '..'", {}, "cell and skill", key="skills/../..")
    return out


@functools.lru_cache(maxsize=1)
def _archives() -> tuple[tuple[str, str], ...]:
    """Skill archives ``import`` must refuse, base64."""

    def zipped(members: dict[str, bytes]) -> str:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for name, data in members.items():
                z.writestr(name, data)
        return base64.b64encode(buf.getvalue()).decode("ascii")

    index = {"format": 1, "name": "x", "created_s": 1.7e9, "splice": "smooth",
             "n_kernels": None, "current": 1, "redo": [], "demos": [],
             "versions": [{"version": 1, "created_s": 1.7e9, "demonstration": "d0001",
                           "duration_s": 1.0}]}  # fmt: skip
    good_index = json.dumps(index).encode()
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        z.writestr("skill.json", good_index)
        with z.open("v0001.npz", "w", force_zip64=True) as f:
            block = bytes(1 << 20)
            for _ in range(300):  # 300 MiB of zeros, 0.3 MB compressed
                f.write(block)
    return (
        ("of text that is not base64", "not base64 at all!"),
        ("of base64 that is not a zip", base64.b64encode(b"hello world").decode()),
        ("of a zip without skill.json", zipped({"readme.txt": b"hi"})),
        ("whose skill.json is a list", zipped({"skill.json": b"[1, 2, 3]"})),
        ("whose skill.json is not JSON", zipped({"skill.json": b"\xff\x00{"})),
        ("whose skill.json has current as an object",
         zipped({"skill.json": json.dumps({**index, "current": {}}).encode()})),
        ("whose current version is not in it",
         zipped({"skill.json": json.dumps({**index, "current": 7}).encode()})),
        ("with a path-traversal member",
         zipped({"skill.json": good_index, "../../escape.npz": b"x"})),
        ("whose version file is not an npz", zipped({"skill.json": good_index,
                                                     "v0001.npz": b"not a zip"})),
        ("with 300 MiB of zeros in 0.3 MB (a zip bomb)",
         base64.b64encode(bomb.getvalue()).decode("ascii")),
    )  # fmt: skip


# ------------------------------------------------------------------ all of a key's cases


@dataclass
class CaseSet:
    """The cases of one target, and the schema mutations left out because they are valid."""

    target: Target
    cases: list[FuzzCase]
    schema_valid: list[str]


#: Families built for one key's own checks; a sample (``per_key``) always keeps them all.
CORE_FAMILIES: tuple[str, ...] = ("trajectory", "semantic", "forged")


def cases_for(
    target: Target,
    *,
    seed: int = 0,
    per_key: int | None = None,
    tag: str = "fuzz",
    core: bool = True,
) -> CaseSet:
    """The cases of ``target`` for ``seed``: all of them, or a sample.

    With ``per_key``, ``per_key`` of the generic cases (payload and schema families) are
    taken round-robin over their families (each family shuffled by the seed), so that
    even a small sample covers every family; the :data:`CORE_FAMILIES` cases are added
    whole unless ``core`` is False (then they count in ``per_key`` like the others).
    """
    rng = random.Random(f"{seed}:{target.key}")
    examples = _examples(target, tag)
    schema_valid: list[str] = []
    cases = _payload_cases(target, m.encode(examples[0]), rng)
    for msg in examples:
        cases += _schema_cases(target, msg, schema_valid)
        sub = str(getattr(msg, "command", "")) if target.name == keys.LEARNING_COMMAND else ""
        cases += _trajectory_cases(target, msg, sub)
    cases += _semantic_cases(target, tag)
    if per_key is not None:
        kept = [c for c in cases if core and c.family in CORE_FAMILIES]
        rest = [c for c in cases if not (core and c.family in CORE_FAMILIES)]
        cases = _round_robin(rest, per_key, rng) + kept
    return CaseSet(target, cases, schema_valid)


def _round_robin(cases: list[FuzzCase], n: int, rng: random.Random) -> list[FuzzCase]:
    by_family: dict[str, list[FuzzCase]] = {}
    for c in cases:
        by_family.setdefault(c.family, []).append(c)
    for fam, items in by_family.items():
        if fam not in (*CORE_FAMILIES, "oversized", "empty"):
            rng.shuffle(items)  # generic families: a different sample per seed
    order = [f for f in FAMILIES if f in by_family]
    out: list[FuzzCase] = []
    i = 0
    while len(out) < min(n, len(cases)):
        for fam in order:
            if i < len(by_family[fam]) and len(out) < n:
                out.append(by_family[fam][i])
        i += 1
    return out


# ================================================================== runner


@dataclass
class CaseResult:
    """What happened to one case.

    outcome, for a query: ``error`` (an ErrorReply), ``accepted`` (an ok reply),
    ``silent`` (no reply), ``bad_error`` (an error payload that is no ErrorReply); for a
    stream, per consumer (``consumers``) and overall: ``rejected``, ``accepted``,
    ``error`` (the handler raised), ``dropped`` (the queue was full), ``unobserved``
    (the counters did not move), ``unconsumed`` (no service subscribes).
    named : the error names the problem (a word of ``FuzzCase.expect`` in its field or
    message); justified : why accepting it is right, for a documented acceptance.
    """

    family: str
    description: str
    size: int
    outcome: str
    elapsed_ms: float
    code: str | None = None
    field: str | None = None
    message: str = ""
    named: bool = False
    justified: str | None = None
    consumers: dict[str, str] = _field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v not in (None, "", {})}


@dataclass
class KeyReport:
    """Every case of one key."""

    key: str
    concrete_key: str
    kind: str
    consumers: tuple[str, ...]
    results: list[CaseResult] = _field(default_factory=list)
    schema_valid: list[str] = _field(default_factory=list)
    #: consumers whose pid changed, or who stopped answering, during this key's cases
    crashed: list[str] = _field(default_factory=list)
    rss_after: dict[str, int | None] = _field(default_factory=dict)
    seconds: float = 0.0

    def count(self, *outcomes: str) -> int:
        return sum(1 for r in self.results if r.outcome in outcomes)

    @property
    def cases(self) -> int:
        return len(self.results)

    @property
    def accepted(self) -> list[CaseResult]:
        """Cases accepted without a documented reason: bad input taken for good."""
        return [r for r in self.results if r.outcome == "accepted" and r.justified is None]

    @property
    def justified(self) -> list[CaseResult]:
        return [r for r in self.results if r.outcome == "accepted" and r.justified is not None]

    @property
    def unnamed(self) -> list[CaseResult]:
        """Error replies that do not name the problem (or say ``internal``)."""
        return [r for r in self.results if r.outcome == "error" and self.kind == "query"
                and (not r.named or r.code == m.ErrorCode.INTERNAL.value)]  # fmt: skip

    @property
    def failures(self) -> list[CaseResult]:
        """Cases that went wrong: accepted, silent, unobserved, malformed or unnamed errors."""
        bad = {"silent", "bad_error", "unobserved", "dropped"}
        if self.kind == "pubsub":
            bad.add("error")
        return [*self.accepted, *[r for r in self.results if r.outcome in bad], *self.unnamed]

    def summary(self) -> dict[str, Any]:
        families: dict[str, int] = {}
        for r in self.results:
            families[r.family] = families.get(r.family, 0) + 1
        return {
            "key": self.key, "concrete_key": self.concrete_key, "kind": self.kind,
            "consumers": list(self.consumers), "cases": self.cases,
            "errors": self.count("error") if self.kind == "query" else 0,
            "rejected": self.count("rejected"), "accepted": len(self.accepted),
            "justified": len(self.justified), "silent": self.count("silent", "unobserved"),
            "unnamed": len(self.unnamed), "crashes": len(self.crashed),
            "crashed": self.crashed, "schema_valid": len(self.schema_valid),
            "seconds": round(self.seconds, 2), "families": families,
            "rss_after_mib": {k: None if v is None else round(v / 2**20, 1)
                              for k, v in self.rss_after.items()},
        }  # fmt: skip


@dataclass
class ServiceHealth:
    """One service before and after the fuzzing: same process, alive, its memory."""

    name: str
    pid_before: int | None
    pid_after: int | None
    rss_before: int | None
    rss_after: int | None
    peak_rss_before: int | None
    peak_rss_after: int | None
    #: pids seen during the run other than pid_before (restarts after crashes)
    restarts: list[int] = _field(default_factory=list)

    @property
    def crashed(self) -> bool:
        return bool(self.restarts) or self.pid_after is None or self.pid_after != self.pid_before

    @property
    def rss_growth_bytes(self) -> int | None:
        if self.rss_before is None or self.rss_after is None:
            return None
        return self.rss_after - self.rss_before

    @property
    def new_high_bytes(self) -> int | None:
        """How far the resident memory rose above its earlier high-water mark (0 when it
        stayed within memory the process had held before: the allocators keep freed
        memory, so RSS moves within that range with the load, which is not growth)."""
        if self.rss_after is None or self.peak_rss_before is None or self.peak_rss_after is None:
            return None
        return max(self.peak_rss_after, self.rss_after) - self.peak_rss_before

    @property
    def retained_bytes(self) -> int | None:
        """What a pass kept: the smaller of :attr:`rss_growth_bytes` and
        :attr:`new_high_bytes`. A leak raises both (the settled memory, and with it every
        later peak); each of the two moves without one alone: the settled memory within
        the high-water mark (the allocators), a peak with the one largest payload's
        transient (a 43 MB trajectory takes ~90 MB while it is decoded and refused, more
        or less with what else runs at the time)."""
        g, h = self.rss_growth_bytes, self.new_high_bytes
        return None if g is None or h is None else min(g, h)

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "crashed": self.crashed,
                "rss_growth_bytes": self.rss_growth_bytes,
                "new_high_bytes": self.new_high_bytes,
                "retained_bytes": self.retained_bytes}  # fmt: skip


@dataclass
class FuzzReport:
    """The outcome of :func:`run_fuzz`; :meth:`as_dict` is JSON-able."""

    seed: int
    per_key: int | None
    keys: list[KeyReport]
    services: list[ServiceHealth]
    seconds: float

    @property
    def cases(self) -> int:
        return sum(k.cases for k in self.keys)

    @property
    def crashes(self) -> int:
        return sum(1 for s in self.services if s.crashed)

    def failures(self) -> list[tuple[str, CaseResult]]:
        return [(k.key, r) for k in self.keys for r in k.failures]

    def problems(self, rss_limit_bytes: int | None = None) -> list[str]:
        """One line per thing that is wrong; empty when the services passed."""
        out = [f"{s.name} crashed (pid {s.pid_before} -> {s.pid_after}, restarts "
               f"{s.restarts})" for s in self.services if s.crashed]  # fmt: skip
        for key, r in self.failures():
            out.append(
                f"{key}: {r.family}: {r.description}: {r.outcome} "
                f"{r.code or ''} {r.field or ''} {r.message[:160]!r} {r.consumers or ''}"
            )
        if rss_limit_bytes is not None:
            for s in self.services:
                g = s.rss_growth_bytes
                if g is not None and g > rss_limit_bytes:
                    out.append(f"{s.name}: resident memory grew {g / 2**20:.1f} MiB "
                               f"(limit {rss_limit_bytes / 2**20:.0f} MiB)")  # fmt: skip
        return out

    def as_dict(self, *, cases: bool = False) -> dict[str, Any]:
        """Per key the summary (and every case with ``cases=True``), per service its health."""
        keys_out = []
        for k in self.keys:
            d = k.summary()
            d["failures"] = [r.as_dict() for r in k.failures]
            d["justified_acceptances"] = sorted({r.justified or "" for r in k.justified})
            if cases:
                d["results"] = [r.as_dict() for r in k.results]
                d["schema_valid_mutations"] = k.schema_valid
            keys_out.append(d)
        return {
            "seed": self.seed, "per_key": self.per_key, "seconds": round(self.seconds, 2),
            "cases": self.cases, "crashes": self.crashes,
            "failures": len(self.failures()), "keys": keys_out,
            "services": [s.as_dict() for s in self.services],
        }  # fmt: skip


def _status(session: zenoh.Session, name: str, timeout: float = 2.0) -> m.StatusInfo | None:
    try:
        replies = session.get(keys.status(name), timeout=timeout)
        for r in replies:
            if r.ok is not None:
                return m.StatusInfo.model_validate_json(r.ok.payload.to_bytes())
    except (zenoh.ZError, ValidationError):
        return None
    return None


def _matches(expect: tuple[str, ...], err: m.ErrorReply) -> bool:
    if not err.message.strip():
        return False
    if not expect:
        return True
    text = f"{err.field or ''} {err.message}".lower()
    return any(w.lower() in text for w in expect)


def _send_query(session: zenoh.Session, target: Target, case: FuzzCase) -> CaseResult:
    data = case.payload()
    qos = target.spec.qos
    t0 = time.perf_counter()
    replies = session.get(case.key, payload=data or None, timeout=target.timeout_s,
                          congestion_control=qos.congestion, priority=qos.priority,
                          express=qos.express)  # fmt: skip
    result = CaseResult(case.family, case.description, len(data), "silent", 0.0)
    for r in replies:
        if r.ok is not None:
            result.outcome = "accepted"
            result.justified = case.accept_reason
            result.message = r.ok.payload.to_bytes()[:200].decode("utf-8", "replace")
        elif r.err is not None:
            raw = r.err.payload.to_bytes()
            try:
                err = m.ErrorReply.model_validate_json(raw)
            except ValidationError:
                # zenoh answers a query that timed out with an error "Timeout" of its own
                result.outcome = "silent" if raw == b"Timeout" else "bad_error"
                result.message = raw[:200].decode("utf-8", "replace")
            else:
                result.outcome = "error"
                result.code, result.field, result.message = err.code.value, err.field, err.message
                result.named = _matches(case.expect, err)
        break
    result.elapsed_ms = (time.perf_counter() - t0) * 1000.0
    return result


def _counters(session: zenoh.Session, names: Sequence[str]) -> dict[str, dict[str, int] | None]:
    out: dict[str, dict[str, int] | None] = {}
    for n in names:
        st = _status(session, n)
        out[n] = None if st is None else st.counters
    return out


def _send_sample(
    session: zenoh.Session, target: Target, case: FuzzCase, settle_s: float
) -> CaseResult:
    data = case.payload()
    ck = target.counter_key
    before = _counters(session, target.consumers)
    t0 = time.perf_counter()
    session.put(target.key, data, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=target.spec.qos.priority)  # fmt: skip
    result = CaseResult(case.family, case.description, len(data), "unconsumed", 0.0)
    if not target.consumers:
        time.sleep(0.01)
        result.elapsed_ms = (time.perf_counter() - t0) * 1000.0
        return result
    verdict: dict[str, str] = {}
    deadline = time.monotonic() + settle_s
    while len(verdict) < len(target.consumers):
        time.sleep(0.005)
        now = _counters(session, [c for c in target.consumers if c not in verdict])
        for name, counters in now.items():
            old = before.get(name)
            if counters is None or old is None:
                verdict[name] = "silent"  # the consumer does not answer: checked as a crash
                continue

            def delta(what: str, c: dict[str, int] = counters, o: dict[str, int] = old) -> int:
                return c.get(f"{ck}:{what}", 0) - o.get(f"{ck}:{what}", 0)

            for what, outcome in (("rejected", "rejected"), ("errors", "error"),
                                  ("dropped", "dropped")):  # fmt: skip
                if delta(what) > 0:
                    verdict[name] = outcome
                    break
            else:
                if not target.noisy and delta("handled") > 0:
                    verdict[name] = "accepted"
        if time.monotonic() > deadline:
            for name in target.consumers:
                # on a noisy key, not rejected in time = taken for a valid sample
                verdict.setdefault(name, "accepted" if target.noisy else "unobserved")
    result.consumers = verdict
    outcomes = set(verdict.values())
    if outcomes == {"rejected"}:
        result.outcome = "rejected"
    else:
        for o in ("accepted", "error", "dropped", "unobserved", "silent"):
            if o in outcomes:
                result.outcome = o
                break
    if result.outcome == "accepted":
        result.justified = case.accept_reason
    result.elapsed_ms = (time.perf_counter() - t0) * 1000.0
    return result


def _wait_back(
    status: Callable[[str, float], m.StatusInfo | None], name: str, timeout: float
) -> m.StatusInfo | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = status(name, 1.0)
        if st is not None:
            return st
        time.sleep(0.2)
    return None


def run_fuzz(
    session: zenoh.Session,
    *,
    seed: int = 0,
    per_key: int | None = None,
    services: Sequence[str] | None = None,
    library: zenoh.Session | None = None,
    only: Sequence[str] | None = None,
    tag: str = "fuzz",
    settle_s: float = 3.0,
    restart_timeout_s: float = 60.0,
    progress: Callable[[str], None] | None = None,
    case_filter: Callable[[FuzzCase], bool] | None = None,
    settle_after_s: float = 1.0,
) -> FuzzReport:
    """Send every case of every target to the running services; report what happened.

    session : a client session on the stack's router; seed : makes the cases (and their
    sample with ``per_key``) reproducible; per_key : cases per key (None: all); services :
    the services to fuzz (their keys, their status; default: the cell's, and the library
    with ``library``); library : a session in the library's space (``client_config(...,
    cell=keys.LIBRARY)``), where the library's keys and status are; only : restrict to these target
    names (``KeySpec.key``); settle_s : how long a stream case may take to show in the
    consumers' counters; restart_timeout_s : after a crash, how long to wait for
    ``lap up`` to restart the service before going on; progress : called with one line
    per key; case_filter : send only the cases for which it returns True; settle_after_s :
    the pause before the services' memory is read at the end.
    """
    t_start = time.monotonic()
    if services is None:
        services = (*SERVICE_NAMES, LIBRARY_SERVICE) if library is not None else SERVICE_NAMES
    if LIBRARY_SERVICE in services and library is None:
        raise ValueError("fuzzing the library needs a session in its space (library=...)")

    def on(space: str) -> zenoh.Session:
        return library if space == keys.LIBRARY and library is not None else session

    def status(name: str, timeout: float = 2.0) -> m.StatusInfo | None:
        return _status(on(keys.LIBRARY if name == LIBRARY_SERVICE else "cell"), name, timeout)

    # the owner the execute cases name holds its token: robot-sim refuses an owner without
    # one before anything else, and each case must reach the check it is about
    with session.liveliness().declare_token(keys.alive(FUZZ_OWNER)):
        before = {n: status(n) for n in services}
        pids: dict[str, int | None] = {n: (s.pid if s else None) for n, s in before.items()}
        restarts: dict[str, list[int]] = {n: [] for n in services}
        reports: list[KeyReport] = []
        for target in targets(services, tag=tag):
            if only is not None and target.name not in only:
                continue
            t0 = time.monotonic()
            cs = cases_for(target, seed=seed, per_key=per_key, tag=tag)
            rep = KeyReport(target.name, target.key, target.kind, target.consumers,
                            schema_valid=cs.schema_valid)  # fmt: skip
            for case in cs.cases:
                if case_filter is not None and not case_filter(case):
                    continue
                if target.kind == "query":
                    res = _send_query(on(target.space), target, case)
                else:
                    res = _send_sample(session, target, case, settle_s)
                rep.results.append(res)
            for name in target.consumers or tuple(services):
                st = status(name) or _wait_back(status, name, restart_timeout_s)
                if st is None:
                    rep.crashed.append(name)  # gone, and not back
                elif st.pid != pids.get(name):
                    rep.crashed.append(name)  # a new process: the old one died
                    restarts[name].append(st.pid)
                    pids[name] = st.pid
                rep.rss_after[name] = None if st is None else st.rss_bytes
            rep.seconds = time.monotonic() - t0
            reports.append(rep)
            if progress is not None:
                s = rep.summary()
                progress(f"{rep.concrete_key}: {s['cases']} cases, {s['errors']} errors, "
                         f"{s['rejected']} rejected, {s['accepted']} accepted, "
                         f"{s['justified']} justified, {s['silent']} silent, {s['unnamed']} "
                         f"unnamed, {s['crashes']} crashes, {rep.seconds:.1f} s")  # fmt: skip
        time.sleep(settle_after_s)  # let transient buffers of the last cases go
        health: list[ServiceHealth] = []
        for name in services:
            after = status(name)
            b = before[name]
            health.append(ServiceHealth(
                name, None if b is None else b.pid, None if after is None else after.pid,
                None if b is None else b.rss_bytes, None if after is None else after.rss_bytes,
                None if b is None else b.peak_rss_bytes,
                None if after is None else after.peak_rss_bytes, restarts[name],
            ))  # fmt: skip
        return FuzzReport(seed, per_key, reports, health, time.monotonic() - t_start)
