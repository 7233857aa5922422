"""Error measures of the paper's Tables 1-2, and the smoothness of a splice."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def mse_mm2(a: FloatArray, b: FloatArray, mask: BoolArray | None = None) -> FloatArray:
    """Mean squared error per axis in mm² between ``a`` and ``b`` (n, d) in metres.

    ``mask`` (n,) restricts the mean to some samples (the adapted segment).
    """
    diff = (a - b) * 1000.0
    if mask is not None:
        diff = diff[mask]
    if diff.shape[0] == 0:
        raise ValueError("no samples to compare")
    out: FloatArray = np.mean(diff * diff, axis=0)
    return out


def deviation_mm(
    a: FloatArray, b: FloatArray, mask: BoolArray | None = None
) -> tuple[float, float]:
    """RMS and maximum of the Euclidean distance between ``a`` and ``b`` (n, d), mm.

    Returns (0, 0) when ``mask`` selects nothing.
    """
    dist = np.linalg.norm(a - b, axis=1) * 1000.0
    if mask is not None:
        dist = dist[mask]
    if dist.size == 0:
        return 0.0, 0.0
    return float(np.sqrt(np.mean(dist * dist))), float(dist.max())


def jumps_at(signal: FloatArray, cuts: list[int]) -> float:
    """Largest change of ``signal`` (n, d) between samples ``c - 1`` and ``c`` over ``cuts``.

    Applied to a rollout's velocity and acceleration at the cuts of a splice
    it measures a discontinuity; for a smooth signal it is of the order of
    the next derivative times the sampling interval.
    """
    valid = [c for c in cuts if 0 < c < signal.shape[0]]
    if not valid:
        return 0.0
    idx = np.asarray(valid)
    return float(np.abs(signal[idx] - signal[idx - 1]).max())
