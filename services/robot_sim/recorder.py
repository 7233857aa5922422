"""What the robot did: TCP samples of a demonstration, and of each execution.

Two streams of the same 500 Hz samples: the recording an operator starts and stops
(a free-drive demonstration, a correction run) and the samples of the running
execution (from the end of its approach), which go with its result. Both are
bounded: a recording keeps its first :data:`MAX_RECORDING_S`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A recording keeps at most this long (the first 15 minutes), s: bounded memory.
MAX_RECORDING_S = 900.0

Sample = tuple[float, list[float], bool]


@dataclass(frozen=True)
class Recording:
    """TCP samples: t (n,) s from the first sample, y (n, 3) m, impedance (n,) bool."""

    t: np.ndarray
    y: np.ndarray
    impedance: np.ndarray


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


def to_recording(samples: list[Sample]) -> Recording:
    if not samples:
        return Recording(np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=bool))
    t = np.array([s[0] for s in samples])
    return Recording(
        t - t[0], np.array([s[1] for s in samples]), np.array([s[2] for s in samples], dtype=bool)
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

    def sample(self, t: float, x: np.ndarray, impedance: bool, executing: bool) -> None:
        """One TCP sample at time ``t`` s, ``x`` (3,) m; ``executing``: part of the
        running execution's result."""
        sample = (t, x.tolist(), impedance)
        rec = self._recording
        if rec is not None and len(rec) < self.max_samples:
            rec.append(sample)
        if executing:
            self._executed.append(sample)

    def take_executed(self) -> Recording:
        """The running execution's samples so far; the next execution starts empty."""
        samples, self._executed = self._executed, []
        return to_recording(samples)
