"""DMP learning and rollout: behaviour, not magic numbers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from lap_common.core import dmp
from lap_common.core.approximators import LWR, BSplineLS, make_approximator
from lap_common.core.examples import EightSpec, eight_demo, random_rest_to_rest
from lap_common.core.trajectory import Trajectory

#: Reproduction tolerance of the default approximator on smooth demos, m.
REPRODUCTION_TOL_M = 5e-5

demos = st.builds(
    lambda seed, duration, rate, closed: random_rest_to_rest(
        np.random.default_rng(seed), duration_s=duration, rate_hz=rate, closed=closed
    ),
    seed=st.integers(0, 2**32 - 1),
    duration=st.sampled_from([1.0, 2.5, 10.0, 60.0]),
    rate=st.sampled_from([100.0, 250.0, 1000.0]),
    closed=st.booleans(),
)


@settings(max_examples=30, deadline=None)
@given(demo=demos)
def test_rollout_starts_at_start_ends_at_goal_and_reproduces_demo(demo: Trajectory) -> None:
    model = dmp.learn(demo)
    roll = model.rollout()
    assert roll.t.shape == demo.t.shape
    assert roll.t[-1] == pytest.approx(demo.duration_s)
    np.testing.assert_allclose(roll.y[0], demo.y[0], atol=1e-12)
    np.testing.assert_allclose(roll.y[-1], demo.y[-1], atol=1e-6)
    assert np.abs(roll.y - demo.y).max() < REPRODUCTION_TOL_M
    # starts and ends at rest, as the demonstration does
    assert np.abs(roll.yd[0]).max() < 1e-9
    assert np.abs(roll.yd[-1]).max() < 1e-4


@settings(max_examples=20, deadline=None)
@given(demo=demos, speed=st.floats(0.25, 4.0))
def test_temporal_scaling_keeps_the_path_and_scales_time(demo: Trajectory, speed: float) -> None:
    model = dmp.learn(demo)
    normal = model.rollout()
    scaled = model.rollout(duration_s=demo.duration_s / speed, n=normal.t.size)
    assert scaled.t[-1] == pytest.approx(demo.duration_s / speed)
    np.testing.assert_allclose(scaled.y, normal.y, atol=1e-9)
    np.testing.assert_allclose(scaled.yd, normal.yd * speed, atol=1e-9 * speed)
    np.testing.assert_allclose(scaled.ydd, normal.ydd * speed**2, atol=1e-8 * speed**2)


@settings(max_examples=20, deadline=None)
@given(demo=demos, offset=st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3))
def test_new_goal_is_reached_at_rest_and_keeps_the_shape(
    demo: Trajectory, offset: list[float]
) -> None:
    model = dmp.learn(demo)
    goal = model.goal + np.array(offset)
    roll = model.rollout(goal=goal)
    np.testing.assert_allclose(roll.y[0], demo.y[0], atol=1e-12)
    np.testing.assert_allclose(roll.y[-1], goal, atol=1e-6)
    assert np.abs(roll.yd[-1]).max() < 1e-4
    # no jump at the start: the attractor moves along a minimum-jerk ramp
    assert np.abs(roll.ydd[0] - model.rollout().ydd[0]).max() < 1e-9
    # the deviation from the straight-line attractor (the shape) is unchanged
    base = model.rollout()
    p_old, _, _ = dmp.attractor(base.u, model.y0, model.goal)
    p_new, _, _ = dmp.attractor(roll.u, model.y0, goal)
    np.testing.assert_allclose(roll.y - p_new, base.y - p_old, atol=1e-9)


def test_closed_curve_start_equal_to_goal_learns_like_any_other() -> None:
    demo = eight_demo(EightSpec(duration_s=10.0))
    assert np.allclose(demo.y[0], demo.y[-1])
    roll = dmp.learn(demo).rollout()
    # the eight has more detail per kernel than the random curves: 0.1 mm
    assert np.abs(roll.y - demo.y).max() < 1e-4
    assert np.sqrt(np.mean((roll.y - demo.y) ** 2)) < REPRODUCTION_TOL_M / 2


def _ode_solution(model: dmp.DMP, u: np.ndarray) -> np.ndarray:
    """The DMP's transformation system integrated by a high-accuracy adaptive solver."""
    p = model.params

    def rhs(ui: float, s: np.ndarray) -> np.ndarray:
        f = model.forcing_term(np.array([ui]))[0]
        return np.concatenate([s[3:], f - p.alpha_z * s[3:] - p.stiffness * s[:3]])

    sol = solve_ivp(rhs, (0.0, 1.0), np.zeros(6), t_eval=u, rtol=1e-11, atol=1e-13)
    att, _, _ = dmp.attractor(u, model.y0, model.goal)
    out: np.ndarray = att + sol.y[:3].T
    return out


def test_rollout_is_the_exact_solution_of_the_dmp_ode() -> None:
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=200.0))
    # B-spline base: the forcing term is L[e] for a known e, whose response is e
    model = dmp.learn(demo)
    roll = model.rollout()
    assert np.abs(roll.y - _ode_solution(model, roll.u)).max() < 1e-9


def test_integrated_rollout_is_exact_to_the_hold_error() -> None:
    # LWR base: integrated with a first-order hold, exact for a piecewise-linear
    # input; for a smooth one far below a micrometre, falling with the step squared
    demo = eight_demo(EightSpec(duration_s=10.0, rate_hz=200.0))
    model = dmp.learn(demo, LWR())
    roll = model.rollout()
    exact = _ode_solution(model, roll.u)
    err = np.abs(roll.y - exact).max()
    assert err < 1e-6
    steps = max(roll.t.size - 1, dmp.MIN_INTEGRATION_STEPS)  # what the rollout used
    fine = model.rollout(n=2 * steps + 1)
    err_fine = np.abs(fine.y[:: 2 * steps // (roll.t.size - 1)] - exact).max()
    assert err_fine < err / 3  # halving the step: a quarter of the error


def test_rollout_acceleration_has_no_spike_at_start_or_end() -> None:
    rng = np.random.default_rng(7)
    demo = random_rest_to_rest(rng, duration_s=4.0, rate_hz=500.0)
    roll = dmp.learn(demo).rollout()
    demo_acc = np.gradient(np.gradient(demo.y, demo.t, axis=0), demo.t, axis=0)
    edge = slice(0, 50), slice(-50, None)
    for part in edge:
        assert np.abs(roll.ydd[part]).max() <= np.abs(demo_acc[part]).max() * 1.05 + 1e-3


def test_forcing_term_over_phase_is_available_and_vanishes_after_the_movement() -> None:
    model = dmp.learn(eight_demo(EightSpec(duration_s=10.0)))
    u = np.linspace(0.0, 1.2, 601)
    f = model.forcing_term(u)
    assert f.shape == (601, 3)
    assert np.isfinite(f).all()
    assert np.abs(f[u > 1.0]).max() == 0.0
    assert np.abs(f[u <= 1.0]).max() > 0.0
    np.testing.assert_allclose(dmp.phase(np.array([0.0, 1.0]), model.params)[0], 1.0)


def test_lwr_is_the_papers_approximator_and_reproduces_the_demo_less_well() -> None:
    demo = eight_demo(EightSpec(duration_s=10.0))
    lwr = dmp.learn(demo, LWR(n_basis=100)).rollout()
    spline = dmp.learn(demo, BSplineLS(n_basis=100)).rollout()
    err_lwr = np.sqrt(np.mean((lwr.y - demo.y) ** 2))
    err_spline = np.sqrt(np.mean((spline.y - demo.y) ** 2))
    assert err_lwr < 0.005  # it works: the eight within a few mm
    assert err_spline < err_lwr / 10


def test_samples_from_several_demonstrations_can_be_fitted_together() -> None:
    # The interface a GMR approximator needs: stacked, unsorted samples.
    u = np.linspace(0.0, 1.0, 300)
    values = np.sin(2 * np.pi * u)[:, None] * np.sin(np.pi * u)[:, None] ** 2
    stacked_u = np.concatenate([u, u[::-1]])
    stacked = np.concatenate([values + 0.01, values[::-1] - 0.01])
    fitted = BSplineLS(n_basis=30).fit(stacked_u, stacked, alpha_x=4.0)
    np.testing.assert_allclose(fitted(u), values, atol=2e-3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"duration_s": 0.0}, "duration_s"),
        ({"duration_s": float("nan")}, "duration_s"),
        ({"dt_s": -1.0}, "dt_s"),
        ({"goal": np.array([np.nan, 0.0, 0.0])}, "goal"),
        ({"goal": np.zeros(2)}, "goal"),
    ],
)
def test_bad_rollout_arguments_are_named(kwargs: dict[str, object], message: str) -> None:
    model = dmp.learn(eight_demo(EightSpec(duration_s=2.0, rate_hz=100.0)))
    with pytest.raises(ValueError, match=message):
        model.rollout(**kwargs)  # type: ignore[arg-type]


def test_bad_parameters_are_named() -> None:
    with pytest.raises(ValueError, match="alpha_z"):
        dmp.DMPParams(alpha_z=-1.0)
    with pytest.raises(ValueError, match="unknown approximator 'gmm'"):
        make_approximator("gmm")
    with pytest.raises(ValueError, match="n_basis"):
        BSplineLS(n_basis=3)
