"""What the robot did: TCP samples of a demonstration, and of each execution.

A sample is the TCP's position, its orientation (a unit quaternion, scalar last
``(x, y, z, w)``, as trajectories carry it; MuJoCo and RobotState write ``(w, x, y,
z)``), the impedance flag and, while an execution runs, ``ref_t``: the time on the
executed trajectory's own clock (before its speed scale) that the controller was
tracking at that sample. Two streams of the same 500 Hz samples: the recording an
operator starts and stops (a free-drive demonstration, a correction run) and the samples
of the running execution (from the end of its approach), which go with its result. Both are
bounded: a recording keeps its first :data:`MAX_RECORDING_S`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A recording keeps at most this long (the first 15 minutes), s: bounded memory.
MAX_RECORDING_S = 900.0

#: (t s, position m, orientation x y z w, impedance, ref_t s or -1 outside an execution)
Sample = tuple[float, list[float], list[float], bool, float]


@dataclass(frozen=True)
class Recording:
    """TCP samples: t (n,) s from the first sample, y (n, 3) m, impedance (n,) bool,
    orientation (n, 4) unit quaternions (x, y, z, w), ref_t (n,) s (an execution's samples:
    the time on its trajectory's clock tracked at each; None for an operator's recording)."""

    t: np.ndarray
    y: np.ndarray
    impedance: np.ndarray
    orientation: np.ndarray | None = None
    ref_t: np.ndarray | None = None


@dataclass(frozen=True)
class Finished:
    """An execution that ended, and what the robot did.

    status : completed | stopped | cancelled (never started) | failed (could not start)
    message : why, when not completed ("pre-empted by B", "switched to free-drive: ...")
    """

    execution_id: str
    status: str
    executed: Recording
    message: str = ""


def to_recording(samples: list[Sample], with_ref_t: bool = False) -> Recording:
    if not samples:
        return Recording(np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros((0, 4)),
                         np.zeros(0) if with_ref_t else None)  # fmt: skip
    t = np.array([s[0] for s in samples])
    return Recording(
        t - t[0],
        np.array([s[1] for s in samples]),
        np.array([s[3] for s in samples], dtype=bool),
        np.array([s[2] for s in samples]),
        np.array([s[4] for s in samples]) if with_ref_t else None,
    )


class Recorder:
    """The operator's recording (start/stop) and the running execution's samples."""

    def __init__(self, max_samples: int) -> None:
        self.max_samples = max_samples
        self._recording: list[Sample] | None = None
        self._executed: list[Sample] = []

    @property
    def recording(self) -> bool:
        return self._recording is not None

    def start(self) -> None:
        self._recording = []

    def stop(self) -> Recording:
        """The samples since :meth:`start` (empty if it was not called)."""
        samples, self._recording = self._recording or [], None
        return to_recording(samples)

    def sample(
        self,
        t: float,
        x: np.ndarray,
        quat: list[float],
        impedance: bool,
        executing: bool,
        ref_t: float = -1.0,
    ) -> None:
        """One TCP sample at time ``t`` s, ``x`` (3,) m, orientation ``quat`` (x, y, z, w);
        ``executing``: part of the running execution's result, tracking ``ref_t`` s of its
        trajectory's clock."""
        sample = (t, x.tolist(), quat, impedance, ref_t)
        rec = self._recording
        if rec is not None and len(rec) < self.max_samples:
            rec.append(sample)
        if executing:
            self._executed.append(sample)

    def take_executed(self) -> Recording:
        """The running execution's samples so far; the next execution starts empty."""
        samples, self._executed = self._executed, []
        return to_recording(samples, with_ref_t=True)
