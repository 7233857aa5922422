"""Function approximators for DMP forcing terms, behind one small interface.

Every approximator maps normalised time ``u = t / tau`` (a monotone
re-parametrisation of the DMP phase ``x = exp(-alpha_x * u)``) to values in
``d`` dimensions. It declares what it regresses:

``target = "forcing"``
    the forcing term itself, computed from the demonstration by numerical
    differentiation (the classic DMP recipe, and the paper's).
``target = "position"``
    the demonstration's deviation ``e = y - p`` from the DMP's moving
    attractor ``p``; the DMP obtains the forcing term from it analytically,
    ``f = e'' + alpha_z e' + alpha_z beta_z e`` (see :mod:`lap_common.core.dmp`),
    so the approximator must provide derivatives up to order 2.

Samples from several demonstrations may be concatenated in one ``fit`` call
(``u`` need not be sorted), which is what a GMR approximator over several
demonstrations will do; the two approximators here accept that too.

Shipped approximators
---------------------
:class:`LWR`
    The paper's: per-kernel locally weighted regression of the gated
    forcing target on normalised Gaussian kernels in phase (Schaal et al.;
    the paper's Eq. 2-3). Each kernel's weight is fitted on its own, which is
    what biases the fit where kernels overlap and the target is curved (the
    "phase lag" the paper's discussion mentions), and it needs the
    twice-differentiated, noise-amplifying forcing target.
:class:`BSplineLS` (the default)
    Penalised least squares on a clamped quintic B-spline basis in
    position space (Eilers & Marx P-splines). Why it is better here:

    * it fits positions, so sensor noise is not differentiated twice before
      the fit, and the fit minimises the reproduction error directly;
    * the solution is the global least-squares optimum over all weights (no
      per-kernel bias), yet the basis is local: a B-spline has compact
      support over ``degree + 1`` knot intervals, so a change of the data in
      one region moves only the nearby weights, and segment re-learning stays
      local;
    * derivatives are exact, so the forcing term is an exact function of the
      weights and the DMP rollout reproduces the fitted curve exactly;
    * the normal equations are banded: O(n) in the number of samples;
    * value and slope are clamped to zero at both ends, so a rest-to-rest
      demonstration gives a rollout that starts and stops at rest without a
      transient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy.interpolate import BSpline

from lap_common.core.defaults import APPROXIMATOR_NAMES

FloatArray = NDArray[np.float64]
Target = Literal["position", "forcing"]


@runtime_checkable
class FittedFunction(Protocol):
    """A fitted function of normalised time ``u``."""

    def __call__(self, u: FloatArray, nu: int = 0) -> FloatArray:
        """Evaluate the ``nu``-th derivative w.r.t. ``u`` at ``u`` (shape (n,)) → (n, d)."""
        ...

    def derivatives(self, u: FloatArray, orders: int = 3) -> list[FloatArray]:
        """The value and derivatives up to ``orders - 1`` together, each (n, d)."""
        ...


@runtime_checkable
class FunctionApproximator(Protocol):
    """Learns a :class:`FittedFunction` from samples."""

    @property
    def name(self) -> str: ...
    @property
    def target(self) -> Target: ...
    @property
    def n_basis(self) -> int: ...

    def fit(
        self, u: FloatArray, values: FloatArray, *, alpha_x: float, clamp: bool = False
    ) -> FittedFunction:
        """Fit ``values`` (shape (n, d)) sampled at ``u`` (shape (n,)).

        ``alpha_x`` is the decay of the DMP's canonical system (for phase
        based kernels); ``clamp`` asks for zero value and slope at u = 0 and
        u = 1 (position targets of rest-to-rest movements).
        """
        ...


# --------------------------------------------------------------------- LWR


@dataclass(frozen=True)
class LWRFunction:
    """Gated normalised-Gaussian forcing term ``f(x) = x * sum(psi w) / sum(psi)``."""

    centres: FloatArray  # (k,) kernel centres in phase x
    widths: FloatArray  # (k,) kernel standard deviations in phase x
    weights: FloatArray  # (k, d)
    alpha_x: float

    def __call__(self, u: FloatArray, nu: int = 0) -> FloatArray:
        return self.derivatives(u, nu + 1)[nu]

    def derivatives(self, u: FloatArray, orders: int = 1) -> list[FloatArray]:
        if orders != 1:
            raise ValueError("an LWR forcing term has no analytic derivatives; use BSplineLS")
        x = np.exp(-self.alpha_x * np.asarray(u, dtype=np.float64))
        psi = _gaussians(x, self.centres, self.widths)
        out: FloatArray = x[:, None] * (psi @ self.weights) / psi.sum(axis=1)[:, None]
        return [out]


def _gaussians(x: FloatArray, centres: FloatArray, widths: FloatArray) -> FloatArray:
    """Kernel activations psi_i(x), shape (n, k); floored so the normaliser never vanishes."""
    z = (x[:, None] - centres[None, :]) / widths[None, :]
    psi: FloatArray = np.exp(-0.5 * z * z)
    psi += 1e-300
    return psi


@dataclass(frozen=True)
class LWR:
    """The paper's locally weighted regression on Gaussian kernels in phase.

    Kernel centres are spaced evenly in normalised time (so exponentially in
    phase, ``c_i = exp(-alpha_x u_i)``); the standard deviation in phase of
    each is ``overlap * alpha_x * du * c_i`` which gives neighbours the same
    overlap everywhere. Weights, per kernel i and dimension j (the gating
    ``s = x``; no ``g - y0`` factor, so closed curves work):
    ``w_ij = sum_k psi_i(x_k) s_k f_kj / sum_k psi_i(x_k) s_k**2``.
    Kernels that see no data (segment fits) are dropped, not set to zero.
    """

    n_basis: int = 100
    overlap: float = 0.7
    name: str = field(default="lwr", init=False)
    target: Target = field(default="forcing", init=False)

    def __post_init__(self) -> None:
        if self.n_basis < 2:
            raise ValueError(f"LWR needs at least 2 kernels, got n_basis={self.n_basis}")
        if not self.overlap > 0:
            raise ValueError(f"overlap must be > 0, got {self.overlap}")

    def fit(
        self, u: FloatArray, values: FloatArray, *, alpha_x: float, clamp: bool = False
    ) -> LWRFunction:
        del clamp  # a forcing target has no end constraints
        u_c = np.linspace(0.0, 1.0, self.n_basis)
        centres = np.exp(-alpha_x * u_c)
        widths = self.overlap * alpha_x * (u_c[1] - u_c[0]) * centres
        x = np.exp(-alpha_x * u)
        psi = _gaussians(x, centres, widths)
        den = psi.T @ (x * x)
        num = psi.T @ (x[:, None] * values)
        active = den > 1e-8 * den.max()
        return LWRFunction(
            centres[active], widths[active], num[active] / den[active, None], alpha_x
        )


# ------------------------------------------------------------ B-spline LS


class SplineFunction:
    """A B-spline in ``u``, zero outside its knot span.

    Stored as the Taylor coefficients of each polynomial piece at its left
    break, so that a value and its derivatives are one gather and a Horner
    scheme, evaluated together (the rollout needs e, e' and e'').
    """

    def __init__(self, spline: BSpline) -> None:
        self.spline = spline
        k = spline.k
        self.breaks: FloatArray = np.unique(spline.t[k : spline.t.size - k])
        left = self.breaks[:-1]
        # taylor[m] = spline^(m)(left) / m!, shape (k + 1, d, pieces): the
        # gather below takes scalars along the last, contiguous axis
        self.taylor: FloatArray = np.ascontiguousarray(
            np.stack([np.asarray(spline(left, nu=m)).T / math.factorial(m) for m in range(k + 1)])
        )
        # scaled[nu][m - nu] = taylor[m] * m! / (m - nu)!: Horner coefficients of the
        # nu-th derivative, precomputed for nu = 0, 1, 2
        self.scaled: list[FloatArray] = [
            np.stack(
                [
                    self.taylor[m] * (math.factorial(m) / math.factorial(m - nu))
                    for m in range(nu, k + 1)
                ]
            )
            for nu in range(min(3, k + 1))
        ]

    @property
    def lo(self) -> float:
        return float(self.breaks[0])

    @property
    def hi(self) -> float:
        return float(self.breaks[-1])

    def derivatives(self, u: FloatArray, orders: int = 3) -> list[FloatArray]:
        """Value and derivatives up to ``orders - 1`` at ``u`` (n,), each (n, d)."""
        u = np.asarray(u, dtype=np.float64)
        if orders > len(self.scaled):
            raise ValueError(f"derivatives up to order {len(self.scaled) - 1} only")
        piece = np.clip(np.searchsorted(self.breaks, u, side="right") - 1, 0, self.breaks.size - 2)
        s = u - self.breaks[piece]
        outside = (u < self.lo) | (u > self.hi)
        out = []
        for nu in range(orders):
            coef = np.take(self.scaled[nu], piece, axis=2)  # (terms, d, n)
            acc = coef[-1].copy()
            for m in range(coef.shape[0] - 2, -1, -1):
                acc *= s
                acc += coef[m]
            if outside.any():
                acc[:, outside] = 0.0
            out.append(np.ascontiguousarray(acc.T))
        return out

    def __call__(self, u: FloatArray, nu: int = 0) -> FloatArray:
        return self.derivatives(u, nu + 1)[nu]


def _basis(u: FloatArray, knots: FloatArray, k: int) -> tuple[NDArray[np.intp], FloatArray]:
    """Non-zero B-spline basis values at ``u`` (n,): first index (n,) and values (k + 1, n).

    Cox-de Boor recursion, vectorised over the samples (Piegl & Tiller, A2.2).
    """
    span = np.clip(np.searchsorted(knots, u, side="right") - 1, k, knots.size - k - 2)
    vals = [np.ones_like(u)]
    left = [np.empty(0)] + [u - knots[span + 1 - j] for j in range(1, k + 1)]
    right = [np.empty(0)] + [knots[span + j] - u for j in range(1, k + 1)]
    for j in range(1, k + 1):
        saved = np.zeros_like(u)
        for r in range(j):
            temp = vals[r] / (right[r + 1] + left[j - r])
            vals[r] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        vals.append(saved)
    return span - k, np.stack(vals)


def _normal_equations(
    first: NDArray[np.intp], vals: FloatArray, values: FloatArray, n_basis: int
) -> tuple[FloatArray, FloatArray]:
    """B^T B (n_basis, n_basis) and B^T values (n_basis, d) from the banded basis.

    Samples are summed per knot span first (``np.add.reduceat`` over runs of
    equal ``first``), then the few per-span sums are placed into the band.
    """
    k1 = vals.shape[0]
    if np.any(np.diff(first) < 0):  # e.g. stacked demonstrations
        order = np.argsort(first, kind="stable")
        first, vals, values = first[order], vals[:, order], values[order]
    starts = np.flatnonzero(np.concatenate([[True], np.diff(first) != 0]))
    spans = first[starts]
    normal = np.zeros((n_basis, n_basis))
    product = np.empty(vals.shape[1])
    for rr in range(k1):
        for cc in range(rr, k1):
            np.multiply(vals[rr], vals[cc], out=product)
            normal[spans + rr, spans + cc] += np.add.reduceat(product, starts)
    normal = normal + np.triu(normal, 1).T
    rhs_sums = np.add.reduceat(vals[:, :, None] * values[None], starts, axis=1)  # (k1, spans, d)
    rhs = np.zeros((n_basis, values.shape[1]))
    for rr in range(k1):
        rhs[spans + rr] += rhs_sums[rr]
    return normal, rhs


@dataclass(frozen=True)
class BSplineLS:
    """Penalised least-squares B-spline (P-spline) over the span of the data.

    ``n_basis`` coefficients on uniform knots; ``penalty`` is the weight of a
    second-difference penalty on the coefficients relative to the mean
    diagonal of the normal matrix: it only matters where data are sparse
    (it keeps the system well-posed when there are fewer samples than basis
    functions), and is negligible elsewhere.
    """

    n_basis: int = 100
    degree: int = 5
    penalty: float = 1e-6
    name: str = field(default="bspline", init=False)
    target: Target = field(default="position", init=False)

    def __post_init__(self) -> None:
        if self.degree < 3:
            raise ValueError(f"degree must be >= 3 (the forcing term needs f''), got {self.degree}")
        if self.n_basis < self.degree + 5:
            raise ValueError(
                f"n_basis must be >= degree + 5 = {self.degree + 5}, got {self.n_basis}"
            )
        if not self.penalty >= 0:
            raise ValueError(f"penalty must be >= 0, got {self.penalty}")

    def fit(
        self,
        u: FloatArray,
        values: FloatArray,
        *,
        alpha_x: float = 0.0,
        clamp: bool = False,
        span: tuple[float, float] | None = None,
    ) -> SplineFunction:
        """Fit on ``span`` (default ``[0, 1]`` when clamped, else the data's range)."""
        del alpha_x  # knots are uniform in u, i.e. in time
        k = self.degree
        lo, hi = span if span is not None else (0.0, 1.0) if clamp else (u.min(), u.max())
        n_inner = self.n_basis - k + 1
        knots = np.concatenate([np.full(k, lo), np.linspace(lo, hi, n_inner), np.full(k, hi)])
        first, vals = _basis(np.clip(u, lo, hi), knots, k)
        normal, rhs = _normal_equations(first, vals, values, self.n_basis)
        free = np.arange(self.n_basis)
        if clamp:  # zero value and slope at both ends: first/last two coefficients are 0
            free = free[2:-2]
        normal = normal[np.ix_(free, free)]
        rhs = rhs[free]
        if self.penalty > 0:
            d2 = np.diff(np.eye(free.size), 2, axis=0)
            normal += self.penalty * np.trace(normal) / free.size * (d2.T @ d2)
        coef = np.zeros((self.n_basis, values.shape[1]))
        coef[free] = scipy.linalg.solve(normal, rhs, assume_a="pos")
        return SplineFunction(BSpline(knots, coef, k, extrapolate=False))


APPROXIMATORS: dict[str, type[LWR] | type[BSplineLS]] = {"bspline": BSplineLS, "lwr": LWR}
assert tuple(APPROXIMATORS) == APPROXIMATOR_NAMES


def make_approximator(name: str, n_basis: int = 100) -> LWR | BSplineLS:
    """Build an approximator by name (``bspline`` or ``lwr``)."""
    try:
        cls = APPROXIMATORS[name]
    except KeyError:
        raise ValueError(
            f"unknown approximator {name!r}; choose one of {', '.join(APPROXIMATORS)}"
        ) from None
    return cls(n_basis=n_basis)
