r"""Phase 2: re-learn the corrected segment of a learned trajectory and splice it in.

Pipeline (the paper's Fig. 3): roll out the current version L(n); align the
correction run D2 onto its time base with DTW (:mod:`.alignment`); find the
segment the operator corrected; extend it by a window at both ends; re-learn;
contract; splice into the forcing term: L(n+1).

Segment, in order of precedence
-------------------------------
1. an explicit region ``(T0, T1)`` in D2's time;
2. D2's ``impedance`` flags (first to last flagged sample);
3. automatic: where the aligned D2 departs from L(n) by more than
   ``threshold_m`` (default 1.5 mm, about five times the DTW residual of a
   position-mode run with 0.2 mm sensor noise), after a 25 ms moving
   average, widened to where the deviation falls below a quarter of the
   threshold and padded by 0.25 s (or 10 % of its length) so that the
   segment holds the whole onset and release of the correction.

Inside the segment D2's clock is mapped linearly onto L(n)'s (see
:func:`.alignment.retime_linear`): a correction changes *where* the path
goes, not *when*.

Splices
-------
``hard`` — the paper's, exactly as published: the forcing target of the
windowed segment of D2 is fitted with LWR on L(n)'s kernels, the window is
contracted, the result (gated by the phase) replaces L(n)'s forcing term on
the segment. The forcing terms do not connect at the cuts, and the DMP's
state at the end of the segment differs from L(n)'s, so L(n+1) drifts away
from L(n) after the segment (paper, Fig. 5 and Table 1).

``smooth`` — the project's default. The DMP is linear in its deviation from
the attractor, so a change ``delta(u)`` of the path corresponds exactly to a
change of the forcing term ``Delta f = delta'' + alpha_z delta' + alpha_z beta_z
delta``. The correction ``D2 - L(n)`` on the windowed segment is fitted with
a penalised B-spline (the window gives the fit context at the cuts, as in
the paper), contracted to the segment and multiplied by a C² taper
(minimum-jerk flanks over ``transition`` at each end, default 3 % of the
segment, longer if the correction is still large at a cut, so that the
taper adds at most about 1 m/s²). ``delta`` and its first two derivatives
vanish at the cuts, hence
``Delta f`` is continuous and zero outside the segment, and the rollout of
L(n+1) equals L(n) outside the segment, is continuous in position, velocity
and acceleration at the cuts, and follows D2 inside. Timing is L(n)'s.
Adaptations compose: each adds one edit to the forcing term.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lap_common.core.alignment import Alignment, align, retime_linear
from lap_common.core.approximators import LWR, BSplineLS, LWRFunction, SplineFunction
from lap_common.core.defaults import (
    DEFAULT_THRESHOLD_M,
    DEFAULT_TRANSITION_FRACTION,
    DEFAULT_WINDOW,
    SPLICES,
    Splice,
)
from lap_common.core.dmp import (
    DMP,
    DMPParams,
    ForcingParts,
    Rollout,
    dmp_operator,
    forcing_target,
    min_jerk,
)
from lap_common.core.metrics import deviation_mm, jumps_at, mse_mm2
from lap_common.core.trajectory import Trajectory

FloatArray = NDArray[np.float64]
#: The default taper is lengthened so that it adds at most about this acceleration, m/s²
#: (or L(n)'s own peak acceleration, if lower).
TAPER_ACCEL_M_S2 = 1.0
#: Fewest samples of L(n) a segment may cover.
MIN_SEGMENT_SAMPLES = 10


class AdaptationError(ValueError):
    """The correction cannot be used; the message says why."""


@dataclass(frozen=True)
class Segment:
    """The corrected part of L(n), inclusive sample indices on its grid, and times in s."""

    i0: int
    i1: int
    t_start: float
    t_end: float
    source: Literal["region", "impedance", "auto"]
    #: (i0, i1, j0, j1): L(n)'s samples i0..i1 are mapped linearly onto D2's
    #: (fractional) samples j0..j1, where the robot ran slowed and corrected
    retime: tuple[int, int, float, float]


# ------------------------------------------------------------------ edits


@dataclass(frozen=True)
class HardReplacement:
    """The paper's splice: on [u_start, u_end] the forcing term is the LWR fit."""

    u_start: float
    u_end: float
    forcing: LWRFunction

    def apply(self, u: FloatArray, parts: ForcingParts, params: DMPParams) -> None:
        inside = (u >= self.u_start) & (u <= self.u_end)
        if inside.any():
            e0, e1, e2 = (a[inside] for a in parts.known)
            if parts.residual is None:
                parts.residual = np.zeros_like(parts.known[0])
            parts.residual[inside] = self.forcing(u[inside]) - dmp_operator(e0, e1, e2, params)


def taper(
    u: FloatArray, u_start: float, u_end: float, ramp: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """C² window: 0 outside [u_start, u_end], 1 inside but ``ramp`` from the ends.

    Returns the window and its first two derivatives d/du, each (n,).
    """
    a, a1, a2 = min_jerk((u - u_start) / ramp)
    b, b1, b2 = min_jerk((u_end - u) / ramp)
    a1, a2 = a1 / ramp, a2 / ramp**2
    b1, b2 = -b1 / ramp, b2 / ramp**2
    return a * b, a1 * b + a * b1, a2 * b + 2.0 * a1 * b1 + a * b2


@dataclass(frozen=True)
class SmoothCorrection:
    """The project's splice: add the forcing term of a tapered path correction."""

    u_start: float
    u_end: float
    ramp: float
    shape: SplineFunction  # fitted correction D2 - L(n) over the windowed segment

    def delta(self, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Path change and its derivatives d/du, each (n, d); zero outside the segment."""
        s, s1, s2 = taper(u, self.u_start, self.u_end, self.ramp)
        e, e1, e2 = self.shape.derivatives(u, 3)
        s, s1, s2 = s[:, None], s1[:, None], s2[:, None]
        return s * e, s1 * e + s * e1, s2 * e + 2.0 * s1 * e1 + s * e2

    def apply(self, u: FloatArray, parts: ForcingParts, params: DMPParams) -> None:
        inside = (u > self.u_start) & (u < self.u_end)
        if inside.any():
            for known, d in zip(parts.known, self.delta(u[inside]), strict=True):
                known[inside] += d


# ---------------------------------------------------------------- segment


def find_segment(
    t: FloatArray,
    reference: FloatArray,
    d2: Trajectory,
    alignment: Alignment,
    *,
    region: tuple[float, float] | None = None,
    threshold_m: float = DEFAULT_THRESHOLD_M,
) -> Segment:
    """The corrected segment on the reference grid ``t`` (n,), by the precedence above."""
    index = alignment.query_index
    source: Literal["region", "impedance", "auto"]
    if region is not None:
        t0, t1 = region
        if not (np.isfinite(t0) and np.isfinite(t1) and t0 < t1):
            raise AdaptationError(f"region {t0},{t1}: T0 must be less than T1")
        if t1 <= d2.t[0] or t0 >= d2.t[-1]:
            raise AdaptationError(
                f"region {t0},{t1} s lies outside the correction run (0 to {d2.t[-1]:.3f} s)"
            )
        j0 = int(np.searchsorted(d2.t, t0))
        j1 = int(np.searchsorted(d2.t, t1, side="right")) - 1
        source = "region"
    elif d2.impedance is not None and d2.impedance.any():
        flagged = np.flatnonzero(d2.impedance)
        j0, j1 = int(flagged[0]), int(flagged[-1])
        source = "impedance"
    else:
        if not (np.isfinite(threshold_m) and threshold_m > 0):
            raise AdaptationError(f"threshold must be > 0 m, got {threshold_m}")
        dist = np.linalg.norm(alignment.aligned - reference, axis=1)
        k = max(1, round(0.025 / float(t[1] - t[0])))
        dist = np.convolve(dist, np.ones(k) / k, mode="same")
        above = np.flatnonzero(dist > threshold_m)
        if above.size == 0:
            raise AdaptationError(
                f"no correction found: the correction run never departs from the learned "
                f"trajectory by more than {threshold_m * 1000:.2f} mm; give --region or "
                "an impedance column"
            )
        quiet = dist < threshold_m / 4
        quiet_before = np.flatnonzero(quiet[: above[0]])
        quiet_after = np.flatnonzero(quiet[above[-1] :])
        i0 = int(quiet_before[-1]) if quiet_before.size else 0
        i1 = int(above[-1] + quiet_after[0]) if quiet_after.size else len(t) - 1
        # D2 is retimed linearly where it departs from L(n); the segment is
        # padded into quiet territory so that it holds the whole onset and
        # release, and there DTW's map is exact and kept.
        retime = (i0, i1, float(index[i0]), float(index[i1]))
        pad = max(round(AUTO_PAD_S / float(t[1] - t[0])), (i1 - i0) // 10)
        i0, i1 = max(0, i0 - pad), min(len(t) - 1, i1 + pad)
        return _segment(t, i0, i1, "auto", retime)
    # Map the cuts through the clock offsets measured just outside the segment,
    # where D2 follows L(n) and DTW is exact; inside and near the segment the
    # shapes differ and DTW slides along the path.
    t_query = np.interp(index, np.arange(d2.n), d2.t)
    before = _clock_offset(t, t_query, d2.t[j0] - OFFSET_WINDOW_S, d2.t[j0] - OFFSET_GUARD_S)
    after = _clock_offset(t, t_query, d2.t[j1] + OFFSET_GUARD_S, d2.t[j1] + OFFSET_WINDOW_S)
    if before is None:
        before = 0.0 if j0 == 0 else float(t[int(np.searchsorted(index, j0))] - d2.t[j0])
    if after is None:
        after = (
            float(t[-1] - d2.t[-1])
            if j1 == d2.n - 1
            else float(t[min(int(np.searchsorted(index, j1, side="right")), len(t) - 1)] - d2.t[j1])
        )
    dt = float(t[1] - t[0])
    i0 = int(np.clip(round((d2.t[j0] + before) / dt), 0, len(t) - 1))
    i1 = int(np.clip(round((d2.t[j1] + after) / dt), 0, len(t) - 1))
    return _segment(t, i0, i1, source, (i0, i1, float(j0), float(j1)))


#: An automatic segment is padded by this at both ends (or 10 % of it, if more), s.
AUTO_PAD_S = 0.25
#: Clock offsets between D2 and L(n) are measured this far outside a cut, s ...
OFFSET_WINDOW_S = 0.3
#: ... but not closer than this, s.
OFFSET_GUARD_S = 0.05


def _clock_offset(t: FloatArray, t_query: FloatArray, lo_s: float, hi_s: float) -> float | None:
    """Median of (L(n) time - D2 time) over the samples whose D2 time is in [lo_s, hi_s]."""
    sel = (t_query >= lo_s) & (t_query <= hi_s)
    if sel.sum() < 3:
        return None
    return float(np.median(t[sel] - t_query[sel]))


def _segment(
    t: FloatArray,
    i0: int,
    i1: int,
    source: Literal["region", "impedance", "auto"],
    retime: tuple[int, int, float, float],
) -> Segment:
    if i1 - i0 + 1 < MIN_SEGMENT_SAMPLES:
        raise AdaptationError(
            f"the corrected segment ({source}) covers {max(i1 - i0 + 1, 0)} samples of the "
            f"learned trajectory; at least {MIN_SEGMENT_SAMPLES} are needed"
        )
    return Segment(i0, i1, float(t[i0]), float(t[i1]), source, retime)


def window_samples(window: int | float, dt_s: float) -> int:
    """Window extension in samples: an int is samples, a float is seconds."""
    if isinstance(window, bool) or not np.isfinite(window) or window < 0:
        raise AdaptationError(f"window must be >= 0 (samples, or seconds), got {window!r}")
    if isinstance(window, int | np.integer):
        return int(window)
    return round(float(window) / dt_s)


# ---------------------------------------------------------------- splices


def splice_hard(ln: DMP, roll: Rollout, d2_aligned: FloatArray, seg: Segment, window: int) -> DMP:
    """The paper's splice (see the module docstring)."""
    a, b = max(0, seg.i0 - window), min(len(roll.u) - 1, seg.i1 + window)
    u = roll.u[a : b + 1]
    target = forcing_target(u, d2_aligned[a : b + 1], ln.y0, ln.goal, ln.params)
    lwr = LWR(n_basis=ln.forcing.n_basis).fit(u, target, alpha_x=ln.params.alpha_x)
    return ln.with_edit(HardReplacement(float(roll.u[seg.i0]), float(roll.u[seg.i1]), lwr))


def splice_smooth(
    ln: DMP,
    roll: Rollout,
    d2_aligned: FloatArray,
    seg: Segment,
    window: int,
    transition_s: float | None = None,
) -> DMP:
    """The project's splice (see the module docstring)."""
    a, b = max(0, seg.i0 - window), min(len(roll.u) - 1, seg.i1 + window)
    u = roll.u[a : b + 1]
    u0, u1 = float(roll.u[seg.i0]), float(roll.u[seg.i1])
    # Knots as dense as the learned primitive's, over the windowed segment.
    spacing = 1.0 / max(ln.forcing.n_basis - 5, 1)
    degree = 5
    n_basis = max(degree + 5, int(np.ceil((u[-1] - u[0]) / spacing)) + degree)
    n_basis = min(n_basis, max(degree + 5, u.size // 2))
    shape = BSplineLS(n_basis=n_basis, degree=degree).fit(
        u, d2_aligned[a : b + 1] - roll.y[a : b + 1], span=(float(u[0]), float(u[-1]))
    )
    if transition_s is None:
        # Short where the correction has faded at the cuts; longer where the
        # operator still pushed (at the end the taper must take the correction
        # back to the goal), so the taper adds at most 0.58 x the smaller of
        # TAPER_ACCEL_M_S2 and L(n)'s own peak acceleration (m/s²): L(n+1) stays
        # within 2x the demonstration's. A fixed 1 m/s² was 5-6x a slow one's.
        at_cuts = float(np.abs(shape(np.array([u0, u1]))).max())
        accel = min(TAPER_ACCEL_M_S2, float(np.abs(roll.ydd).max()))
        ramp_acc = np.sqrt(10.0 * at_cuts / (max(accel, 1e-9) * ln.duration_s**2))
        ramp = min(max(DEFAULT_TRANSITION_FRACTION * (u1 - u0), ramp_acc), (u1 - u0) / 2)
    else:
        if not (np.isfinite(transition_s) and transition_s > 0):
            raise AdaptationError(f"transition must be > 0 s, got {transition_s!r}")
        ramp = min(transition_s / ln.duration_s, (u1 - u0) / 2)
    ramp = max(ramp, 2.0 * float(roll.u[1]))
    return ln.with_edit(SmoothCorrection(u0, u1, ramp, shape))


# ---------------------------------------------------------------- pipeline


@dataclass(frozen=True)
class AdaptMetrics:
    """The paper's Tables 1-2 and the splice's own figures.

    mse_* : (d,) mm² per axis against the aligned D2, over the whole trajectory
        and inside the segment; outside_* : distance of L(n+1) from L(n)
        outside the segment, mm; cut_*_jump : largest sample-to-sample change
        of velocity (m/s) and acceleration (m/s²) of L(n+1) at the cuts.
    """

    mse_before_full: FloatArray
    mse_before_segment: FloatArray
    mse_after_full: FloatArray
    mse_after_segment: FloatArray
    outside_rms_mm: float
    outside_max_mm: float
    cut_velocity_jump: float
    cut_acceleration_jump: float

    def tables(self) -> dict[str, dict[str, list[float]]]:
        """The paper's Tables 1-2, mm² per axis: ``{which: {"full", "segment"}}``.

        ``which`` is ``L1_vs_D2`` (before) or ``L2_vs_D2`` (after the adaptation).
        """
        return {
            "L1_vs_D2": {
                "full": self.mse_before_full.tolist(),
                "segment": self.mse_before_segment.tolist(),
            },
            "L2_vs_D2": {
                "full": self.mse_after_full.tolist(),
                "segment": self.mse_after_segment.tolist(),
            },
        }


@dataclass(frozen=True)
class AdaptResult:
    """Everything one adaptation produced."""

    before: DMP
    before_rollout: Rollout
    after: DMP
    after_rollout: Rollout
    alignment: Alignment
    segment: Segment
    window: int
    splice: Splice
    metrics: AdaptMetrics
    timings_ms: dict[str, float]


def adapt(
    ln: DMP,
    d2: Trajectory,
    *,
    splice: Splice = "smooth",
    region: tuple[float, float] | None = None,
    window: int | float = DEFAULT_WINDOW,
    transition_s: float | None = None,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    before_rollout: Rollout | None = None,
) -> AdaptResult:
    """Adapt L(n) to the correction run ``d2``: returns L(n+1) and its metrics.

    ``window`` is the extension at both ends: an int in samples of L(n)'s
    grid, a float in seconds.
    """
    if splice not in SPLICES:
        raise AdaptationError(f"unknown splice {splice!r}; choose smooth or hard")
    if d2.dims != ln.dims:
        raise AdaptationError(
            f"the correction has {d2.dims} position columns, the learned trajectory {ln.dims}"
        )
    t_start = time.perf_counter()
    roll = before_rollout or ln.rollout()
    win = window_samples(window, ln.dt_s)
    al = align(roll.y, d2.y)
    seg = find_segment(roll.t, roll.y, d2, al, region=region, threshold_m=threshold_m)
    al = retime_linear(al, d2.y, *seg.retime)
    t_aligned = time.perf_counter()
    if splice == "smooth":
        after = splice_smooth(ln, roll, al.aligned, seg, win, transition_s)
    else:
        after = splice_hard(ln, roll, al.aligned, seg, win)
    roll2 = after.rollout(n=roll.t.size)
    t_done = time.perf_counter()

    inside = np.zeros(roll.t.size, dtype=bool)
    inside[seg.i0 : seg.i1 + 1] = True
    out_rms, out_max = deviation_mm(roll2.y, roll.y, ~inside)
    cuts = [seg.i0, seg.i1 + 1]
    metrics = AdaptMetrics(
        mse_before_full=mse_mm2(roll.y, al.aligned),
        mse_before_segment=mse_mm2(roll.y, al.aligned, inside),
        mse_after_full=mse_mm2(roll2.y, al.aligned),
        mse_after_segment=mse_mm2(roll2.y, al.aligned, inside),
        outside_rms_mm=out_rms,
        outside_max_mm=out_max,
        cut_velocity_jump=jumps_at(roll2.yd, cuts),
        cut_acceleration_jump=jumps_at(roll2.ydd, cuts),
    )
    return AdaptResult(
        before=ln,
        before_rollout=roll,
        after=after,
        after_rollout=roll2,
        alignment=al,
        segment=seg,
        window=win,
        splice=splice,
        metrics=metrics,
        timings_ms={
            "align": (t_aligned - t_start) * 1000.0,
            "relearn": (t_done - t_aligned) * 1000.0,
        },
    )
