"""DTW alignment recovers known time warps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lap_common.core.alignment import align, retime_linear
from lap_common.core.dmp import min_jerk
from lap_common.core.examples import CorrectionSpec, EightSpec, eight_correction, eight_demo


def _curve(s: np.ndarray) -> np.ndarray:
    """A 3-D curve without self-intersections near in time (so the warp is unique)."""
    return np.column_stack([np.sin(3 * s), np.cos(2 * s), s]) * 0.1


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(200, 6000),
    ratio=st.floats(0.5, 2.5),
    strength=st.floats(0.0, 0.15),
    phase=st.floats(0, 2 * np.pi),
)
def test_alignment_recovers_a_known_time_warp(
    n: int, ratio: float, strength: float, phase: float
) -> None:
    ref_s = np.linspace(0.0, 2 * np.pi, n)
    m = max(50, int(n * ratio))
    q = np.linspace(0.0, 1.0, m)
    # a smooth monotone warp w: query sample k shows the curve at 2 pi w(q_k)
    warp = q + strength * np.sin(2 * np.pi * q + phase) * np.sin(np.pi * q) / (2 * np.pi)
    assert np.all(np.diff(warp) > 0)
    query = _curve(2 * np.pi * warp)
    result = align(_curve(ref_s), query)
    # the query index matched to each reference sample is w^-1(ref_s / 2 pi)
    truth = np.interp(ref_s / (2 * np.pi), warp, np.arange(m))
    step = 1.0 + 1.0 / ratio  # one sample of either series
    assert np.abs(result.query_index - truth).max() < 2 * step
    assert np.all(np.diff(result.query_index) >= 0)
    # positions to within a sample or so of the coarser series (DTW quantises
    # time to samples; the worst case is at the ends, where the path is pinned)
    ref = _curve(ref_s)
    spacing = max(np.linalg.norm(np.diff(a, axis=0), axis=1).max() for a in (ref, query))
    err = np.linalg.norm(result.aligned - ref, axis=1)
    assert err.max() < 1.5 * spacing
    assert np.sqrt(np.mean(err**2)) < 0.1 * spacing  # sub-sample where the shapes agree


def test_alignment_of_a_slowed_correction_run_at_another_rate() -> None:
    spec = EightSpec(duration_s=20.0, rate_hz=1000.0)
    ref = eight_demo(spec).y
    d2, intended = eight_correction(spec, CorrectionSpec(rate_hz=500.0, noise_m=0.0))
    assert d2.n > ref.shape[0] / 2 * 1.1  # longer than L1 in time
    result = align(ref, d2.y)
    outside = ~(d2.impedance[np.clip(np.round(result.query_index).astype(int), 0, d2.n - 1)])
    # where the operator did not correct, DTW maps D2 onto L1's timing exactly
    err = np.linalg.norm(result.aligned - intended.y, axis=1)
    assert err[outside].max() < 2e-4
    # inside, a linear retiming recovers the operator's path on L1's timing
    i0, i1 = np.flatnonzero(~outside)[[0, -1]]
    retimed = retime_linear(result, d2.y, int(i0), int(i1))
    err = np.linalg.norm(retimed.aligned - intended.y, axis=1)
    assert err.max() < 1.5e-3
    assert np.sqrt(np.mean(err**2)) < 3e-4


def test_mismatched_dimensions_are_named() -> None:
    with pytest.raises(ValueError, match="same dims"):
        align(np.zeros((100, 3)), np.zeros((100, 2)))


def test_min_jerk_is_rest_to_rest() -> None:
    b, b1, b2 = min_jerk(np.array([0.0, 1.0, -1.0, 2.0]))
    np.testing.assert_allclose(b, [0, 1, 0, 1])
    np.testing.assert_allclose(b1, 0)
    np.testing.assert_allclose(b2, 0)
