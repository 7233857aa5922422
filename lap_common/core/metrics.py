"""Error measures of the paper's Tables 1-2, and the smoothness of a splice."""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class AngleStats:
    """Geodesic angle statistics, degrees: mean, root mean square and maximum."""

    mean: float
    rms: float
    max: float

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "rms": self.rms, "max": self.max}


def angle_stats(angle_deg: FloatArray) -> AngleStats:
    """Statistics of angles (n,), degrees; all 0 when there are none."""
    if angle_deg.size == 0:
        return AngleStats(0.0, 0.0, 0.0)
    return AngleStats(
        float(angle_deg.mean()), float(np.sqrt(np.mean(angle_deg**2))), float(angle_deg.max())
    )


@dataclass(frozen=True)
class OrientationMetrics:
    """Orientation errors of an adaptation, geodesic angles in degrees.

    before_full / before_segment : L(n) vs the aligned D2, whole run and segment;
    after_full / after_segment : L(n+1) vs the aligned D2; drift_outside :
    L(n+1) vs L(n) outside the segment (0 to machine precision for the smooth splice).
    """

    before_full: AngleStats
    before_segment: AngleStats
    after_full: AngleStats
    after_segment: AngleStats
    drift_outside: AngleStats

    def as_dict(self) -> dict[str, dict[str, float]]:
        """``{"L1_vs_D2": {"full", "segment"}, "L2_vs_D2": ..., "drift_outside"}`` in degrees."""
        return {
            "L1_vs_D2_full": self.before_full.as_dict(),
            "L1_vs_D2_segment": self.before_segment.as_dict(),
            "L2_vs_D2_full": self.after_full.as_dict(),
            "L2_vs_D2_segment": self.after_segment.as_dict(),
            "drift_outside": self.drift_outside.as_dict(),
        }


def orientation_metrics(
    before: FloatArray, after: FloatArray, d2: FloatArray, inside: BoolArray
) -> OrientationMetrics:
    """Errors of L(n) ``before`` and L(n+1) ``after`` vs D2 ``d2`` (each (n, 4)), degrees.

    ``inside`` (n,) marks the segment.
    """
    from lap_common.core.rotation import geodesic_deg

    e_before, e_after = geodesic_deg(before, d2), geodesic_deg(after, d2)
    drift = geodesic_deg(after, before)
    return OrientationMetrics(
        before_full=angle_stats(e_before),
        before_segment=angle_stats(e_before[inside]),
        after_full=angle_stats(e_after),
        after_segment=angle_stats(e_after[inside]),
        drift_outside=angle_stats(drift[~inside]),
    )
