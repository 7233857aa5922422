"""Trajectories: validated arrays, and the CSV/NPZ file format of DESIGN.md.

A trajectory is ``t`` (seconds, strictly increasing) and ``y`` (metres,
shape ``(n, d)``), with optional per-sample

* ``orientation`` (n, 4): unit quaternions ``(qx, qy, qz, qw)``, scalar last
  (as scipy and ROS write them), tool frame to world; stored sign-continuous;
* ``impedance`` (n,): the sample was recorded in impedance mode (a correction);
* ``ref_t`` (n,): s, the time of the *executed* trajectory the robot was
  tracking at this sample (its own clock), non-decreasing. A correction run
  that carries it is aligned exactly, without DTW.

Files: columns are read **by header name**. CSV: ``t,x,y,z`` required;
``qx,qy,qz,qw`` optional, all four or none; ``impedance`` (0/1) and
``ref_t`` optional; any other column is refused with an error naming it.
``.npz``: arrays ``t``, ``y`` (n, 3), optionally ``orientation`` (n, 4),
``impedance``, ``ref_t``; any other array is refused.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The fewest samples a trajectory may have for learning or adaptation.
MIN_SAMPLES = 20
#: Position columns in the order they are written.
AXES = ("x", "y", "z")
#: Orientation columns (a unit quaternion, scalar last) in the order they are written.
QUATERNION = ("qx", "qy", "qz", "qw")
#: Every column a trajectory file may have, in the order they are written.
COLUMNS = ("t", *AXES, *QUATERNION, "impedance", "ref_t")
#: Arrays a trajectory ``.npz`` may hold.
NPZ_ARRAYS = ("t", "y", "orientation", "impedance", "ref_t")


class TrajectoryError(ValueError):
    """A trajectory is unusable; the message names the source, row and problem."""

    def __init__(self, problem: str, *, source: str | None = None, row: int | None = None):
        self.problem = problem
        self.source = source
        self.row = row
        where = ": ".join(p for p in (source, None if row is None else f"row {row}") if p)
        super().__init__(f"{where}: {problem}" if where else problem)


@dataclass(frozen=True)
class Trajectory:
    """A sampled Cartesian trajectory.

    Attributes
    ----------
    t : array, shape (n,)
        Sample times in seconds, strictly increasing, ``t[0] == 0``.
    y : array, shape (n, d)
        Positions in metres.
    impedance : array of bool, shape (n,), or None
        True where the sample was recorded in impedance mode.
    orientation : array, shape (n, 4), or None
        Unit quaternions (x, y, z, w), sign-continuous (:meth:`from_arrays`
        normalises and makes them so).
    ref_t : array, shape (n,), or None
        Time of the executed trajectory being tracked at each sample, s,
        non-decreasing.
    """

    t: FloatArray
    y: FloatArray
    impedance: BoolArray | None = None
    orientation: FloatArray | None = None
    ref_t: FloatArray | None = None

    def __post_init__(self) -> None:
        validate(self.t, self.y, self.impedance, self.orientation, self.ref_t)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    @property
    def dims(self) -> int:
        return int(self.y.shape[1])

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def has_orientation(self) -> bool:
        return self.orientation is not None

    def replace(self, **changes: object) -> Trajectory:
        """A copy with some fields changed (validated again)."""
        import dataclasses

        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    @classmethod
    def from_arrays(
        cls,
        t: NDArray[np.floating] | list[float],
        y: NDArray[np.floating] | list[list[float]],
        impedance: NDArray[np.bool_] | NDArray[np.integer] | list[int] | None = None,
        *,
        orientation: NDArray[np.floating] | list[list[float]] | None = None,
        ref_t: NDArray[np.floating] | list[float] | None = None,
        source: str | None = None,
    ) -> Trajectory:
        """Validate and copy; times are shifted so that the first sample is at 0 s.

        Quaternions within :data:`~lap_common.core.rotation.UNIT_TOLERANCE` of
        unit norm are normalised and made sign-continuous; others are refused.
        """
        from lap_common.core.rotation import sign_continuous

        t_arr = np.array(t, dtype=np.float64)
        y_arr = np.array(y, dtype=np.float64)
        if y_arr.ndim == 1:
            y_arr = y_arr[:, None]
        imp = None if impedance is None else np.asarray(impedance).astype(bool)
        quat = None if orientation is None else np.array(orientation, dtype=np.float64)
        ref = None if ref_t is None else np.array(ref_t, dtype=np.float64)
        try:
            validate(t_arr, y_arr, imp, quat, ref)
        except TrajectoryError as exc:
            raise TrajectoryError(exc.problem, source=source, row=exc.row) from None
        if quat is not None:
            quat = sign_continuous(quat / np.linalg.norm(quat, axis=1, keepdims=True))
        return cls(t_arr - t_arr[0], y_arr, imp, quat, ref)


def validate(
    t: FloatArray,
    y: FloatArray,
    impedance: BoolArray | None = None,
    orientation: FloatArray | None = None,
    ref_t: FloatArray | None = None,
) -> None:
    """Raise :class:`TrajectoryError` naming the first problem found.

    Rows are numbered from 1 for the first data sample (as a spreadsheet
    would show them below the header).
    """
    if t.ndim != 1:
        raise TrajectoryError(f"time must be one-dimensional, got shape {t.shape}")
    if y.ndim != 2 or y.shape[0] != t.shape[0]:
        raise TrajectoryError(f"positions must have shape ({t.shape[0]}, d), got {y.shape}")
    if y.shape[1] < 1:
        raise TrajectoryError("no position columns")
    if t.shape[0] < MIN_SAMPLES:
        raise TrajectoryError(f"{t.shape[0]} samples; the method needs at least {MIN_SAMPLES}")
    bad_t = ~np.isfinite(t)
    if bad_t.any():
        row = int(np.argmax(bad_t))
        raise TrajectoryError(f"time is {float(t[row])}, not a finite number", row=row + 1)
    bad_y = ~np.isfinite(y)
    if bad_y.any():
        row, col = (int(v) for v in np.argwhere(bad_y)[0])
        name = AXES[col] if col < len(AXES) else f"column {col + 1}"
        raise TrajectoryError(f"{name} is {float(y[row, col])}, not a finite number", row=row + 1)
    dt = np.diff(t)
    if (dt <= 0).any():
        row = int(np.argmax(dt <= 0)) + 1
        raise TrajectoryError(
            f"time {float(t[row]):g} s does not increase (previous sample {float(t[row - 1]):g} s)",
            row=row + 1,
        )
    if impedance is not None and impedance.shape != t.shape:
        raise TrajectoryError(f"impedance flags must have shape {t.shape}, got {impedance.shape}")
    if orientation is not None:
        _validate_orientation(orientation, t.shape[0])
    if ref_t is not None:
        _validate_ref_t(ref_t, t.shape[0])


def _validate_orientation(q: FloatArray, n: int) -> None:
    from lap_common.core.rotation import UNIT_TOLERANCE, ZERO_NORM

    if q.shape != (n, 4):
        raise TrajectoryError(
            f"orientation must have shape ({n}, 4) (qx, qy, qz, qw), got {q.shape}"
        )
    bad = ~np.isfinite(q)
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        raise TrajectoryError(
            f"{QUATERNION[col]} is {float(q[row, col])}, not a finite number", row=row + 1
        )
    norm = np.linalg.norm(q, axis=1)
    zero = norm < ZERO_NORM
    if zero.any():
        row = int(np.argmax(zero))
        raise TrajectoryError("the quaternion is zero (qx, qy, qz, qw all 0)", row=row + 1)
    off = np.abs(norm - 1.0) > UNIT_TOLERANCE
    if off.any():
        row = int(np.argmax(off))
        raise TrajectoryError(
            f"the quaternion has norm {float(norm[row]):.6g}, not a unit quaternion "
            f"(tolerance {UNIT_TOLERANCE:g})",
            row=row + 1,
        )


def _validate_ref_t(ref_t: FloatArray, n: int) -> None:
    if ref_t.shape != (n,):
        raise TrajectoryError(f"ref_t must have shape ({n},), got {ref_t.shape}")
    bad = ~np.isfinite(ref_t)
    if bad.any():
        row = int(np.argmax(bad))
        raise TrajectoryError(f"ref_t is {float(ref_t[row])}, not a finite number", row=row + 1)
    if (ref_t < 0).any():
        row = int(np.argmax(ref_t < 0))
        raise TrajectoryError(f"ref_t is {float(ref_t[row]):g} s, negative", row=row + 1)
    back = np.diff(ref_t) < 0
    if back.any():
        row = int(np.argmax(back)) + 1
        raise TrajectoryError(
            f"ref_t {float(ref_t[row]):g} s goes back "
            f"(previous sample {float(ref_t[row - 1]):g} s)",
            row=row + 1,
        )


def is_uniform(t: FloatArray, rtol: float = 1e-6) -> bool:
    """True when the sample spacing is constant within ``rtol``."""
    dt = np.diff(t)
    return bool(np.all(np.abs(dt - dt.mean()) <= rtol * dt.mean()))


def resample_uniform(traj: Trajectory, n: int | None = None) -> Trajectory:
    """Linearly resample onto a uniform grid with ``n`` samples (default: same count).

    Impedance flags are taken from the nearest original sample; orientations
    are interpolated on the sphere (:func:`~lap_common.core.rotation.nlerp_resample`),
    ``ref_t`` linearly.
    """
    from lap_common.core.rotation import nlerp_resample

    n = traj.n if n is None else n
    t_new = np.linspace(0.0, traj.duration_s, n)
    if n == traj.n and is_uniform(traj.t):
        return Trajectory(t_new, traj.y.copy(), traj.impedance, traj.orientation, traj.ref_t)
    y_new = np.empty((n, traj.dims))
    for j in range(traj.dims):
        y_new[:, j] = np.interp(t_new, traj.t, traj.y[:, j])
    imp = None
    if traj.impedance is not None:
        idx = np.clip(np.searchsorted(traj.t, t_new), 1, traj.n - 1)
        nearer_left = (t_new - traj.t[idx - 1]) < (traj.t[idx] - t_new)
        imp = traj.impedance[np.where(nearer_left, idx - 1, idx)]
    quat = None if traj.orientation is None else nlerp_resample(t_new, traj.t, traj.orientation)
    ref = None if traj.ref_t is None else np.interp(t_new, traj.t, traj.ref_t)
    return Trajectory(t_new, y_new, imp, quat, ref)


# ---------------------------------------------------------------- file I/O


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a ``.csv`` or ``.npz`` trajectory file (columns: see the module docstring).

    Raises :class:`TrajectoryError` with the file, row and problem for every
    kind of bad input: missing file, empty or binary file, missing or unknown
    column, three of the four quaternion columns, non-numeric or non-finite
    value, zero or non-unit quaternion, non-increasing time, too few rows.
    """
    path = Path(path)
    src = str(path)
    if not path.exists():
        raise TrajectoryError("file does not exist", source=src)
    if not path.is_file():
        raise TrajectoryError("not a regular file", source=src)
    if path.suffix.lower() == ".npz":
        return _read_npz(path)
    raw = path.read_bytes()
    if not raw.strip():
        raise TrajectoryError("file is empty", source=src)
    if b"\x00" in raw[:4096]:
        raise TrajectoryError("binary file, expected CSV text with header t,x,y,z", source=src)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise TrajectoryError(
            f"not UTF-8 text (byte {exc.start}); expected CSV with header t,x,y,z", source=src
        ) from None
    return parse_csv(text, source=src)


def _check_header(header: list[str], source: str) -> None:
    """Refuse a header that lacks t,x,y,z, has an unknown or repeated column, or 1-3 of qx..qw."""
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise TrajectoryError(f"duplicate column {dupes[0]!r}", source=source, row=0)
    for h in header:
        if h not in COLUMNS:
            raise TrajectoryError(
                f"unknown column {h!r} (columns are t,x,y,z, optional qx,qy,qz,qw, "
                "impedance, ref_t)",
                source=source,
                row=0,
            )
    for required in ("t", *AXES):
        if required not in header:
            raise TrajectoryError(
                f"missing column {required!r} (header is {','.join(header)!r}; expected t,x,y,z)",
                source=source,
                row=0,
            )
    present = [c for c in QUATERNION if c in header]
    if 0 < len(present) < len(QUATERNION):
        missing = [c for c in QUATERNION if c not in header]
        raise TrajectoryError(
            f"orientation needs all four columns qx,qy,qz,qw; {','.join(missing)} missing",
            source=source,
            row=0,
        )


def parse_csv(text: str, *, source: str = "<csv>") -> Trajectory:
    """Parse CSV text in the trajectory format (see :func:`read_trajectory`)."""
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    if not rows:
        raise TrajectoryError("file is empty", source=source)
    header = [c.strip().lower() for c in rows[0]]
    _check_header(header, source)
    col = {h: i for i, h in enumerate(header)}
    n = len(rows) - 1
    values = np.empty((n, len(header)))
    for r, row in enumerate(rows[1:]):
        line = r + 1
        if len(row) != len(header):
            raise TrajectoryError(
                f"{len(row)} values, the header has {len(header)}", source=source, row=line
            )
        for j, cell in enumerate(row):
            values[r, j] = _number(cell, header[j], source, line)
    imp = None
    if "impedance" in col:
        flags = values[:, col["impedance"]]
        bad = (flags != 0.0) & (flags != 1.0)
        if bad.any():
            r = int(np.argmax(bad))
            raise TrajectoryError(
                f"impedance is {rows[r + 1][col['impedance']].strip()!r}, expected 0 or 1",
                source=source,
                row=r + 1,
            )
        imp = flags == 1.0
    quat = values[:, [col[c] for c in QUATERNION]] if "qw" in col else None
    ref = values[:, col["ref_t"]] if "ref_t" in col else None
    return Trajectory.from_arrays(
        values[:, col["t"]],
        values[:, [col[a] for a in AXES]],
        imp,
        orientation=quat,
        ref_t=ref,
        source=source,
    )


def _number(cell: str, column: str, source: str, row: int) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise TrajectoryError(
            f"{column} is {cell.strip()!r}, not a number", source=source, row=row
        ) from None
    if not math.isfinite(value):
        raise TrajectoryError(
            f"{column} is {cell.strip()!r}, not a finite number", source=source, row=row
        )
    return value


def _read_npz(path: Path) -> Trajectory:
    src = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise TrajectoryError(f"not a readable .npz file ({exc})", source=src) from None
    for key in arrays:
        if key not in NPZ_ARRAYS:
            raise TrajectoryError(
                f"unknown array {key!r} (arrays are t, y, optional orientation, impedance, ref_t)",
                source=src,
            )
    for key in ("t", "y"):
        if key not in arrays:
            raise TrajectoryError(f"missing array {key!r} (expected t, y[, impedance])", source=src)
    try:
        t = arrays["t"].astype(np.float64)
        y = arrays["y"].astype(np.float64)
        quat = arrays["orientation"].astype(np.float64) if "orientation" in arrays else None
        ref = arrays["ref_t"].astype(np.float64) if "ref_t" in arrays else None
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"arrays are not numeric ({exc})", source=src) from None
    if y.ndim == 2 and y.shape[1] != len(AXES):
        raise TrajectoryError(
            f"y has {y.shape[1]} columns; a trajectory file holds x, y, z", source=src
        )
    return Trajectory.from_arrays(
        t, y, arrays.get("impedance"), orientation=quat, ref_t=ref, source=src
    )


def write_trajectory(path: str | Path, traj: Trajectory, *, precision: int = 9) -> None:
    """Write ``traj`` as CSV (``t,x,y,z[,qx,qy,qz,qw][,impedance][,ref_t]``) or ``.npz``.

    The file is written to a temporary name and renamed, so a reader never
    sees a half-written file. Only 3-D positions can be written.
    """
    path = Path(path)
    if traj.dims != len(AXES):
        raise TrajectoryError(
            f"{traj.dims} position columns; a trajectory file holds x, y, z", source=str(path)
        )
    tmp = path.with_name(f".{path.name}.tmp")
    if path.suffix.lower() == ".npz":
        arrays: dict[str, NDArray[np.generic]] = {"t": traj.t, "y": traj.y}
        if traj.orientation is not None:
            arrays["orientation"] = traj.orientation
        if traj.impedance is not None:
            arrays["impedance"] = traj.impedance.astype(np.uint8)
        if traj.ref_t is not None:
            arrays["ref_t"] = traj.ref_t
        with tmp.open("wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
    else:
        header = ["t", *AXES]
        cols: list[NDArray[np.generic]] = [traj.t, *traj.y.T]
        fmt = [f"%.{precision}g"] * (1 + traj.dims)
        if traj.orientation is not None:
            header += QUATERNION
            cols += list(traj.orientation.T)
            fmt += [f"%.{max(precision, 12)}g"] * 4
        if traj.impedance is not None:
            header.append("impedance")
            cols.append(traj.impedance.astype(np.int64))
            fmt.append("%d")
        if traj.ref_t is not None:
            header.append("ref_t")
            cols.append(traj.ref_t)
            fmt.append(f"%.{precision}g")
        np.savetxt(
            tmp, np.column_stack(cols), delimiter=",", header=",".join(header), comments="", fmt=fmt
        )
    tmp.replace(path)
