"""Every message LAP sends over Zenoh: pydantic v2 models, one place for all.

Conventions
-----------
- Models are frozen, reject unknown fields, reject NaN and infinity, and carry
  ``schema_version`` (a message with another version is rejected, naming the field).
- Units are SI: metres, seconds, radians, newtons, newton-metres.
- Payloads are JSON (UTF-8) with the Zenoh encoding ``application/json;<schema id>``
  (see :func:`encoding_of`), so a client in any language can build them from the JSON
  Schemas in ``schemas/``.
- Large arrays (trajectories, audio) are not JSON lists: an :class:`Float64Array` /
  :class:`Int16Array` / :class:`BoolArray` object holds the raw little-endian bytes
  in base64 plus its shape. A 60 s, 1 kHz, 3-D trajectory is about 2 MB and
  encodes or decodes in a few milliseconds.
"""

from __future__ import annotations

import binascii
import enum
import json
import math
import re
from functools import cached_property
from typing import Annotated, Any, ClassVar, Literal, Self, TypeVar, cast

import numpy as np
import pybase64
import zenoh
from numpy.typing import NDArray
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    RootModel,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from lap_common.core.trajectory import Trajectory, TrajectoryError

#: The version every model in this module carries; bump it on an incompatible change.
SCHEMA_VERSION = 1

_CONFIG = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=False)

#: A name (service, skill, execution id, session, key chunk): letters, digits, ``_ . -``,
#: at most 64 characters, not starting with ``.`` or ``-``. The one definition: every
#: check of a name uses :data:`Name` (pydantic) or :func:`is_name` (a full match: Python's
#: ``re.match("...$")`` would accept a trailing newline).
NAME_CHARS = r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}"
_NAME_RE = re.compile(NAME_CHARS)
# pydantic's (Rust) regex: ``$`` is the end of the text, never before a trailing newline
Name = Annotated[str, Field(pattern=f"^{NAME_CHARS}$")]


def is_name(value: object) -> bool:
    """Whether ``value`` is a :data:`Name` (the whole string; ``"evil\\n"`` is not)."""
    return isinstance(value, str) and _NAME_RE.fullmatch(value) is not None


Quaternion = Annotated[
    tuple[float, float, float, float], Field(description="unit quaternion w, x, y, z")
]

# Physical sanity bounds: far beyond any LAP robot, sensor or hand, so that a value past
# them is an encoding or unit error (or a forgery), refused by the schema.
#: Positions, m (the robot reaches about 1 m; 100 m is no position of a robot cell).
MAX_ABS_POSITION_M = 100.0
#: Joint angles, rad (two turns either way: any revolute joint).
MAX_JOINT_ANGLE_RAD = 4 * math.pi
#: Joint speeds, rad/s, and torques, N·m.
MAX_JOINT_SPEED_RAD_S = 100.0
MAX_JOINT_TORQUE_NM = 1e5
#: Speeds, m/s, and estimated forces, N.
MAX_SPEED_M_S = 100.0
MAX_FORCE_N = 1e6
#: What a hand (or a haptic device) may push the tool with: N, N·m.
MAX_WRENCH_FORCE_N = 1000.0
MAX_WRENCH_TORQUE_NM = 200.0
#: Sequence counters fit a signed 64-bit integer (every language's integers).
MAX_SEQ = 2**63 - 1
#: UNIX times, s (up to the year 5138).
MAX_STAMP_S = 1e11
#: Trajectories: samples, position columns, duration (s).
MAX_SAMPLES = 500_000
MAX_DIMS = 16
MAX_DURATION_S = 3600.0

Stamp = Annotated[float, Field(ge=0.0, le=MAX_STAMP_S)]
Seq = Annotated[int, Field(ge=0, le=MAX_SEQ)]
_Pos = Annotated[float, Field(ge=-MAX_ABS_POSITION_M, le=MAX_ABS_POSITION_M)]
_Angle = Annotated[float, Field(ge=-MAX_JOINT_ANGLE_RAD, le=MAX_JOINT_ANGLE_RAD)]
_JointSpeed = Annotated[float, Field(ge=-MAX_JOINT_SPEED_RAD_S, le=MAX_JOINT_SPEED_RAD_S)]
_Torque = Annotated[float, Field(ge=-MAX_JOINT_TORQUE_NM, le=MAX_JOINT_TORQUE_NM)]
_Speed = Annotated[float, Field(ge=-MAX_SPEED_M_S, le=MAX_SPEED_M_S)]
_Force = Annotated[float, Field(ge=-MAX_FORCE_N, le=MAX_FORCE_N)]
_HandForce = Annotated[float, Field(ge=-MAX_WRENCH_FORCE_N, le=MAX_WRENCH_FORCE_N)]
_HandTorque = Annotated[float, Field(ge=-MAX_WRENCH_TORQUE_NM, le=MAX_WRENCH_TORQUE_NM)]
Position3 = Annotated[tuple[_Pos, _Pos, _Pos], Field(description="x, y, z")]
JointAngles7 = Annotated[
    tuple[_Angle, _Angle, _Angle, _Angle, _Angle, _Angle, _Angle], Field(description="joints 1..7")
]
JointSpeeds7 = Annotated[
    tuple[_JointSpeed, _JointSpeed, _JointSpeed, _JointSpeed, _JointSpeed, _JointSpeed,
          _JointSpeed], Field(description="joints 1..7")
]  # fmt: skip
JointTorques7 = Annotated[
    tuple[_Torque, _Torque, _Torque, _Torque, _Torque, _Torque, _Torque],
    Field(description="joints 1..7"),
]
Velocity3 = Annotated[tuple[_Speed, _Speed, _Speed], Field(description="x, y, z")]
Force3 = Annotated[tuple[_Force, _Force, _Force], Field(description="x, y, z")]
HandForce3 = Annotated[tuple[_HandForce, _HandForce, _HandForce], Field(description="x, y, z")]
HandTorque3 = Annotated[tuple[_HandTorque, _HandTorque, _HandTorque], Field(description="x, y, z")]


class Message(BaseModel):
    """Base of every LAP message."""

    model_config = _CONFIG

    schema_version: Literal[1] = Field(
        default=1, description="message schema version; receivers reject others"
    )

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version_not_bool(cls, v: Any) -> Any:
        if isinstance(v, bool):  # True == 1 in Python: refuse it explicitly
            raise ValueError(f"schema_version must be the number 1, got {v!r}")
        return v

    @classmethod
    def model_validate_json(
        cls, json_data: str | bytes | bytearray, *, strict: bool | None = None, **kwargs: Any
    ) -> Self:
        """Validate JSON strictly by default, as the JSON Schemas say: a number is no
        string, ``true`` is no number (building models in Python stays lax)."""
        return super().model_validate_json(
            json_data, strict=True if strict is None else strict, **kwargs
        )

    def to_bytes(self) -> bytes:
        return encode(self)

    @classmethod
    def from_bytes(cls, data: bytes) -> Self:
        """Decode; raises :class:`pydantic.ValidationError` naming the first bad field."""
        return cls.model_validate_json(data)


# ============================================================== arrays

_DTYPES = {"<f8": np.float64, "<i2": np.int16, "|u1": np.uint8}


class _EncodedArray(BaseModel):
    """An n-dimensional array as base64 of its little-endian bytes, C order."""

    model_config = _CONFIG
    DTYPE: ClassVar[str] = "<f8"

    dtype: str = Field(description="numpy dtype string: <f8 float64, <i2 int16, |u1 uint8")
    shape: tuple[Annotated[int, Field(ge=0)], ...] = Field(max_length=4)
    data: str = Field(description="base64 (RFC 4648, with padding) of the raw bytes")

    #: Limits on the declared shape, set by a subclass and checked before the data is
    #: decoded: at most MAX_ROWS rows (``shape[0]``), MAX_COLS columns (``shape[1]`` of a
    #: 2-D array); the nouns name them in the error.
    MAX_ROWS: ClassVar[int | None] = None
    MAX_COLS: ClassVar[int | None] = None
    ROWS: ClassVar[str] = "rows"
    COLS: ClassVar[str] = "columns"
    #: ... and the number of dimensions, and of columns, the array must have (None: any).
    NDIM: ClassVar[int | None] = None
    EXACT_COLS: ClassVar[int | None] = None

    @field_validator("dtype")
    @classmethod
    def _dtype(cls, v: str) -> str:
        if v != cls.DTYPE:
            raise ValueError(f"expected dtype {cls.DTYPE!r}, got {v!r}")
        return v

    @field_validator("shape")
    @classmethod
    def _shape_within_limits(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        # before the model validator decodes ``data``: a 10^6-sample trajectory (43 MB of
        # JSON) is refused without the ~80 MB its decoded arrays and checks would take
        problem = cls.shape_problem(v)
        if problem is not None:
            raise ValueError(problem)
        return v

    @classmethod
    def shape_problem(cls, shape: tuple[int, ...]) -> str | None:
        """The limit an array of ``shape`` breaks (see MAX_ROWS, MAX_COLS), or None."""
        if cls.MAX_ROWS is not None and len(shape) >= 1 and shape[0] > cls.MAX_ROWS:
            return f"{shape[0]} {cls.ROWS}; at most {cls.MAX_ROWS} (the limit)"
        if cls.MAX_COLS is not None and len(shape) == 2 and shape[1] > cls.MAX_COLS:
            return f"{shape[1]} {cls.COLS}; at most {cls.MAX_COLS} (the limit)"
        if cls.NDIM is not None and len(shape) != cls.NDIM:
            return f"shape {list(shape)}: must have {cls.NDIM} dimension(s)"
        if cls.EXACT_COLS is not None and len(shape) == 2 and shape[1] != cls.EXACT_COLS:
            return f"shape {list(shape)}: must have {cls.EXACT_COLS} {cls.COLS}"
        return None

    @model_validator(mode="after")
    def _check(self) -> Self:
        arr = self._decode()
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise ValueError(f"element {list(idx)} is {arr[idx]!r}, not a finite number")
        self.__dict__["array"] = arr  # fills the cached_property below
        return self

    def _decode(self) -> NDArray[Any]:
        dtype = np.dtype(_DTYPES[self.dtype])
        expected = math.prod(self.shape) * dtype.itemsize

        def check(size: int) -> None:
            if size != expected:
                raise ValueError(
                    f"data has {size} bytes; shape {list(self.shape)} of {self.dtype} "
                    f"needs {expected}"
                )

        n = len(self.data)
        if n % 4 == 0:  # padded base64: its decoded length is known before decoding it
            check(n // 4 * 3 - self.data[-2:].count("="))
        try:
            raw = pybase64.b64decode(self.data, validate=True)
        except binascii.Error as exc:
            raise ValueError(f"data is not valid base64 ({exc})") from None
        check(len(raw))
        return np.frombuffer(raw, dtype=dtype).reshape(self.shape)

    def __eq__(self, other: object) -> bool:
        # Fields only: the cached decoded array is not compared (numpy has no bool ==).
        if not isinstance(other, _EncodedArray):
            return NotImplemented
        return (type(self), self.dtype, self.shape, self.data) == (
            type(other),
            other.dtype,
            other.shape,
            other.data,
        )

    def __hash__(self) -> int:
        return hash((type(self), self.dtype, self.shape, self.data))

    @cached_property
    def array(self) -> NDArray[Any]:
        """The decoded array (read-only view of the payload bytes)."""
        return self._decode()

    @classmethod
    def encode(cls, arr: NDArray[Any] | list[Any]) -> Self:
        """Encode a numpy array (converted to this class's dtype); NaN/inf raise ValueError."""
        a = np.ascontiguousarray(arr, dtype=_DTYPES[cls.DTYPE])
        if a.ndim > 4:
            raise ValueError(f"at most 4 dimensions, got {a.ndim}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            raise ValueError(f"element {list(idx)} is {a[idx].item()!r}, not a finite number")
        data = pybase64.b64encode(a.data if a.flags.c_contiguous else a.tobytes()).decode("ascii")
        # Built from a checked array: skip re-decoding what was just encoded.
        out = cast(Self, cls.model_construct(dtype=cls.DTYPE, shape=tuple(a.shape), data=data))
        a = a.copy() if a.base is not None or a is arr else a
        a.setflags(write=False)
        out.__dict__["array"] = a
        return out


class Float64Array(_EncodedArray):
    """float64 array (base64 of little-endian IEEE 754 doubles). NaN and inf are rejected."""

    DTYPE: ClassVar[str] = "<f8"
    dtype: Literal["<f8"] = "<f8"


class Int16Array(_EncodedArray):
    """int16 array (base64 of little-endian int16), e.g. PCM audio samples."""

    DTYPE: ClassVar[str] = "<i2"
    dtype: Literal["<i2"] = "<i2"


class BoolArray(_EncodedArray):
    """Boolean array as uint8 0/1 (base64)."""

    DTYPE: ClassVar[str] = "|u1"
    dtype: Literal["|u1"] = "|u1"

    @model_validator(mode="after")
    def _zero_one(self) -> Self:
        if (self.array > 1).any():
            raise ValueError("boolean array holds a value other than 0 and 1")
        return self


# ============================================================== trajectories


class SampleFloat64Array(Float64Array):
    """float64 array (base64 of little-endian IEEE 754 doubles; NaN and inf are rejected)
    with one value per trajectory sample, shape (n,): at most 500000 rows, checked from
    the shape before the data is decoded."""

    MAX_ROWS: ClassVar[int | None] = MAX_SAMPLES
    ROWS: ClassVar[str] = "samples"
    NDIM: ClassVar[int | None] = 1


class PositionArray(SampleFloat64Array):
    """float64 positions (base64 of little-endian IEEE 754 doubles; NaN and inf are
    rejected), one row per trajectory sample, shape (n, d): at most 500000 rows and 16
    columns, checked from the shape before the data is decoded."""

    MAX_COLS: ClassVar[int | None] = MAX_DIMS
    COLS: ClassVar[str] = "position columns"
    NDIM: ClassVar[int | None] = 2


class OrientationArray(SampleFloat64Array):
    """float64 unit quaternions (qx, qy, qz, qw; base64 of little-endian IEEE 754 doubles;
    NaN and inf are rejected), one row per trajectory sample, shape (n, 4): at most
    500000 rows, checked from the shape before the data is decoded."""

    COLS: ClassVar[str] = "columns (qx, qy, qz, qw)"
    NDIM: ClassVar[int | None] = 2
    EXACT_COLS: ClassVar[int | None] = 4


class SampleBoolArray(BoolArray):
    """Boolean array as uint8 0/1 (base64) with one value per trajectory sample, shape
    (n,): at most 500000 rows, checked from the shape before the data is decoded."""

    MAX_ROWS: ClassVar[int | None] = MAX_SAMPLES
    ROWS: ClassVar[str] = "samples"
    NDIM: ClassVar[int | None] = 1


class TrajectoryMsg(BaseModel):
    """A sampled Cartesian trajectory: ``t`` (n,) s, ``y`` (n, d) m, optional impedance flags,
    orientation (n, 4) (unit quaternions, scalar last: qx, qy, qz, qw) and ``ref_t`` (n,) s.

    Converts to and from :class:`lap_common.core.trajectory.Trajectory`, which
    validates it (strictly increasing time from 0, at least 20 samples, finite values);
    at most :data:`MAX_SAMPLES` samples, :data:`MAX_DIMS` columns, :data:`MAX_DURATION_S`
    seconds, positions within ±:data:`MAX_ABS_POSITION_M` m.
    """

    model_config = _CONFIG

    t: SampleFloat64Array = Field(description="sample times, s, shape (n,)")
    y: PositionArray = Field(description="positions, m, shape (n, d)")
    impedance: SampleBoolArray | None = Field(
        default=None, description="1 where the sample was recorded in impedance mode, shape (n,)"
    )
    orientation: OrientationArray | None = Field(
        default=None,
        description="tool orientation, unit quaternions (qx, qy, qz, qw), scalar last, "
        "shape (n, 4)",
    )
    ref_t: SampleFloat64Array | None = Field(
        default=None,
        description="time of the executed trajectory tracked at each sample, s, its own clock, "
        "non-decreasing, shape (n,)",
    )

    @model_validator(mode="after")
    def _valid(self) -> Self:
        try:
            self.trajectory  # noqa: B018  (validates and caches)
        except TrajectoryError as exc:
            raise ValueError(str(exc)) from None
        return self

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TrajectoryMsg):
            return NotImplemented
        return self._fields() == other._fields()

    def __hash__(self) -> int:
        return hash(self._fields())

    def _fields(self) -> tuple[object, ...]:
        return (self.t, self.y, self.impedance, self.orientation, self.ref_t)

    @cached_property
    def trajectory(self) -> Trajectory:
        imp = None if self.impedance is None else self.impedance.array.astype(bool)
        quat = None if self.orientation is None else self.orientation.array
        ref = None if self.ref_t is None else self.ref_t.array
        t, y = self.t.array, self.y.array
        for problem in (SampleFloat64Array.shape_problem(t.shape),
                        PositionArray.shape_problem(y.shape)):  # built unvalidated  # fmt: skip
            if problem is not None:
                raise TrajectoryError(problem)
        if t.ndim == 1 and y.ndim == 2 and t.shape[0] and t[0] != 0.0:
            raise TrajectoryError(f"time must start at 0 s, starts at {float(t[0])!r} s")
        if quat is None:
            traj = Trajectory(t, y, imp, None, ref)
        else:  # normalised and made sign-continuous
            traj = Trajectory.from_arrays(t, y, imp, orientation=quat, ref_t=ref)
        if traj.duration_s > MAX_DURATION_S:
            raise TrajectoryError(
                f"duration {traj.duration_s:g} s; at most {MAX_DURATION_S:g} s (the limit)"
            )
        far = np.abs(y) > MAX_ABS_POSITION_M
        if far.any():
            row, col = (int(v) for v in np.argwhere(far)[0])
            raise TrajectoryError(
                f"position {float(y[row, col]):g} m (sample {row}, column {col}) is beyond "
                f"±{MAX_ABS_POSITION_M:g} m: not metres?"
            )
        return traj

    @classmethod
    def from_trajectory(cls, traj: Trajectory) -> TrajectoryMsg:
        if traj.t[0] != 0.0:
            raise ValueError(f"time must start at 0 s, starts at {traj.t[0]!r} s")
        # ``traj`` is already validated; skip decoding what is being encoded.
        out = cls.model_construct(
            t=SampleFloat64Array.encode(traj.t),
            y=PositionArray.encode(traj.y),
            impedance=None if traj.impedance is None else SampleBoolArray.encode(traj.impedance),
            orientation=None
            if traj.orientation is None
            else OrientationArray.encode(traj.orientation),
            ref_t=None if traj.ref_t is None else SampleFloat64Array.encode(traj.ref_t),
        )
        out.__dict__["trajectory"] = traj
        return out


# ============================================================== robot


class RobotMode(enum.StrEnum):
    POSITION = "position"
    IMPEDANCE = "impedance"
    FREE_DRIVE = "free_drive"


class RobotState(Message):
    """One sample of the robot state stream (1 kHz)."""

    seq: Seq = Field(description="sample counter, +1 per sample; a gap is a lost sample")
    stamp_s: Stamp = Field(description="UNIX time the sample was taken, s")
    mode: RobotMode
    q: JointAngles7 = Field(description="joint positions, rad")
    dq: JointSpeeds7 = Field(description="joint velocities, rad/s")
    tau: JointTorques7 = Field(description="measured joint torques, N·m")
    ee_position: Position3 = Field(
        description="end-effector (pen tip) position in the base frame, m"
    )
    ee_orientation: Quaternion
    ee_velocity: Velocity3 = Field(description="end-effector linear velocity, m/s")
    external_force: Force3 = Field(description="estimated external force at the tip, N")
    pen_force: float = Field(
        default=0.0, ge=0.0, le=MAX_FORCE_N, description="marker contact force, N"
    )
    sim_time_s: float = Field(
        default=0.0, ge=0.0, le=MAX_STAMP_S, description="the robot's own clock, s"
    )
    execution_id: Name | None = Field(default=None, description="execution in progress, if any")
    progress: float = Field(default=0.0, ge=0.0, le=1.0, description="of that execution, 0..1")

    @field_validator("ee_orientation")
    @classmethod
    def _unit(cls, v: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = math.sqrt(sum(c * c for c in v))
        if not 0.99 <= norm <= 1.01:
            raise ValueError(f"not a unit quaternion (norm {norm:.3g})")
        return v


#: Cartesian stiffness a robot like the iiwa accepts: N/m, N·m/rad.
MAX_STIFFNESS_N_M = 5000.0
MAX_ROT_STIFFNESS_NM_RAD = 300.0
_TransStiffness = Annotated[float, Field(le=MAX_STIFFNESS_N_M)]
_RotStiffness = Annotated[float, Field(le=MAX_ROT_STIFFNESS_NM_RAD)]


class Stiffness(BaseModel):
    model_config = _CONFIG
    translational: tuple[_TransStiffness, _TransStiffness, _TransStiffness] = Field(
        description="N/m along x, y, z"
    )
    rotational: tuple[_RotStiffness, _RotStiffness, _RotStiffness] = Field(
        description="N·m/rad about x, y, z"
    )
    damping_ratio: float = Field(default=0.7, gt=0.0, le=2.0)

    @field_validator("translational", "rotational")
    @classmethod
    def _non_negative(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if min(v) < 0.0:
            raise ValueError("stiffness must be >= 0")
        return v


class ModeRequest(Message):
    """Switch the control mode; the current execution (if any) continues in the new mode."""

    mode: RobotMode
    stiffness: Stiffness | None = Field(default=None, description="impedance mode only")
    speed_scale: float | None = Field(
        default=None, gt=0.0, le=1.0, description="slow down the execution, e.g. 0.5"
    )


class ModeReply(Message):
    mode: RobotMode
    previous: RobotMode


class ExecuteRequest(Message):
    """Execute a trajectory (Cartesian pen-tip positions in the base frame)."""

    execution_id: Name
    trajectory: TrajectoryMsg
    mode: RobotMode = RobotMode.POSITION
    speed_scale: float = Field(default=1.0, gt=0.0, le=10.0, description="1 = as sampled")
    owner: Name = Field(
        description="who commands this motion: lap/<cell>/alive/<owner> must be alive when the "
        "motion starts, and if it vanishes (crash, lost connection) the robot stops and "
        "holds, or cancels the motion if it has not started"
    )
    preempt: bool = Field(
        default=False,
        description="replace the owner's own running motion (decelerated within the stop's "
        "limits first); without it, an execute while another motion is accepted is refused "
        "as busy",
    )


class ExecuteReply(Message):
    execution_id: Name
    result_key: str = Field(description="where the ExecutionResult will be published")
    expected_duration_s: float = Field(ge=0.0)


class ExecutionResult(Message):
    """What the robot executed, as recorded (impedance flags mark corrections)."""

    execution_id: Name
    status: Literal["completed", "stopped", "cancelled", "failed"] = Field(
        description="completed: reached the end; stopped: halted on the way (stop, halt, "
        "pre-emption, owner gone, mode change); cancelled: accepted but never started; "
        "failed: could not be carried out"
    )
    message: str = Field(default="", description="why, when not completed")
    executed: TrajectoryMsg | None = None


class StopRequest(Message):
    reason: str = Field(default="", max_length=500)


class StopReply(Message):
    stopped: bool = Field(description="false when nothing was executing or accepted")
    execution_id: Name | None = Field(default=None, description="the motion that was running")
    cancelled: tuple[Name, ...] = Field(
        default=(), description="accepted motions cancelled before they started"
    )


class RecordRequest(Message):
    """Start or stop recording the end effector (500 Hz, with impedance flags)."""

    action: Literal["start", "stop"]


class RecordReply(Message):
    recording: TrajectoryMsg | None = Field(default=None, description="on stop: what was recorded")
    samples: int = Field(ge=0)


class OperatorScript(Message):
    """What robot-sim's simulated operator should do (headless runs, the demo).

    ``teach``: pull the tool along ``path`` starting ``start_in_s`` from now (robot
    time), e.g. in free-drive while a demonstration is recorded. ``correct``: while
    the robot is in impedance mode, push toward ``path`` at the executing
    trajectory's progress (``path`` on that trajectory's clock). A ``path`` with
    orientation is a full pose: the hand also turns the tool toward it (twisting
    with at most ``max_torque_nm``); without, it keeps the pen upright. ``place``: put the tool
    at ``path``'s first point (robot-sim moves there in position mode, as a hand guiding
    the arm would; the result is published as an execution ``script_id``). ``cancel``:
    let go.
    """

    script_id: Name
    kind: Literal["teach", "correct", "place", "cancel"]
    path: TrajectoryMsg | None = Field(default=None, description="teach / correct: the target")
    start_in_s: float = Field(default=1.5, ge=0.0, le=60.0, description="teach: lead time, s")
    seed: int = Field(default=0, ge=0, description="the tremor's seed")
    max_force_n: float = Field(default=40.0, gt=0.0, le=200.0)
    max_torque_nm: float = Field(
        default=8.0, gt=0.0, le=20.0, description="the most the hand twists the tool with, N·m"
    )
    delay_s: float = Field(default=0.15, ge=0.0, le=1.0, description="reaction time, s")

    @model_validator(mode="after")
    def _path(self) -> Self:
        if self.kind != "cancel" and self.path is None:
            raise ValueError(f"a {self.kind} script needs a path")
        return self


class OperatorScriptReply(Message):
    script_id: Name
    starts_at_s: float = Field(description="robot time the operator engages, s")
    ends_at_s: float | None = Field(default=None, description="teach: robot time it lets go, s")


class OperatorWrench(Message):
    """Force/torque the operator applies at the end effector, base frame."""

    seq: Seq
    stamp_s: Stamp
    force: HandForce3 = Field(description="N")
    torque: HandTorque3 = Field(default=(0.0, 0.0, 0.0), description="N·m")


# ============================================================== speech


class AudioChunk(Message):
    """A chunk of PCM audio; samples interleaved when channels > 1."""

    source: Name
    seq: Seq
    stamp_s: Stamp
    sample_rate_hz: int = Field(gt=0, le=192_000)
    channels: int = Field(default=1, ge=1, le=8)
    pcm: Int16Array

    @model_validator(mode="after")
    def _frames(self) -> Self:
        if self.pcm.array.ndim != 1 or self.pcm.array.shape[0] % self.channels:
            raise ValueError(
                f"pcm must be one-dimensional with a multiple of {self.channels} samples"
            )
        return self


class VoiceCommand(enum.StrEnum):
    """The voice commands (language packs map phrases to them: services/speech/packs)."""

    IMPEDANCE = "impedance"  # start correcting: impedance mode, keep executing
    POSITION = "position"  # stop correcting: back to position mode
    RECORD = "record"  # start teaching a demonstration
    STOP_RECORD = "stop-record"  # end the demonstration
    RUN = "run"  # start an adaptation run of the current version
    ACCEPT = "accept"  # keep the adaptation
    UNDO = "undo"  # drop the adaptation
    PRODUCE = "produce"  # run the skill in production
    HALT = "halt"  # emergency stop
    STATUS = "status"  # which skill is active, its version, the state: spoken back
    RESET = "reset"  # start over: the active skill's current version back to its L1
    NEW_SKILL = "new-skill"  # teach a new skill (the next free name): records a demonstration


class SpeechCommand(Message):
    """A recognised voice command (published by the speech service)."""

    command: VoiceCommand
    phrase: str = Field(max_length=500, description="the pack phrase that was recognised")
    confidence: float = Field(ge=0.0, le=1.0, description="lowest per-word confidence")
    language: Annotated[str, Field(pattern=r"^[a-z]{2,3}(-[A-Za-z0-9]{1,8})?$")]
    t_start_s: float = Field(ge=0.0, description="utterance start in the source's audio, s")
    t_end_s: float = Field(ge=0.0, description="utterance end in the source's audio, s")
    source: Name
    stamp_s: Stamp = Field(description="UNIX time the command was recognised, s")
    early: bool = Field(
        default=False, description="fired from a partial result before the utterance ended"
    )

    @model_validator(mode="after")
    def _span(self) -> Self:
        if self.t_end_s < self.t_start_s:
            raise ValueError("t_end_s must be >= t_start_s")
        return self


# ============================================================== learning


class Feedback(Message):
    """What the operator hears back about a command: a tone, and for answers a tone can
    not carry (which skill, its version, the state) a few spoken words, ready to play (the
    speech service makes it: services/speech/feedback.py)."""

    kind: Literal["taken", "refused", "halt"] = Field(
        description="the command was taken, refused, or a halt was taken"
    )
    command: str = Field(max_length=64, description="the command it answers")
    text: str = Field(max_length=4096, description="what happened, in words (the event's)")
    spoken: str = Field(
        default="",
        max_length=500,
        description="the words spoken after the tone, in the pack's language (empty: a tone "
        "only); pcm holds both",
    )
    stamp_s: Stamp = Field(description="UNIX time of the event, s")
    sample_rate_hz: int = Field(gt=0, le=192_000)
    pcm: Int16Array = Field(description="the tone (and the spoken words), mono int16")


class Splice(enum.StrEnum):
    SMOOTH = "smooth"
    HARD = "hard"


#: Kernels of a DMP: its fit solves a dense system of this size (1000: 8 MB, ~0.1 s).
MAX_KERNELS = 1000


class LearnRequest(Message):
    """Phase 1 from a trajectory given in the request: D1 → L1 (a new skill, or a new L1)."""

    command: Literal["learn"] = "learn"
    skill: Name
    demonstration: TrajectoryMsg
    n_kernels: int | None = Field(default=None, ge=2, le=MAX_KERNELS)
    splice: Splice = Field(default=Splice.SMOOTH, description="the skill's splice setting")


class AdaptRequest(Message):
    """Phase 2 offline: a correction run D2 given in the request → L(n+1) of the current one."""

    command: Literal["adapt"] = "adapt"
    skill: Name
    correction: TrajectoryMsg
    splice: Splice | None = Field(default=None, description="default: the skill's setting")
    region: tuple[float, float] | None = Field(default=None, description="T0, T1 in s")

    @field_validator("region")
    @classmethod
    def _region(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not 0.0 <= v[0] < v[1]:
            raise ValueError("region must be T0,T1 with 0 <= T0 < T1")
        return v


class GetSkillRequest(Message):
    command: Literal["get"] = "get"
    skill: Name
    version: int | None = Field(default=None, ge=1, description="default: the current one")


class ListSkillsRequest(Message):
    command: Literal["list"] = "list"


class RecordCommand(Message):
    """Phase 1 on the robot: free-drive and record (the voice command ``record``)."""

    command: Literal["record"] = "record"
    skill: Name | None = Field(default=None, description="default: the active skill, or 'skill'")
    n_kernels: int | None = Field(default=None, ge=2, le=MAX_KERNELS)


class RunRequest(Message):
    """Phase 2 on the robot: execute the skill's current version in position mode."""

    command: Literal["run"] = "run"
    skill: Name | None = Field(default=None, description="default: the active skill")
    correction_speed: float = Field(
        default=0.5, gt=0.0, le=1.0, description="speed in impedance mode, fraction"
    )


class ActionRequest(Message):
    """A workflow step, the same as the voice command of that name (``redo`` and ``abort``
    are queries only). ``reset``: the skill's current version back to the L1 it descends
    from; ``status``: the active skill, its version and the state (published as a
    ``status`` event too, which the speech service speaks)."""

    command: Literal["stop-record", "impedance", "position", "accept", "undo", "redo", "reset",
                     "status", "abort"]  # fmt: skip
    skill: Name | None = Field(default=None, description="default: the active skill")


class ConfigureRequest(Message):
    """Per-skill settings."""

    command: Literal["configure"] = "configure"
    skill: Name
    splice: Splice | None = None


class DeleteSkillRequest(Message):
    command: Literal["delete"] = "delete"
    skill: Name


class ExportSkillRequest(Message):
    command: Literal["export"] = "export"
    skill: Name


#: The largest skill archive (the zip), bytes: ``export`` refuses to write a bigger one and
#: ``import`` reads any it writes. 96 versions of a 20 s skill with their demonstrations
#: are about 68 MB.
MAX_ARCHIVE_BYTES = 128 << 20
#: An archive is imported in parts of at most this many bytes (before base64), so that
#: each request stays well below the learning command's 64 MiB payload limit.
ARCHIVE_PART_BYTES = 32 << 20


class ImportSkillRequest(Message):
    """Import an archive made by ``export`` (optionally under another name).

    An archive bigger than :data:`ARCHIVE_PART_BYTES` goes in parts: the same ``upload``
    id, ``part`` 0, 1, 2, ... in order, ``last`` on the final one (which imports; the
    others are acknowledged as received). One request with ``part`` 0 and ``last`` (the
    defaults) is a whole archive."""

    command: Literal["import"] = "import"
    archive: str = Field(
        max_length=(ARCHIVE_PART_BYTES + 2) // 3 * 4,
        description="base64 of the zip archive that export returned (or of one part of it)",
    )
    skill: Name | None = Field(default=None, description="default: the archive's name")
    replace: bool = False
    upload: Name | None = Field(default=None, description="parts: the upload's id")
    part: int = Field(
        default=0, ge=0, le=MAX_ARCHIVE_BYTES // ARCHIVE_PART_BYTES, description="0, 1, ..."
    )
    last: bool = Field(default=True, description="the final part: import now")

    @model_validator(mode="after")
    def _parts(self) -> Self:
        if self.upload is None and not (self.part == 0 and self.last):
            raise ValueError("an archive in parts needs an upload id")
        return self


class PublishSkillRequest(Message):
    """Publish an accepted version of a skill to the library shared by every cell
    (``lap/library/publish/<cell>/<skill>``), with its provenance."""

    command: Literal["publish"] = "publish"
    skill: Name
    version: int | None = Field(
        default=None, ge=1, description="default: the current version (it must be accepted)"
    )
    demonstrations: bool = Field(
        default=True, description="include the lineage's demonstrations (D1, the D2s)"
    )


class FetchSkillRequest(Message):
    """Fetch a skill from the library into this cell's store (checked as an import is,
    trajectories included)."""

    command: Literal["fetch"] = "fetch"
    skill: Name = Field(description="its name in the library")
    source_cell: Name | None = Field(
        default=None, description="the cell that published it (default: the only one that did)"
    )
    release: int | None = Field(default=None, ge=1, description="default: the latest")
    name: Name | None = Field(default=None, description="store it under this name")
    replace: bool = Field(default=False, description="overwrite a skill of that name")


LearningRequest = Annotated[
    LearnRequest
    | AdaptRequest
    | GetSkillRequest
    | ListSkillsRequest
    | RecordCommand
    | RunRequest
    | ActionRequest
    | ConfigureRequest
    | DeleteSkillRequest
    | ExportSkillRequest
    | ImportSkillRequest
    | PublishSkillRequest
    | FetchSkillRequest,
    Field(discriminator="command"),
]


class LearningCommand(RootModel[LearningRequest]):
    """A learning command; ``command`` selects the kind."""

    model_config = ConfigDict(frozen=True)

    @classmethod
    def model_validate_json(
        cls, json_data: str | bytes | bytearray, *, strict: bool | None = None, **kwargs: Any
    ) -> Self:
        """Strict by default, like :meth:`Message.model_validate_json`."""
        return super().model_validate_json(
            json_data, strict=True if strict is None else strict, **kwargs
        )

    def to_bytes(self) -> bytes:
        return encode(self)

    @classmethod
    def from_bytes(cls, data: bytes) -> LearningCommand:
        return cls.model_validate_json(data)


class VersionMetrics(BaseModel):
    """Figures of one version; mm² per axis as in the paper's Tables 1-2 (vs the aligned D2)."""

    model_config = _CONFIG
    mse_before_full_mm2: tuple[float, ...] = ()
    mse_before_segment_mm2: tuple[float, ...] = ()
    mse_after_full_mm2: tuple[float, ...] = ()
    mse_after_segment_mm2: tuple[float, ...] = ()
    outside_rms_mm: float | None = Field(default=None, description="L(n+1) vs L(n) outside")
    outside_max_mm: float | None = None
    fit_rmse_mm: float | None = Field(default=None, description="L1 vs D1 (learning)")
    compute_ms: float | None = Field(default=None, description="learning / adaptation time")
    orientation: bool = Field(default=False, description="a full-pose skill (orientation too)")
    fit_rmse_deg: float | None = Field(
        default=None, description="L1 vs D1, geodesic angle RMS, degrees (a full-pose skill)"
    )
    orientation_deg: dict[str, dict[str, float]] | None = Field(
        default=None,
        description="orientation errors, geodesic degrees {mean, rms, max}: L1_vs_D2_full, "
        "L1_vs_D2_segment, L2_vs_D2_full, L2_vs_D2_segment, drift_outside (L(n+1) vs L(n) "
        "outside the segment)",
    )


class VersionInfo(BaseModel):
    """One version L(n) of a skill, with its provenance."""

    model_config = _CONFIG
    version: int = Field(ge=1)
    created_s: float = Field(description="UNIX time")
    parent: int | None = Field(default=None, description="the version it adapts")
    demonstration: str = Field(description="id of D1 (learned) or of the D2 it was adapted to")
    splice: Splice | None = Field(default=None, description="None for a learned L1")
    segment: tuple[float, float] | None = Field(default=None, description="corrected, s")
    window: tuple[float, float] | None = Field(default=None, description="re-learned, s")
    duration_s: float = Field(ge=0.0)
    accepted: bool = False
    metrics: VersionMetrics = VersionMetrics()
    # provenance (issue 16 item 2); None in versions made before it was recorded
    accepted_s: float | None = Field(default=None, description="UNIX time it was accepted")
    cell: Name | None = Field(default=None, description="the cell whose learning service made it")
    session: str | None = Field(default=None, max_length=200, description="LAP_SESSION then")
    software: str | None = Field(
        default=None, max_length=64, description="the LAP version of the service that made it"
    )


#: The library's skill archives (the zip), bytes at most: the publish query and the fetch
#: reply carry one as base64 (4/3 of it) within the 64 MiB limit of a bulk command.
MAX_LIBRARY_ARCHIVE_BYTES = 32 << 20
#: Versions in one lineage at most (L1 → the published one).
MAX_LINEAGE = 10_000
Sha256 = Annotated[str, Field(pattern="^[0-9a-f]{64}$", description="SHA-256, hex")]


class SkillProvenance(BaseModel):
    """Where a skill of the library comes from: the cell, session and LAP version that
    published it, when it was taught, corrected and accepted, and its lineage (the versions
    from L1 to the published one, each with its parent, splice, segment, metrics and the
    cell, session and LAP version that made it). ``content_sha256`` is the SHA-256 of the
    archive's bytes (deterministic: the same content gives the same archive)."""

    model_config = _CONFIG
    source_cell: Name = Field(description="the cell that published it (its key's cell)")
    skill: Name = Field(description="its name there (its key's skill)")
    version: int = Field(ge=1, description="the published version, accepted")
    release: int | None = Field(
        default=None, ge=1, description="the library's release number (set by the library)"
    )
    session: str | None = Field(default=None, max_length=200, description="LAP_SESSION")
    host: str = Field(default="", max_length=255)
    software: str = Field(max_length=64, description="the publishing service's LAP version")
    taught_s: float = Field(description="UNIX time L1 of the lineage was learned")
    corrected_s: tuple[float, ...] = Field(
        default=(), description="UNIX times of the corrections in the lineage (L2, L3, ...)"
    )
    accepted_s: float | None = Field(default=None, description="UNIX time it was accepted")
    published_s: Stamp = Field(description="UNIX time of the publish")
    lineage: tuple[VersionInfo, ...] = Field(
        min_length=1, max_length=MAX_LINEAGE, description="L1 → the published version"
    )
    splice: Splice = Splice.SMOOTH
    demonstrations: int = Field(default=0, ge=0, description="demonstration files it holds")
    archive_bytes: int = Field(ge=1, le=MAX_LIBRARY_ARCHIVE_BYTES)
    content_sha256: Sha256
    fetched_s: float | None = Field(
        default=None, description="in a receiving cell: UNIX time it was fetched"
    )


class SkillInfo(BaseModel):
    model_config = _CONFIG
    skill: Name
    version: int = Field(ge=1, description="the current version")
    duration_s: float = Field(ge=0.0)
    created_s: float = Field(description="UNIX time")
    splice: Splice = Splice.SMOOTH
    versions: tuple[VersionInfo, ...] = ()
    provenance: SkillProvenance | None = Field(
        default=None, description="fetched from the library: where it comes from"
    )


class MsePerAxis(BaseModel):
    model_config = _CONFIG
    label: str = Field(description="e.g. 'L1 vs D2', 'L2 vs D2 (segment)'")
    axes: tuple[str, ...]
    mse_m2: tuple[Annotated[float, Field(ge=0.0)], ...]


LearningState = Literal["idle", "recording", "running", "correcting", "finishing"]


class DamagedSkill(BaseModel):
    """A folder of the skill store that is not a usable skill: quarantined (never
    overwritten, not listed as a skill) until it is repaired or deleted by hand."""

    model_config = _CONFIG
    folder: str = Field(max_length=300, description="its name under skills/ (repr if odd)")
    problem: str = Field(max_length=2000, description="why it cannot be loaded")


class LearningReply(Message):
    skills: tuple[SkillInfo, ...] = Field(description="the skill(s) concerned")
    damaged: tuple[DamagedSkill, ...] = Field(
        default=(), description="list: store folders quarantined (not loadable)"
    )
    trajectory: TrajectoryMsg | None = Field(default=None, description="for get / learn / adapt")
    mse: tuple[MsePerAxis, ...] = ()
    state: LearningState = "idle"
    message: str = ""
    archive: str | None = Field(default=None, description="export: base64 zip archive")


class LearningEvent(Message):
    skill: SkillInfo | None = None
    kind: Literal[
        "learned",
        "adapted",
        "accepted",
        "undone",
        "redone",
        "deleted",
        "imported",
        "published",
        "fetched",
        "state",
        "reset",
        "status",
        "rejected",
    ]
    state: LearningState = "idle"
    active: Name | None = Field(
        default=None,
        description="the skill commands act on now (while recording: the one being taught)",
    )
    version: VersionInfo | None = None
    message: str = Field(default="", description="what happened; for rejected: why")
    command: str | None = Field(default=None, description="the command (voice or query)")
    stamp_s: Stamp = Field(default=0.0, description="UNIX time of the event")


# ============================================================== production


#: A production run's state: ``idle`` (none yet), ``planning`` (fetching the skill and
#: planning T), ``running`` (cycles under way, or about to start), and the end states
#: ``completed`` (every cycle), ``stopped`` (halted during a cycle), ``cancelled`` (halted
#: before the robot moved: while planning or waiting to start), ``failed`` (refused or
#: could not be carried out; ``code`` and ``message`` say why).
ProductionState = Literal["idle", "planning", "running", "completed", "stopped", "cancelled",
                          "failed"]  # fmt: skip


class ProductionCommand(Message):
    """Phase 3: ``run`` a skill feed-forward, ``halt`` (stop the robot now and cancel a run
    still being planned), or ``status`` (the latest run).

    ``run`` is answered at once (state ``planning``); the plan, every cycle and the end of
    the run are published as :class:`ProductionEvent` on ``lap/<cell>/production/event``."""

    command: Literal["run", "halt", "status"] = "run"
    skill: Name | None = Field(default=None, description="required for run")
    version: int | None = Field(default=None, ge=1, description="default: the current one")
    cycles: int = Field(default=1, ge=1, le=10_000)
    speed: float | None = Field(
        default=None,
        gt=0.0,
        le=10.0,
        description="the speed-up over the demonstration's timing: each cycle takes the "
        "demonstration's duration / speed. With scaling optimal it is reached exactly by the "
        "time-optimal law with the path speed capped (never a slower cycle than asked); with "
        "uniform every time is divided by speed. A speed the limits cannot reach is refused "
        "(a failed event naming the binding limit and the fastest speed-up). Default: the "
        "fastest within the limits",
    )
    margin: float = Field(default=0.8, gt=0.0, le=1.0, description="fraction of the limits")
    scaling: Literal["optimal", "uniform"] = Field(
        default="optimal", description="the time law: time-optimal along the path, or uniform"
    )
    optimize_speed: bool = Field(
        default=True, description="false: the demonstration's own timing (speed 1, uniform)"
    )

    @model_validator(mode="after")
    def _skill(self) -> Self:
        if self.command == "run" and self.skill is None:
            raise ValueError("skill: required for run")
        return self


class ProductionEvent(Message):
    """A production run's progress on ``lap/<cell>/production/event``: ``planned`` (T is ready: its
    figures), ``cycle`` (one cycle ended: what the robot did against T), ``finished`` (the
    run ended: its state and why)."""

    run_id: Name
    kind: Literal["planned", "cycle", "finished"]
    state: ProductionState = Field(description="the run's state after this event")
    skill: Name
    version: int | None = Field(default=None, ge=1, description="None if it never got one")
    cycles: int = Field(ge=1, description="cycles asked for")
    cycles_done: int = Field(default=0, ge=0, description="cycles completed so far")
    # planned (repeated on every later event once known)
    cycle_time_s: float | None = Field(default=None, ge=0.0)
    speedup: float | None = Field(default=None, gt=0.0, description="vs the demonstration")
    max_speedup: float | None = Field(
        default=None, gt=0.0, description="the fastest the limits allow with this time law"
    )
    scaling: Literal["optimal", "uniform"] | None = None
    binding: str = Field(default="", description="the limit that binds, e.g. 'A4 velocity'")
    peak_velocity_ratio: float | None = Field(default=None, ge=0.0, description="of the limit")
    peak_acceleration_ratio: float | None = Field(default=None, ge=0.0)
    within_limits: bool | None = None
    # cycle
    cycle: int | None = Field(default=None, ge=1)
    execution_id: Name | None = Field(default=None, description="the robot's execution")
    status: Literal["completed", "stopped", "cancelled", "failed"] | None = Field(
        default=None, description="the cycle's result"
    )
    tracking_rms_mm: float | None = Field(default=None, ge=0.0)
    tracking_max_mm: float | None = Field(default=None, ge=0.0)
    # failed / stopped / cancelled
    code: ErrorCode | None = Field(
        default=None,
        description="failed: why it was refused (not_found: no such skill or version; "
        "invalid_request: a speed out of reach, limits; busy: another owner's motion runs); "
        "None when a service did not answer or the robot went away",
    )
    message: str = ""
    stamp_s: Stamp = Field(default=0.0, description="UNIX time of the event")


class ProductionReply(Message):
    """``run``: accepted (state ``planning``, the run id); ``halt``: what it stopped or
    cancelled; ``status``: the latest run (its plan once planned, the latest events)."""

    run_id: Name | None = Field(default=None, description="the run concerned (None: none yet)")
    state: ProductionState = "idle"
    execution_id: Name | None = Field(
        default=None, description="the robot execution running (halt: the one stopped)"
    )
    skill: Name | None = None
    version: int | None = None
    cycles: int = 1
    cycles_done: int = 0
    duration_s: float | None = Field(default=None, ge=0.0, description="cycle time, s")
    speedup: float | None = Field(default=None, gt=0.0, description="vs the demonstration")
    max_speedup: float | None = Field(default=None, gt=0.0)
    binding: str = Field(default="", description="the limit that binds, e.g. 'A4 velocity'")
    peak_velocity_ratio: float | None = Field(default=None, ge=0.0, description="of the limit")
    peak_acceleration_ratio: float | None = Field(default=None, ge=0.0)
    within_limits: bool | None = None
    halted: bool = Field(
        default=False,
        description="halt: something was stopped or cancelled (a moving robot, "
        "a run being planned or waiting to start)",
    )
    running: bool = Field(default=False, description="a production run is planning or running")
    message: str = Field(default="", description="e.g. 'cancelled while planning'")
    events: tuple[ProductionEvent, ...] = Field(default=(), description="status: latest events")


# ============================================================== the skill library


class LibraryPublishRequest(Message):
    """On ``lap/library/publish/<cell>/<skill>`` (only that cell's learning service may
    query it): store a release. The key's cell and skill must be the provenance's, the
    archive's SHA-256 its ``content_sha256``, its index the skill and version it names."""

    provenance: SkillProvenance
    archive: str = Field(
        max_length=(MAX_LIBRARY_ARCHIVE_BYTES + 2) // 3 * 4,
        description="base64 of the skill archive (the lineage's versions and demonstrations)",
    )


class LibraryFetchRequest(Message):
    """On ``lap/library/skills/<cell>/<skill>``: one release with its archive."""

    release: int | None = Field(default=None, ge=1, description="default: the latest")


class LibraryListRequest(Message):
    """On ``lap/library/index``: every release's provenance (no archives)."""

    source_cell: Name | None = Field(default=None, description="only this cell's")
    skill: Name | None = Field(default=None, description="only this skill")


class LibraryReply(Message):
    """The releases concerned (publish: the one stored; fetch: the one sent; index: all,
    oldest first) and, for fetch, its archive."""

    releases: tuple[SkillProvenance, ...] = ()
    archive: str | None = Field(default=None, description="fetch: base64 of the archive")
    message: str = ""


# ============================================================== replies / services


class ErrorCode(enum.StrEnum):
    INVALID_PAYLOAD = "invalid_payload"  # not JSON, wrong schema, NaN, wrong version
    OVERSIZED = "oversized"
    INVALID_REQUEST = "invalid_request"  # well-formed but unacceptable (limits, workspace)
    UNKNOWN_COMMAND = "unknown_command"
    BUSY = "busy"
    NOT_FOUND = "not_found"
    INTERNAL = "internal"


class ErrorReply(Message):
    """The payload of every error reply (Zenoh ``reply_err``)."""

    code: ErrorCode
    message: str = Field(description="names the problem, e.g. the field and why")
    field: str | None = Field(default=None, description="dotted path of the bad field, if any")
    key: str = Field(description="the key-expression that was queried")


class StatusRequest(Message):
    """Empty request (the status queryable also accepts an empty payload)."""


class StatusInfo(Message):
    name: Name
    version: str
    pid: int = Field(ge=0)
    host: str
    started_s: float = Field(description="UNIX time the service started")
    uptime_s: float = Field(ge=0.0)
    session: str | None = Field(default=None, description="LAP_SESSION")
    recordings: str | None = Field(
        default=None,
        max_length=4096,
        description="the directory this service writes its .rrd files into (<root>/<session>)",
    )
    counters: dict[str, int] = Field(
        description="received, rejected, handled, errors, dropped, per key as <key>:<counter>"
    )
    rss_bytes: int | None = Field(default=None, ge=0, description="resident memory now, bytes")
    peak_rss_bytes: int | None = Field(
        default=None, ge=0, description="largest resident memory so far, bytes"
    )


# ============================================================== registry

#: Every message model whose JSON Schema is written to ``schemas/``.
MODELS: tuple[type[BaseModel], ...] = (
    RobotState,
    ModeRequest,
    ModeReply,
    ExecuteRequest,
    ExecuteReply,
    ExecutionResult,
    StopRequest,
    StopReply,
    RecordRequest,
    RecordReply,
    OperatorScript,
    OperatorScriptReply,
    OperatorWrench,
    AudioChunk,
    SpeechCommand,
    Feedback,
    LearnRequest,
    AdaptRequest,
    GetSkillRequest,
    ListSkillsRequest,
    RecordCommand,
    RunRequest,
    ActionRequest,
    ConfigureRequest,
    DeleteSkillRequest,
    ExportSkillRequest,
    ImportSkillRequest,
    PublishSkillRequest,
    FetchSkillRequest,
    LearningCommand,
    LearningReply,
    LearningEvent,
    ProductionCommand,
    ProductionReply,
    ProductionEvent,
    LibraryPublishRequest,
    LibraryFetchRequest,
    LibraryListRequest,
    LibraryReply,
    ErrorReply,
    StatusRequest,
    StatusInfo,
)

BY_NAME: dict[str, type[BaseModel]] = {m.__name__: m for m in MODELS}

M = TypeVar("M", bound=BaseModel)


def schema_id(model: type[BaseModel]) -> str:
    """``lap.RobotState/1``: names the JSON Schema in ``schemas/`` and the Zenoh encoding."""
    return f"lap.{model.__name__}/{SCHEMA_VERSION}"


def encoding_of(model: type[BaseModel]) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_JSON.with_schema(schema_id(model))


def encode(msg: BaseModel) -> bytes:
    """UTF-8 JSON bytes, serialised straight to bytes (no intermediate str)."""
    return msg.__pydantic_serializer__.to_json(msg)


def decode(model: type[M], data: bytes) -> M:
    """Validate ``data`` into ``model``; raises :class:`pydantic.ValidationError`."""
    return model.model_validate_json(data)


def describe_error(exc: ValidationError) -> tuple[str, str | None]:
    """One line naming the first (and how many more) problems, and the dotted field path.

    A payload can hold 100,000 problems (a megabyte of unknown fields): past
    :data:`_ERRORS_AS_DICTS` the first is read from pydantic's JSON rendering without the
    inputs (15 MB and 20 ms for 100,000, against 66 MB and 130 ms as Python dicts)."""
    count = exc.error_count()
    if count == 0:
        return str(exc), None
    if count <= _ERRORS_AS_DICTS:
        first: dict[str, Any] = dict(exc.errors(include_url=False)[0])
    else:
        text = exc.json(include_url=False, include_context=False, include_input=False)
        first, _ = json.JSONDecoder().raw_decode(text, 1)  # the list's first element
    loc = [str(p) for p in first.get("loc", ()) if not _is_union_tag(p)]
    path = ".".join(loc) or None
    msg = str(first.get("msg", "invalid"))
    inp = first.get("input")
    got = ""
    if first.get("type") == "literal_error" and not isinstance(inp, dict | list):
        got = f", got {inp!r}"
    more = f" (and {count - 1} more)" if count > 1 else ""
    where = f"{path}: " if path else ""
    return f"{where}{msg}{got}{more}", path


#: Up to this many problems, they are read as Python dicts (with the input, to name a
#: wrong literal); beyond it, from JSON.
_ERRORS_AS_DICTS = 64


def _is_union_tag(part: object) -> bool:
    # A discriminated union inserts the tag (e.g. "learn") into the location.
    return isinstance(part, str) and part in _TAGS


_TAGS = {
    "learn", "adapt", "get", "list", "record", "run", "stop-record", "impedance", "position",
    "accept", "undo", "redo", "abort", "configure", "delete", "export", "import", "publish",
    "fetch",
}  # fmt: skip


def json_schema(model: type[BaseModel]) -> dict[str, Any]:
    schema = TypeAdapter(model).json_schema(mode="validation")
    out: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": schema_id(model),
    }
    out.update(schema)
    return out
