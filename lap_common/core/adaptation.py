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

Full pose
---------
A pose DMP (:mod:`.dmp`) adapts in its own coordinates: D2's orientation is
expressed in L(n)'s chart (the rotation vector relative to L(n)'s goal
orientation) and the six coordinates are re-learned and spliced together.
The smooth splice's correction is then an edit of the orientation in the
tangent space, with the same C² taper: outside the segment L(n+1)'s chart
coordinates, hence its orientation, equal L(n)'s exactly; its angular
velocity ``J_l(r) r'`` and acceleration are continuous at the cuts because
``r``, ``r'`` and ``r''`` are. The hard splice applies to the orientation
coordinates as to the position ones. DTW compares poses with a degree
weighing as much as a millimetre (:data:`~.defaults.ORIENTATION_WEIGHT_M_PER_RAD`);
the automatic segment is where the position departs by more than
``threshold_m`` *or* the orientation by more than ``threshold_deg``.

Alignment from the robot's clock
--------------------------------
A correction run recorded by the robot carries ``ref_t``: for every sample,
the time of the executed trajectory (L(n)) the robot was tracking. Then the
alignment is exact and needs no DTW: L(n)'s sample at time ``t`` is matched
to D2's samples whose ``ref_t`` is ``t`` (their mean where the robot stood
still), however the robot's progress speed varied during the correction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lap_common.core.alignment import Alignment, align, resample_at, retime_linear
from lap_common.core.approximators import LWR, BSplineLS, LWRFunction, SplineFunction
from lap_common.core.defaults import (
    DEFAULT_THRESHOLD_DEG,
    DEFAULT_THRESHOLD_M,
    DEFAULT_TRANSITION_FRACTION,
    DEFAULT_WINDOW,
    ORIENTATION_WEIGHT_M_PER_RAD,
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
from lap_common.core.metrics import (
    OrientationMetrics,
    deviation_mm,
    jumps_at,
    mse_mm2,
    orientation_metrics,
)
from lap_common.core.rotation import from_chart, geodesic_deg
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
    #: (fractional) samples j0..j1, where the robot ran slowed and corrected;
    #: None when the alignment is the robot's own clock (``ref_t``)
    retime: tuple[int, int, float, float] | None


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
    threshold_deg: float = DEFAULT_THRESHOLD_DEG,
    orientation_goal: FloatArray | None = None,
    exact: bool = False,
) -> Segment:
    """The corrected segment on the reference grid ``t`` (n,), by the precedence above.

    ``reference`` (n, d) and the alignment are in the DMP's coordinates; with
    ``orientation_goal`` (4,) their last three are the orientation chart.
    ``exact``: the alignment is the robot's own clock (``ref_t``); the cuts are
    mapped through it and nothing is retimed.
    """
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
        if not (np.isfinite(threshold_deg) and threshold_deg > 0):
            raise AdaptationError(f"orientation threshold must be > 0 degrees, got {threshold_deg}")
        # deviation in units of the threshold: position, or orientation if larger
        if orientation_goal is None:
            dist = np.linalg.norm(alignment.aligned - reference, axis=1) / threshold_m
        else:
            dist = np.linalg.norm(alignment.aligned[:, :-3] - reference[:, :-3], axis=1)
            angle = geodesic_deg(
                from_chart(alignment.aligned[:, -3:], orientation_goal),
                from_chart(reference[:, -3:], orientation_goal),
            )
            dist = np.maximum(dist / threshold_m, angle / threshold_deg)
        k = max(1, round(0.025 / float(t[1] - t[0])))
        dist = np.convolve(dist, np.ones(k) / k, mode="same")
        above = np.flatnonzero(dist > 1.0)
        if above.size == 0:
            by = f"{threshold_m * 1000:.2f} mm"
            if orientation_goal is not None:
                by += f" or {threshold_deg:g}°"
            raise AdaptationError(
                f"no correction found: the correction run never departs from the learned "
                f"trajectory by more than {by}; give --region or an impedance column"
            )
        quiet = dist < 0.25
        quiet_before = np.flatnonzero(quiet[: above[0]])
        quiet_after = np.flatnonzero(quiet[above[-1] :])
        i0 = int(quiet_before[-1]) if quiet_before.size else 0
        i1 = int(above[-1] + quiet_after[0]) if quiet_after.size else len(t) - 1
        # D2 is retimed linearly where it departs from L(n); the segment is
        # padded into quiet territory so that it holds the whole onset and
        # release, and there DTW's map is exact and kept.
        retime = None if exact else (i0, i1, float(index[i0]), float(index[i1]))
        pad = max(round(AUTO_PAD_S / float(t[1] - t[0])), (i1 - i0) // 10)
        i0, i1 = max(0, i0 - pad), min(len(t) - 1, i1 + pad)
        return _segment(t, i0, i1, "auto", retime)
    if exact:
        # The robot's clock: L(n)'s sample of D2's sample j is where index reaches j.
        i0 = int(np.clip(np.searchsorted(index, j0), 0, len(t) - 1))
        i1 = int(np.clip(np.searchsorted(index, j1, side="right") - 1, 0, len(t) - 1))
        return _segment(t, i0, i1, source, None)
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
    retime: tuple[int, int, float, float] | None,
) -> Segment:
    if i1 - i0 + 1 < MIN_SEGMENT_SAMPLES:
        raise AdaptationError(
            f"the corrected segment ({source}) covers {max(i1 - i0 + 1, 0)} samples of the "
            f"learned trajectory; at least {MIN_SEGMENT_SAMPLES} are needed"
        )
    return Segment(i0, i1, float(t[i0]), float(t[i1]), source, retime)


def align_by_clock(t: FloatArray, query: FloatArray, ref_t: FloatArray) -> Alignment:
    """Exact alignment from the robot's clock.

    t : (n,) s, the reference's (L(n)'s) sample times; query : (m, d) D2 in the
    DMP's coordinates; ref_t : (m,) s, for each D2 sample the time of L(n) the
    robot was tracking (non-decreasing). Samples with one ``ref_t`` (the robot
    held still) count as their mean index; L(n)'s times outside D2's span map
    to D2's ends.
    """
    values, inverse = np.unique(ref_t, return_inverse=True)
    idx = np.arange(ref_t.size, dtype=np.float64)
    mean = np.bincount(inverse, weights=idx) / np.bincount(inverse)
    if values.size < 2:
        raise AdaptationError(
            "the correction run's ref_t does not advance: the robot never tracked L(n)"
        )
    index = np.interp(t, values, mean)
    return Alignment(index, resample_at(query, index))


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

    mse_* : (d,) mm² per position axis against the aligned D2, over the whole
        trajectory and inside the segment; outside_* : distance of L(n+1) from
        L(n) outside the segment, mm; cut_*_jump : largest sample-to-sample change
        of velocity (m/s) and acceleration (m/s²) of L(n+1) at the cuts (for a
        pose, also of the angular velocity, rad/s, and acceleration, rad/s²).
    orientation : the orientation errors, degrees (:class:`~.metrics.OrientationMetrics`).
    """

    mse_before_full: FloatArray
    mse_before_segment: FloatArray
    mse_after_full: FloatArray
    mse_after_segment: FloatArray
    outside_rms_mm: float
    outside_max_mm: float
    cut_velocity_jump: float
    cut_acceleration_jump: float
    #: of a pose DMP: geodesic angles, degrees (None for a position-only skill)
    orientation: OrientationMetrics | None = None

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
    threshold_deg: float = DEFAULT_THRESHOLD_DEG,
    before_rollout: Rollout | None = None,
) -> AdaptResult:
    """Adapt L(n) to the correction run ``d2``: returns L(n+1) and its metrics.

    ``window`` is the extension at both ends: an int in samples of L(n)'s
    grid, a float in seconds. A D2 with ``ref_t`` is aligned by it (exact),
    otherwise by DTW.
    """
    if splice not in SPLICES:
        raise AdaptationError(f"unknown splice {splice!r}; choose smooth or hard")
    if d2.dims != ln.dims:
        raise AdaptationError(
            f"the correction has {d2.dims} position columns, the learned trajectory {ln.dims}"
        )
    if ln.is_pose and d2.orientation is None:
        raise AdaptationError(
            "the learned trajectory has orientation, the correction has none (qx,qy,qz,qw)"
        )
    if not ln.is_pose and d2.orientation is not None:
        raise AdaptationError(
            "the correction has orientation (qx,qy,qz,qw), the learned trajectory has none"
        )
    t_start = time.perf_counter()
    roll = before_rollout or ln.rollout()
    win = window_samples(window, ln.dt_s)
    d2c = ln.to_coordinates(d2)
    exact = d2.ref_t is not None
    if d2.ref_t is not None:
        al = align_by_clock(roll.t, d2c, d2.ref_t)
    elif ln.is_pose:
        w = np.ones(d2c.shape[1])
        w[-3:] = ORIENTATION_WEIGHT_M_PER_RAD
        index = align(roll.y * w, d2c * w).query_index
        al = Alignment(index, resample_at(d2c, index))
    else:
        al = align(roll.y, d2c)
    seg = find_segment(
        roll.t,
        roll.y,
        d2,
        al,
        region=region,
        threshold_m=threshold_m,
        threshold_deg=threshold_deg,
        orientation_goal=ln.orientation_goal,
        exact=exact,
    )
    if seg.retime is not None:
        al = retime_linear(al, d2c, *seg.retime)
    t_aligned = time.perf_counter()
    if splice == "smooth":
        after = splice_smooth(ln, roll, al.aligned, seg, win, transition_s)
    else:
        after = splice_hard(ln, roll, al.aligned, seg, win)
    roll2 = after.rollout(n=roll.t.size)
    t_done = time.perf_counter()

    inside = np.zeros(roll.t.size, dtype=bool)
    inside[seg.i0 : seg.i1 + 1] = True
    pos = slice(0, ln.dims)
    d2_pos = al.aligned[:, pos]
    out_rms, out_max = deviation_mm(roll2.position, roll.position, ~inside)
    cuts = [seg.i0, seg.i1 + 1]
    ori = None
    if ln.orientation_goal is not None:
        assert roll.orientation is not None and roll2.orientation is not None
        ori = orientation_metrics(
            roll.orientation,
            roll2.orientation,
            from_chart(al.aligned[:, -3:], ln.orientation_goal),
            inside,
        )
    v_jump, a_jump = jumps_at(roll2.velocity, cuts), jumps_at(roll2.acceleration, cuts)
    if roll2.omega is not None and roll2.omega_dot is not None:
        v_jump = max(v_jump, jumps_at(roll2.omega, cuts))
        a_jump = max(a_jump, jumps_at(roll2.omega_dot, cuts))
    metrics = AdaptMetrics(
        mse_before_full=mse_mm2(roll.position, d2_pos),
        mse_before_segment=mse_mm2(roll.position, d2_pos, inside),
        mse_after_full=mse_mm2(roll2.position, d2_pos),
        mse_after_segment=mse_mm2(roll2.position, d2_pos, inside),
        outside_rms_mm=out_rms,
        outside_max_mm=out_max,
        cut_velocity_jump=v_jump,
        cut_acceleration_jump=a_jump,
        orientation=ori,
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
