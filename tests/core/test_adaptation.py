"""Segment re-learning and splicing: the smooth splice keeps L1 outside, the hard one drifts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lap_common.core import dmp
from lap_common.core.adaptation import (
    AdaptationError,
    HardReplacement,
    SmoothCorrection,
    adapt,
    taper,
)
from lap_common.core.approximators import LWR
from lap_common.core.examples import (
    CorrectionSpec,
    EightSpec,
    eight_correction,
    eight_demo,
    random_rest_to_rest,
)
from lap_common.core.trajectory import Trajectory

SPEC = EightSpec(duration_s=20.0, rate_hz=1000.0)


@pytest.fixture(scope="module")
def eight() -> tuple[dmp.DMP, Trajectory, Trajectory]:
    d2, intended = eight_correction(SPEC, CorrectionSpec())
    return dmp.learn(eight_demo(SPEC)), d2, intended


def _bump_correction(
    base: Trajectory, t0: float, t1: float, offset: np.ndarray, slowdown: float, rate_hz: float
) -> Trajectory:
    """A correction run of ``base``: a smooth bump of ``offset`` on [t0, t1], slowed there."""
    seg = (t1 - t0) / slowdown
    T2 = base.duration_s + seg - (t1 - t0)
    t2 = np.linspace(0.0, T2, round(T2 * rate_hz) + 1)
    tau = np.where(
        t2 < t0, t2, np.where(t2 < t0 + seg, t0 + (t2 - t0) * slowdown, t2 - seg + t1 - t0)
    )
    s = np.clip((tau - t0) / (t1 - t0), 0, 1)
    bump = np.sin(np.pi * s) ** 4
    y = np.column_stack([np.interp(tau, base.t, base.y[:, j]) for j in range(base.dims)])
    y = y + bump[:, None] * offset
    return Trajectory(t2, y, (t2 >= t0) & (t2 < t0 + seg))


def test_eight_smooth_splice_meets_the_goals(eight: tuple[dmp.DMP, Trajectory, Trajectory]) -> None:
    l1, d2, intended = eight
    r = adapt(l1, d2, splice="smooth")
    m = r.metrics
    assert r.segment.source == "impedance"
    # the paper's Tables 1-2 for L2: at most 0.5 mm² per axis, whole and segment
    assert m.mse_after_full.max() <= 0.5
    assert m.mse_after_segment.max() <= 0.5
    # and a large improvement over L1 inside the segment
    assert m.mse_before_segment[:2].min() > 100 * m.mse_after_segment[:2].max()
    # outside the segment L2 is L1
    assert m.outside_rms_mm < 0.5
    assert m.outside_max_mm < 0.01
    # L2 follows what the operator meant, on L1's timing
    err = np.linalg.norm(r.after_rollout.y - intended.y, axis=1)
    assert np.sqrt(np.mean(err**2)) < 5e-4


def test_eight_hard_splice_shows_the_papers_drift(
    eight: tuple[dmp.DMP, Trajectory, Trajectory],
) -> None:
    l1, d2, _ = eight
    smooth = adapt(l1, d2, splice="smooth").metrics
    r = adapt(l1, d2, splice="hard")
    hard = r.metrics
    # inside the segment the hard splice also follows the correction ...
    assert hard.mse_after_segment[:2].max() < hard.mse_before_segment[:2].min() / 10
    # ... but outside it no longer follows L1 (paper Fig. 5), far more than smooth
    assert hard.outside_rms_mm > 10 * max(smooth.outside_rms_mm, 1e-3)
    # and the forcing terms do not connect at the cuts: an acceleration jump
    assert hard.cut_acceleration_jump > 100 * smooth.cut_acceleration_jump
    # before the segment nothing changed (the DMP is causal)
    before = slice(0, r.segment.i0)
    np.testing.assert_allclose(r.after_rollout.y[before], r.before_rollout.y[before], atol=1e-9)


def test_hard_splice_is_the_papers_method(eight: tuple[dmp.DMP, Trajectory, Trajectory]) -> None:
    l1, d2, _ = eight
    r = adapt(l1, d2, splice="hard", window=20)
    (edit,) = r.after.forcing.edits
    assert isinstance(edit, HardReplacement)
    u = r.before_rollout.u
    f1, f2 = r.before.forcing_term(u), r.after.forcing_term(u)
    inside = (u >= edit.u_start) & (u <= edit.u_end)
    # outside: L1's forcing term exactly; inside: the gated LWR fit of the window
    np.testing.assert_array_equal(f2[~inside], f1[~inside])
    np.testing.assert_allclose(f2[inside], edit.forcing(u[inside]))
    x = np.exp(-l1.params.alpha_x * u[inside])
    ungated = edit.forcing(u[inside]) / x[:, None]
    assert np.isfinite(ungated).all()
    # the window: LWR saw the segment extended by 20 samples at both ends only
    assert u[r.segment.i0] == edit.u_start
    assert u[r.segment.i1] == edit.u_end
    lwr = LWR(n_basis=l1.forcing.n_basis).fit(u[:10], np.ones((10, 3)), alpha_x=4.0)
    assert lwr.centres.size < edit.forcing.centres.size < l1.forcing.n_basis


def test_smooth_splice_is_continuous_at_the_cuts(
    eight: tuple[dmp.DMP, Trajectory, Trajectory],
) -> None:
    l1, d2, _ = eight
    r = adapt(l1, d2)
    (edit,) = r.after.forcing.edits
    assert isinstance(edit, SmoothCorrection)
    # the path change and its first two derivatives vanish at both cuts
    for u_cut in (edit.u_start, edit.u_end):
        for d in edit.delta(np.array([u_cut])):
            assert np.abs(d).max() < 1e-12
    # so the forcing term connects (no step at the cut beyond its own slope)
    u = r.before_rollout.u
    f = r.after.forcing_term(u)
    step = np.abs(np.diff(f, axis=0)).max(axis=1)
    for i in (r.segment.i0, r.segment.i1 + 1):
        assert step[i - 1] <= 3 * np.median(step[i - 50 : i + 50]) + 1e-9
    typical_jerk_dt = np.abs(np.diff(r.before_rollout.ydd, axis=0)).max()
    assert r.metrics.cut_acceleration_jump <= typical_jerk_dt


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    duration=st.sampled_from([4.0, 10.0, 30.0]),
    rate=st.sampled_from([200.0, 500.0, 1000.0]),
    slowdown=st.floats(0.3, 1.0),
    start=st.floats(0.15, 0.55),
    length=st.floats(0.1, 0.3),
)
def test_smooth_splice_leaves_the_outside_unchanged(
    seed: int, duration: float, rate: float, slowdown: float, start: float, length: float
) -> None:
    _check_smooth_splice(seed, duration, rate, slowdown, start, length)


@pytest.mark.xfail(
    strict=True,
    reason="known: a correction that starts 0.6 s into a 4 s rest-to-rest motion, where the "
    "robot barely moves, is timed 0.43 s early (DTW slides along the near-still start, so "
    "the clock offset measured before the cut is wrong) and L2 misses the bump by 12 of "
    "16.5 mm inside; the outside stays exact. Found by the property test above, not fixed",
)
@pytest.mark.parametrize(
    ("seed", "length"),
    [(385712, 0.140625), (24875, 0.25)],  # the second found beside CI: the 20 mm bump missed by 21
)
def test_a_correction_right_after_a_slow_start_is_followed(seed: int, length: float) -> None:
    _check_smooth_splice(seed, 4.0, 200.0, 0.5, 0.15625, length)


def _check_smooth_splice(
    seed: int, duration: float, rate: float, slowdown: float, start: float, length: float
) -> None:
    rng = np.random.default_rng(seed)
    d1 = random_rest_to_rest(rng, duration_s=duration, rate_hz=rate)
    l1 = dmp.learn(d1)
    t0, t1 = start * duration, (start + length) * duration
    # A correction of at most 20 mm and a third of the path the robot travels
    # meanwhile: DTW cannot time a push that dwarfs the motion (nor could a person).
    base = l1.rollout().as_trajectory()
    inside = (base.t >= t0) & (base.t <= t1)
    travelled = np.linalg.norm(np.diff(base.y[inside], axis=0), axis=1).sum()
    direction = rng.normal(size=3)
    offset = direction / np.linalg.norm(direction) * min(0.02, travelled / 3)
    d2 = _bump_correction(base, t0, t1, offset, slowdown, rate)
    r = adapt(l1, d2)
    inside = np.zeros(r.before_rollout.t.size, dtype=bool)
    inside[r.segment.i0 : r.segment.i1 + 1] = True
    np.testing.assert_allclose(r.after_rollout.y[~inside], r.before_rollout.y[~inside], atol=1e-6)
    # inside it follows the correction: L1 plus the bump, on L1's timing
    t = r.before_rollout.t
    s = np.clip((t - t0) / (t1 - t0), 0, 1)
    intended = r.before_rollout.y + (np.sin(np.pi * s) ** 4)[:, None] * offset
    err = np.linalg.norm(r.after_rollout.y - intended, axis=1)
    assert err.max() < 0.1 * np.linalg.norm(offset) + 2e-4
    assert r.metrics.mse_after_segment.max() < 0.05


def test_iterated_adaptation_composes(eight: tuple[dmp.DMP, Trajectory, Trajectory]) -> None:
    l1, d2, _ = eight
    r2 = adapt(l1, d2)
    l2 = r2.after
    # a second correction, in the upper loop, of L2's own execution
    base = r2.after_rollout.as_trajectory()
    d3 = _bump_correction(base, 3.0, 6.0, np.array([0.0, 0.01, 0.0]), 0.5, 1000.0)
    r3 = adapt(l2, d3)
    assert len(r3.after.forcing.edits) == 2
    y1, y2, y3 = r2.before_rollout.y, r2.after_rollout.y, r3.after_rollout.y
    seg2 = slice(r2.segment.i0, r2.segment.i1 + 1)
    seg3 = slice(r3.segment.i0, r3.segment.i1 + 1)
    # L3 keeps L2's correction, has its own, and is L1 elsewhere
    np.testing.assert_allclose(y3[seg2], y2[seg2], atol=1e-6)
    assert np.abs(y3[seg3] - y1[seg3]).max() > 0.009
    elsewhere = np.ones(y1.shape[0], dtype=bool)
    elsewhere[seg2] = elsewhere[seg3] = False
    np.testing.assert_allclose(y3[elsewhere], y1[elsewhere], atol=1e-6)
    assert r3.metrics.mse_after_segment.max() < 0.05


def test_region_and_automatic_segments(eight: tuple[dmp.DMP, Trajectory, Trajectory]) -> None:
    l1, d2, _ = eight
    flagged = adapt(l1, d2).segment
    unflagged = Trajectory(d2.t, d2.y)
    auto = adapt(l1, unflagged)
    assert auto.segment.source == "auto"
    # automatic detection finds the correction inside the flagged span
    assert flagged.t_start - 0.5 < auto.segment.t_start < flagged.t_end
    assert flagged.t_start < auto.segment.t_end < flagged.t_end + 0.5
    assert auto.metrics.mse_after_segment.max() < 0.5
    # an explicit region (D2's time) wins over the flags
    t_imp = d2.t[d2.impedance]
    region = adapt(l1, d2, region=(float(t_imp[0]) + 1.0, float(t_imp[-1]) - 1.0))
    assert region.segment.source == "region"
    assert flagged.t_start < region.segment.t_start < region.segment.t_end < flagged.t_end


def test_window_in_samples_or_seconds(eight: tuple[dmp.DMP, Trajectory, Trajectory]) -> None:
    l1, d2, _ = eight
    assert adapt(l1, d2, window=40).window == 40
    assert adapt(l1, d2, window=0.05).window == 50


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"splice": "glue"}, "unknown splice"),
        ({"region": (5.0, 2.0)}, "T0 must be less than T1"),
        ({"region": (100.0, 200.0)}, "outside the correction run"),
        ({"region": (10.0, 10.001)}, "at least 10 are needed"),
        ({"window": -1}, "window must be >= 0"),
        ({"transition_s": -0.1}, "transition must be > 0"),
    ],
)
def test_bad_adaptation_requests_are_named(
    eight: tuple[dmp.DMP, Trajectory, Trajectory], kwargs: dict[str, object], message: str
) -> None:
    l1, d2, _ = eight
    with pytest.raises(AdaptationError, match=message):
        adapt(l1, d2, **kwargs)  # type: ignore[arg-type]


def test_no_correction_found_is_a_clear_error(
    eight: tuple[dmp.DMP, Trajectory, Trajectory],
) -> None:
    l1, _, _ = eight
    same = l1.rollout().as_trajectory()
    with pytest.raises(AdaptationError, match="no correction found"):
        adapt(l1, same)
    with pytest.raises(AdaptationError, match="2 position columns"):
        adapt(l1, Trajectory(same.t, same.y[:, :2]))


def test_taper_is_c2_and_flat_inside() -> None:
    u = np.linspace(0, 1, 10001)
    s, s1, s2 = taper(u, 0.2, 0.8, 0.1)
    assert s[(u > 0.3) & (u < 0.7)].min() == 1.0
    assert s[(u < 0.2) | (u > 0.8)].max() == 0.0
    np.testing.assert_allclose(np.gradient(s, u), s1, atol=1e-2)
    np.testing.assert_allclose(np.gradient(s1, u), s2, atol=5.0)


SMALL = EightSpec(duration_s=10.0, rate_hz=500.0, width_m=0.08, height_m=0.05)


@pytest.fixture(scope="module")
def small_eight() -> tuple[dmp.DMP, dmp.DMP]:
    """L1 of the learning service's 10 s eight at 500 Hz, and L2: L1 smoothly corrected."""
    l1 = dmp.learn(eight_demo(SMALL))
    d2, _ = eight_correction(SMALL, CorrectionSpec(noise_m=1e-4))
    return l1, adapt(l1, d2).after


@pytest.mark.parametrize("start", [1.5, 3.5, 4.5])
def test_hard_splice_does_not_learn_differentiated_sensor_noise(
    small_eight: tuple[dmp.DMP, dmp.DMP], start: float
) -> None:
    # A run that corrects nothing, with 0.1 mm of sensor noise, spliced in hard on a
    # 1.5 s region. The forcing target's derivatives were taken over 1 % of the
    # *segment's* samples (7 at 500 Hz): ±150 1/u² of noise, and L2 drifted 7-14 mm
    # RMS (17-32 mm at most) outside the segment. Over 1 % of the movement: < 1.1 mm.
    l1, _ = small_eight
    base = l1.rollout().as_trajectory()
    noise = np.random.default_rng(0).normal(0.0, 1e-4, base.y.shape)
    r = adapt(l1, Trajectory(base.t, base.y + noise), splice="hard", region=(start, start + 1.5))
    assert r.metrics.outside_rms_mm < 1.5
    assert r.metrics.outside_max_mm < 3.5


@pytest.mark.parametrize("t0", [2.0, 5.0])
def test_hard_splice_on_a_later_version_drifts_as_on_l1(
    small_eight: tuple[dmp.DMP, dmp.DMP], t0: float
) -> None:
    # The same 8 mm correction, with sensor noise, spliced in hard on L1 and on L2 (whose
    # smooth edit covers 5.3-7.8 s: the segment from 5 s overlaps it): the paper's drift,
    # the same on both versions, a few mm.
    out = []
    for ln in small_eight:
        base = ln.rollout().as_trajectory()
        d3 = _bump_correction(base, t0, t0 + 1.5, np.array([0.0, 0.008, 0.0]), 0.5, 500.0)
        noise = np.random.default_rng(1).normal(0.0, 1e-4, d3.y.shape)
        d3 = Trajectory(d3.t, d3.y + noise, d3.impedance)
        m = adapt(ln, d3, splice="hard").metrics
        assert m.mse_after_segment[1] < m.mse_before_segment[1] / 5
        out.append((m.outside_rms_mm, m.outside_max_mm))
    (rms1, max1), (rms2, max2) = out
    assert max(rms1, rms2) < 2.0
    assert max(max1, max2) < 5.0
    assert abs(rms2 - rms1) < 0.5


def _peak_acceleration(traj: Trajectory) -> float:
    """Largest |acceleration| of a sampled trajectory, m/s² (second differences)."""
    acc = np.gradient(np.gradient(traj.y, traj.t, axis=0), traj.t, axis=0)
    return float(np.abs(acc).max())


@settings(max_examples=10, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    duration=st.sampled_from([4.0, 10.0, 30.0]),
    rate=st.sampled_from([200.0, 500.0]),
    end_offset_mm=st.floats(0.3, 15.0),
    at_end=st.booleans(),
)
def test_accelerations_stay_within_twice_the_demonstrations(
    seed: int, duration: float, rate: float, end_offset_mm: float, at_end: bool
) -> None:
    # A demonstration ending at rest, L1, and L2 corrected over a segment that reaches
    # the start, or the end while the operator still pushes there: the goal stays L1's, so
    # the taper takes the correction back to it. Its length was set for a fixed 1 m/s²
    # (0.58 m/s² added), 5-6x a slow demonstration's peak, in the last ~12 ms.
    rng = np.random.default_rng(seed)
    d1 = random_rest_to_rest(rng, duration_s=duration, rate_hz=rate, amplitude_m=0.05)
    limit = 2.0 * _peak_acceleration(d1)
    l1 = dmp.learn(d1)
    r1 = l1.rollout()
    assert np.abs(r1.ydd).max() <= limit
    t = r1.t
    direction = rng.normal(size=3)
    rise = 0.2 * duration
    # a correction whose own acceleration is at most a quarter of the demonstration's
    size = min(end_offset_mm / 1000.0, 0.25 * limit / 2 / (2 * (np.pi / (1.5 * rise)) ** 2))
    offset = direction / np.linalg.norm(direction) * size
    if at_end:  # pushed from 70 % on, still pushing at the end
        s, flags = np.clip((t - 0.7 * duration) / rise, 0, 1), t >= 0.7 * duration
        s = dmp.min_jerk(s)[0]
    else:  # from the start (where L1 starts) until 30 %, let go by then
        flags = t <= 0.3 * duration
        s = np.where(flags, np.sin(np.pi * t / (1.5 * rise)) ** 2, 0.0)
    d2 = Trajectory(t, r1.y + s[:, None] * offset, flags)
    r2 = adapt(l1, d2)
    assert (r2.segment.i1 == t.size - 1) if at_end else (r2.segment.i0 == 0)
    ydd = np.abs(r2.after_rollout.ydd).max(axis=1)
    k = max(3, round(0.012 * rate))  # the first and last 12 ms, and everywhere
    assert ydd[:k].max() <= limit
    assert ydd[-k:].max() <= limit
    assert ydd.max() <= limit
