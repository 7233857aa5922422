"""Trajectories: validated arrays, and the CSV/NPZ file format of DESIGN.md.

A trajectory is ``t`` (seconds, strictly increasing) and ``y`` (metres,
shape ``(n, d)``), with an optional per-sample ``impedance`` flag (the sample
was recorded in impedance mode, i.e. during a correction).

Files: CSV with header ``t,x,y,z`` (any number of position columns after
``t``; ``impedance`` may be present as 0/1). ``.npz`` with arrays ``t``,
``y`` and optionally ``impedance``.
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
    """

    t: FloatArray
    y: FloatArray
    impedance: BoolArray | None = None

    def __post_init__(self) -> None:
        validate(self.t, self.y, self.impedance)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    @property
    def dims(self) -> int:
        return int(self.y.shape[1])

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    @classmethod
    def from_arrays(
        cls,
        t: NDArray[np.floating] | list[float],
        y: NDArray[np.floating] | list[list[float]],
        impedance: NDArray[np.bool_] | NDArray[np.integer] | list[int] | None = None,
        *,
        source: str | None = None,
    ) -> Trajectory:
        """Validate and copy; times are shifted so that the first sample is at 0 s."""
        t_arr = np.array(t, dtype=np.float64)
        y_arr = np.array(y, dtype=np.float64)
        if y_arr.ndim == 1:
            y_arr = y_arr[:, None]
        imp = None if impedance is None else np.asarray(impedance).astype(bool)
        try:
            validate(t_arr, y_arr, imp)
        except TrajectoryError as exc:
            raise TrajectoryError(exc.problem, source=source, row=exc.row) from None
        return cls(t_arr - t_arr[0], y_arr, imp)


def validate(t: FloatArray, y: FloatArray, impedance: BoolArray | None = None) -> None:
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


def is_uniform(t: FloatArray, rtol: float = 1e-6) -> bool:
    """True when the sample spacing is constant within ``rtol``."""
    dt = np.diff(t)
    return bool(np.all(np.abs(dt - dt.mean()) <= rtol * dt.mean()))


def resample_uniform(traj: Trajectory, n: int | None = None) -> Trajectory:
    """Linearly resample onto a uniform grid with ``n`` samples (default: same count).

    Impedance flags are taken from the nearest original sample.
    """
    n = traj.n if n is None else n
    t_new = np.linspace(0.0, traj.duration_s, n)
    if n == traj.n and is_uniform(traj.t):
        return Trajectory(t_new, traj.y.copy(), traj.impedance)
    y_new = np.empty((n, traj.dims))
    for j in range(traj.dims):
        y_new[:, j] = np.interp(t_new, traj.t, traj.y[:, j])
    imp = None
    if traj.impedance is not None:
        idx = np.clip(np.searchsorted(traj.t, t_new), 1, traj.n - 1)
        nearer_left = (t_new - traj.t[idx - 1]) < (traj.t[idx] - t_new)
        imp = traj.impedance[np.where(nearer_left, idx - 1, idx)]
    return Trajectory(t_new, y_new, imp)


# ---------------------------------------------------------------- file I/O


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a ``.csv`` (``t,x,y,z[,impedance]``) or ``.npz`` trajectory file.

    Raises :class:`TrajectoryError` with the file, row and problem for every
    kind of bad input: missing file, empty or binary file, missing ``t``
    column, non-numeric or non-finite value, non-increasing time, too few rows.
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


def parse_csv(text: str, *, source: str = "<csv>") -> Trajectory:
    """Parse CSV text in the trajectory format (see :func:`read_trajectory`)."""
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    if not rows:
        raise TrajectoryError("file is empty", source=source)
    header = [c.strip().lower() for c in rows[0]]
    if "t" not in header:
        raise TrajectoryError(
            f"missing column 't' (header is {','.join(header)!r}; expected t,x,y,z)",
            source=source,
            row=0,
        )
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise TrajectoryError(f"duplicate column {dupes[0]!r}", source=source, row=0)
    pos_cols = [i for i, h in enumerate(header) if h not in ("t", "impedance")]
    if not pos_cols:
        raise TrajectoryError("no position columns (expected t,x,y,z)", source=source, row=0)
    missing_axes = [a for a in AXES if a not in header]
    if len(pos_cols) >= len(AXES) and missing_axes:
        raise TrajectoryError(f"missing column {missing_axes[0]!r}", source=source, row=0)
    t_col = header.index("t")
    imp_col = header.index("impedance") if "impedance" in header else None
    n = len(rows) - 1
    t = np.empty(n)
    y = np.empty((n, len(pos_cols)))
    imp = np.zeros(n, dtype=bool) if imp_col is not None else None
    for r, row in enumerate(rows[1:]):
        line = r + 1
        if len(row) != len(header):
            raise TrajectoryError(
                f"{len(row)} values, the header has {len(header)}", source=source, row=line
            )
        t[r] = _number(row[t_col], "t", source, line)
        for j, c in enumerate(pos_cols):
            y[r, j] = _number(row[c], header[c], source, line)
        if imp is not None and imp_col is not None:
            flag = _number(row[imp_col], "impedance", source, line)
            if flag not in (0.0, 1.0):
                raise TrajectoryError(
                    f"impedance is {row[imp_col].strip()!r}, expected 0 or 1",
                    source=source,
                    row=line,
                )
            imp[r] = flag == 1.0
    return Trajectory.from_arrays(t, y, imp, source=source)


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
    for key in ("t", "y"):
        if key not in arrays:
            raise TrajectoryError(f"missing array {key!r} (expected t, y[, impedance])", source=src)
    try:
        t = arrays["t"].astype(np.float64)
        y = arrays["y"].astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise TrajectoryError(f"arrays are not numeric ({exc})", source=src) from None
    return Trajectory.from_arrays(t, y, arrays.get("impedance"), source=src)


def write_trajectory(path: str | Path, traj: Trajectory, *, precision: int = 9) -> None:
    """Write ``traj`` as CSV (``t,x,y,z[,impedance]``) or, for ``.npz``, as arrays.

    The file is written to a temporary name and renamed, so a reader never
    sees a half-written file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    if path.suffix.lower() == ".npz":
        with tmp.open("wb") as fh:
            if traj.impedance is None:
                np.savez(fh, t=traj.t, y=traj.y)
            else:
                np.savez(fh, t=traj.t, y=traj.y, impedance=traj.impedance.astype(np.uint8))
    else:
        names = [AXES[j] if j < len(AXES) else f"q{j}" for j in range(traj.dims)]
        header = ["t", *names] + (["impedance"] if traj.impedance is not None else [])
        cols: list[NDArray[np.generic]] = [traj.t, *traj.y.T]
        fmt = [f"%.{precision}g"] * (1 + traj.dims)
        if traj.impedance is not None:
            cols.append(traj.impedance.astype(np.int64))
            fmt.append("%d")
        np.savetxt(
            tmp, np.column_stack(cols), delimiter=",", header=",".join(header), comments="", fmt=fmt
        )
    tmp.replace(path)
