"""Dynamic Time Warping alignment of a correction run D2 onto L1's time base.

D2 may be much longer than L1 (the robot slows down in impedance mode) and
sampled at another rate. A full DTW of 20 000 x 40 000 samples costs seconds
and gigabytes; a Sakoe-Chiba band around the diagonal does not help because
the slow-down moves the path far off the diagonal. So the alignment is
multiscale (like FastDTW, but every level is an exact, banded DTW computed by
dtaidistance's C implementation, ``use_c=True``):

1. both series are block-averaged by a factor (8) until short (<= 500
   samples) and aligned there with an unconstrained DTW;
2. going back up one level at a time, the query is pre-warped onto the
   reference's time base by the coarser map, so the remaining warp is close
   to the diagonal, and a DTW in a narrow band (factor + 4 samples) refines it.

Finally each reference point is projected onto the query's polyline next to
its match, which turns DTW's whole-sample matches into sub-sample ones. The
result is a monotone map from each reference sample to a fractional index of
the query, and the query resampled onto the reference's grid.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from dtaidistance import dtw_ndim
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Series at most this long are aligned with an unconstrained DTW.
BASE_LENGTH = 500
#: Decimation factor between levels.
FACTOR = 8


@dataclass(frozen=True)
class Alignment:
    """Query (D2) mapped onto the reference's (L1's) samples.

    query_index : (n,) fractional index into the query for each reference sample,
        non-decreasing.
    aligned : (n, d) the query's positions at those indices.
    """

    query_index: FloatArray
    aligned: FloatArray


def _block_mean(y: FloatArray, q: int) -> FloatArray:
    n = (y.shape[0] // q) * q
    head: FloatArray = y[:n].reshape(-1, q, y.shape[1]).mean(axis=1)
    if n == y.shape[0]:
        return head
    return np.vstack([head, y[n:].mean(axis=0, keepdims=True)])


def _block_centres(n: int, q: int) -> FloatArray:
    """Centres (fractional sample index) of the blocks of :func:`_block_mean`."""
    starts = np.arange(0, n, q, dtype=np.float64)
    ends = np.minimum(starts + q, n)
    out: FloatArray = (starts + ends - 1.0) / 2.0
    return out


def _dtw_map(ref: FloatArray, query: FloatArray, window: int | None) -> FloatArray:
    """Mean matched query index for every reference index (exact DTW in C)."""
    pairs = dtw_ndim.warping_path(
        np.ascontiguousarray(ref), np.ascontiguousarray(query), window=window, use_c=True
    )
    # a list of (i, j) tuples from C: fromiter is 4x faster than np.asarray
    path = np.fromiter(itertools.chain.from_iterable(pairs), np.intp, 2 * len(pairs))
    i, j = path[0::2], path[1::2]
    count = np.bincount(i, minlength=ref.shape[0])
    mean = np.bincount(i, weights=j, minlength=ref.shape[0]) / count
    return _unstair(mean)


def _unstair(index: FloatArray) -> FloatArray:
    """Sub-sample map from a staircase one.

    Where the reference is sampled more densely than the query, DTW matches
    runs of reference samples to one query sample; interpolating linearly
    between the centres of the runs restores the sub-sample timing.
    """
    change = np.flatnonzero(np.diff(index)) + 1
    if change.size == 0:
        return index
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [index.size]])
    centres = (starts + ends - 1) / 2.0
    out: FloatArray = np.interp(np.arange(index.size), centres, index[starts])
    return out


def resample_at(y: FloatArray, index: FloatArray) -> FloatArray:
    """Linear interpolation of ``y`` (m, d) at fractional indices ``index`` (n,) → (n, d)."""
    idx = np.clip(index, 0.0, y.shape[0] - 1.0)
    lo = np.minimum(idx.astype(np.intp), y.shape[0] - 2)
    frac = (idx - lo)[:, None]
    out: FloatArray = y[lo] * (1.0 - frac) + y[lo + 1] * frac
    return out


def warp_index(ref: FloatArray, query: FloatArray) -> FloatArray:
    """Multiscale DTW: fractional query index for each reference sample, (n,)."""
    n, m = ref.shape[0], query.shape[0]
    if max(n, m) <= BASE_LENGTH or min(n, m) < 4 * FACTOR:
        coarse = _dtw_map(ref, query, None)
    else:
        ref_c, query_c = _block_mean(ref, FACTOR), _block_mean(query, FACTOR)
        coarse_map = warp_index(ref_c, query_c)
        # Map block centres to block centres; DTW pins the first and last samples.
        ref_pos = np.concatenate([[0.0], _block_centres(n, FACTOR), [n - 1.0]])
        q_centres = _block_centres(m, FACTOR)
        q_pos = np.interp(coarse_map, np.arange(q_centres.size), q_centres)
        first = np.interp(np.arange(n), ref_pos, np.concatenate([[0.0], q_pos, [m - 1.0]]))
        first = np.maximum.accumulate(np.clip(first, 0.0, m - 1.0))
        prewarped = resample_at(query, first)
        residual = _dtw_map(ref, prewarped, FACTOR + 4)
        coarse = np.interp(residual, np.arange(n), first)
    out: FloatArray = np.maximum.accumulate(np.clip(coarse, 0.0, m - 1.0))
    return out


def refine(ref: FloatArray, query: FloatArray, index: FloatArray) -> FloatArray:
    """Sub-sample map: project each reference point onto the query's polyline near its match.

    DTW matches whole samples, so the matched time is off by up to half a
    query sample; projecting onto the two query segments around the match
    (the nearer one wins) recovers the fraction. Returns a non-decreasing map.
    """
    m = query.shape[0]
    j = np.clip(np.round(index).astype(np.intp), 1, m - 2)
    best = index.copy()
    best_dist = np.full(index.shape, np.inf)
    for lo in (j - 1, j):
        a, b = query[lo], query[lo + 1]
        seg = b - a
        length2 = np.einsum("ij,ij->i", seg, seg)
        frac = np.einsum("ij,ij->i", ref - a, seg) / np.where(length2 > 0, length2, 1.0)
        frac = np.clip(frac, 0.0, 1.0)
        dist = np.einsum("ij,ij->i", ref - a - frac[:, None] * seg, ref - a - frac[:, None] * seg)
        better = dist < best_dist
        best[better] = lo[better] + frac[better]
        best_dist[better] = dist[better]
    best[0], best[-1] = index[0], index[-1]  # DTW pins the ends
    out: FloatArray = np.maximum.accumulate(np.clip(best, 0.0, m - 1.0))
    return out


def align(ref: FloatArray, query: FloatArray) -> Alignment:
    """Align ``query`` (m, d) to ``ref`` (n, d); see the module docstring."""
    if ref.ndim != 2 or query.ndim != 2 or ref.shape[1] != query.shape[1]:
        raise ValueError(
            f"cannot align series of shapes {ref.shape} and {query.shape}: "
            "both must be (samples, dims) with the same dims"
        )
    index = refine(ref, query, warp_index(ref, query))
    return Alignment(index, resample_at(query, index))


def retime_linear(
    alignment: Alignment,
    query: FloatArray,
    i0: int,
    i1: int,
    j0: float | None = None,
    j1: float | None = None,
) -> Alignment:
    """Map reference samples [i0, i1] linearly onto query indices [j0, j1].

    ``j0``/``j1`` default to the map's own values at ``i0``/``i1``.

    Inside a correction the robot advanced along L1 at a constant reduced
    speed, so D2's clock maps linearly onto L1's there; DTW, matching a
    *different* shape, would instead slide along the path to pull D2 toward
    L1 and shrink the very correction that should be learned.
    """
    index = alignment.query_index.copy()
    lo = index[i0] if j0 is None else j0
    hi = index[i1] if j1 is None else j1
    if i1 > i0:
        index[i0 : i1 + 1] = np.linspace(lo, hi, i1 - i0 + 1)
        # keep the map monotone where DTW had slid past the new cuts
        index[:i0] = np.minimum(index[:i0], lo)
        index[i1 + 1 :] = np.maximum(index[i1 + 1 :], hi)
    return Alignment(index, resample_at(query, index))
