"""Smoothing a raw closed trace into a periodic quintic spline curve.

Method (docs/tracks.md gives the reasoning and the numbers):

* x(t) and y(t) are periodic quintic B-splines on uniform knots 1 m apart in a parameter t that
  is (after a few parameter-correction passes) the arc length of the fitted curve itself.
* They minimise  sum_j |r(t_j) - p_j|^2 / sigma^2 + lambda int |r'''(t)|^2 dt.  For a unit-speed
  curve |r'''|^2 = (dC/ds)^2 + C^4, so the penalty is mostly on the rate of change of curvature,
  the quantity a driver feels as steering rate; straights and steady arcs cost little.
* sigma, the lateral noise of the points, is estimated from the data themselves (a
  difference-based estimator from 5-point local quadratic fits), and lambda is set by the
  discrepancy principle: the mean of (e_j / sigma)^2 over the raw points is 1, e_j being the
  orthogonal distance from point j to the curve.  The data decide how hard to smooth: a surveyed
  centreline (sigma of millimetres) is reproduced almost exactly, a noisy trace is smoothed just
  enough that its residuals look like its own noise, and no more (which would round the corners).
* A polyline segment longer than ``STRAIGHT_MIN_M`` is a straight held by its two end points (a
  lap-timer trace drops the points in between); pseudo-points along the chord keep the fit on it.
  Without them the spline bows across a 400 m gap.  They take part in the fit but not in sigma,
  in the discrepancy or in the reported deviations.
* After each fit the points are projected onto the curve (foot points) and t_j is replaced by
  the arc length at the foot point, so the residuals are orthogonal distances and the penalty is
  taken over arc length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.interpolate import BSpline, CubicHermiteSpline

# Degree 5 makes curvature (a second derivative) C^3 in t, so the optimal-control problem sees a
# smooth C(s) with a smooth derivative.
DEGREE = 5
# Penalty on the third derivative: rate of change of curvature (see module docstring).
PENALTY_ORDER = 3
# Knot spacing of the smoothing spline, m.  Finer than any feature a car can follow (the tightest
# FE corners have R ~ 8 m) and than the 1 m spacing of the densest surveyed data; the penalty, not
# the knots, sets the smoothness.
KNOT_SPACING_M = 1.0
# A raw segment longer than this is taken as a straight (lap-timer traces hold straights by their
# two end points; the Marrakesh trace's curved sections never go beyond 76 m between points).
STRAIGHT_MIN_M = 100.0
# Spacing of the pseudo-points laid along such a straight, m (the median spacing of GPS traces).
PSEUDO_SPACING_M = 5.0
# Noise windows longer than this bridge gaps where a quadratic is a poor model of the road, m.
NOISE_WINDOW_MAX_M = 50.0
# Noise windows turning more than this (a hairpin at 5 m spacing) are poorly modelled too, rad.
NOISE_WINDOW_MAX_TURN_RAD = np.radians(30.0)
# Fewest usable windows for the estimate; with fewer, all windows are used.
NOISE_MIN_WINDOWS = 5
# Noise floor, m: data files carry 0.1 mm or coarser coordinates; never ask the spline to fit
# closer than that.
NOISE_FLOOR_M = 1e-4
# Search range of log10(lambda / m^3): from near-interpolation of 0.1 mm data to a near-circle.
LOG_LAMBDA_RANGE = (-4.0, 16.0)
# Parameter-correction passes (foot-point reparametrisation); the fit converges in 2-3.
PASSES = 3


@dataclass
class SmoothCurve:
    """A closed smooth curve r(t) = (x(t), y(t)), t in [0, period), and how it was fitted."""

    x: BSpline
    y: BSpline
    period: float
    lam: float  # smoothing weight lambda, m^3 (the misfit, residual / sigma, is dimensionless)
    sigma_m: float  # noise level sigma used as weight and in the discrepancy criterion, m
    n_pseudo: int  # pseudo-points laid along long straights
    t_raw: np.ndarray  # foot-point parameters of the raw points

    def derivs(self, t: np.ndarray, nu: int) -> tuple[np.ndarray, np.ndarray]:
        return self.x(t, nu), self.y(t, nu)


def estimate_noise_m(xy: np.ndarray) -> float:
    """Lateral noise sigma of a closed polyline, m, from 5-point local quadratic fits.

    Each window of five consecutive points is rotated so its chord is the abscissa and a quadratic
    is fitted to the lateral offsets, leaving 2 degrees of freedom: RSS ~ sigma^2 chi^2_2, whose
    median is 2 ln 2 sigma^2.  Windows that are long (across a gap) or turn a lot (a hairpin at
    5 m spacing) are poorly modelled by a quadratic and are left out; the median over the rest
    ignores the few where the model still fails.  (Difference-based variance estimators of this
    kind go back to Rice 1984 and Gasser, Sroka & Jennen-Steinmetz 1986.)
    """
    m = len(xy)
    idx = (np.arange(m)[:, None] + np.arange(-2, 3)[None, :]) % m
    win = xy[idx]  # (m, 5, 2)
    chord = win[:, -1] - win[:, 0]
    u = chord / np.maximum(np.linalg.norm(chord, axis=1, keepdims=True), 1e-12)
    nrm = np.column_stack([-u[:, 1], u[:, 0]])
    rel = win - win[:, 2:3]
    X = np.einsum("wpk,wk->wp", rel, u)
    Y = np.einsum("wpk,wk->wp", rel, nrm)
    span = np.linalg.norm(np.diff(win, axis=1), axis=2).sum(axis=1)
    d_first, d_last = win[:, 1] - win[:, 0], win[:, 4] - win[:, 3]
    turn = np.abs(np.arctan2(d_first[:, 0] * d_last[:, 1] - d_first[:, 1] * d_last[:, 0],
                             np.einsum("wk,wk->w", d_first, d_last)))
    good = np.flatnonzero((span <= NOISE_WINDOW_MAX_M) & (turn <= NOISE_WINDOW_MAX_TURN_RAD))
    if good.size < NOISE_MIN_WINDOWS:
        good = np.arange(m)
    rss = np.empty(good.size)
    for k, i in enumerate(good):
        A = np.column_stack([np.ones(5), X[i], X[i] ** 2])
        coef, *_ = np.linalg.lstsq(A, Y[i], rcond=None)
        rss[k] = np.sum((Y[i] - A @ coef) ** 2)
    return max(float(np.sqrt(np.median(rss) / (2 * np.log(2)))), NOISE_FLOOR_M)


def pseudo_points(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closed polyline with pseudo-points along segments longer than STRAIGHT_MIN_M.

    Returns the points and a mask that is True for raw points.
    """
    m = len(xy)
    pts, raw = [], []
    for i in range(m):
        a, b = xy[i], xy[(i + 1) % m]
        length = float(np.linalg.norm(b - a))
        pts.append(a[None, :])
        raw.append([True])
        if length > STRAIGHT_MIN_M:
            n = int(np.ceil(length / PSEUDO_SPACING_M))
            f = np.arange(1, n)[:, None] / n
            pts.append(a + f * (b - a))
            raw.append([False] * (n - 1))
    return np.vstack(pts), np.concatenate(raw).astype(bool)


def _knots(n: int, period: float) -> np.ndarray:
    return np.arange(-DEGREE, n + DEGREE + 1) * (period / n)


def _design(t: np.ndarray, n: int, period: float) -> sp.csr_matrix:
    """Periodic B-spline design matrix: column j is basis j wrapped modulo n."""
    tt = np.mod(t, period)
    B = BSpline.design_matrix(tt, _knots(n, period), DEGREE, extrapolate=False).tocoo()
    return sp.csr_matrix((B.data, (B.row, np.mod(B.col, n))), shape=(len(t), n))


def _penalty(n: int, period: float) -> sp.csr_matrix:
    """Gram matrix int B_i^(q) B_j^(q) dt for the periodic basis (circulant, exact by Gauss quadrature)."""
    q = PENALTY_ORDER
    basis = BSpline.basis_element(np.arange(DEGREE + 2, dtype=float), extrapolate=False).derivative(q)
    xg, wg = np.polynomial.legendre.leggauss(DEGREE + 1)
    stencil = np.zeros(DEGREE + 1)
    for a in range(DEGREE + 1):  # knot intervals of the unit-spaced basis element
        xq = a + 0.5 * (xg + 1)
        f0 = np.nan_to_num(basis(xq))
        for j in range(DEGREE + 1):
            stencil[j] += 0.5 * np.sum(wg * f0 * np.nan_to_num(basis(xq - j)))
    stencil /= (period / n) ** (2 * q - 1)
    rows, cols, vals = [], [], []
    i = np.arange(n)
    for j, v in enumerate(stencil):
        for sign in (1, -1) if j else (1,):
            rows.append(i)
            cols.append(np.mod(i + sign * j, n))
            vals.append(np.full(n, v))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _periodic_spline(coef: np.ndarray, n: int, period: float) -> BSpline:
    return BSpline(_knots(n, period), coef[np.mod(np.arange(n + DEGREE), n)], DEGREE, extrapolate="periodic")


def project_to_curve(x: BSpline, y: BSpline, pts: np.ndarray, t0: np.ndarray, max_step: float,
                     iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Foot points of ``pts`` on the curve (x(t), y(t)) by Newton's method from ``t0``.

    Returns the foot parameters and the signed distances (positive when the point lies to the
    LEFT of the curve, i.e. along the normal (-y', x')).
    """
    t = np.array(t0, dtype=float)
    for _ in range(iterations):
        rx, ry = x(t) - pts[:, 0], y(t) - pts[:, 1]
        dx, dy = x(t, 1), y(t, 1)
        g = dx * rx + dy * ry
        h = x(t, 2) * rx + y(t, 2) * ry + dx * dx + dy * dy
        # Near a centre of curvature the Hessian can vanish; fall back to a gradient step there.
        step = np.where(h > 1e-9, g / np.where(h > 1e-9, h, 1.0), g / np.maximum(dx * dx + dy * dy, 1e-12))
        t -= np.clip(step, -max_step, max_step)
        if np.max(np.abs(step)) < 1e-10:
            break
    dx, dy = x(t, 1), y(t, 1)
    e = ((pts[:, 0] - x(t)) * -dy + (pts[:, 1] - y(t)) * dx) / np.hypot(dx, dy)
    return t, e


def arc_length_table(x: BSpline, y: BSpline, period: float, step: float = 0.1):
    """Arc length s(t) on a fine t table (4-point Gauss-Legendre per interval) and the speed |r'(t)|."""
    n = max(int(np.ceil(period / step)), 16)
    t = np.linspace(0.0, period, n + 1)
    xg, wg = np.polynomial.legendre.leggauss(4)
    half = 0.5 * (t[1:] - t[:-1])
    tq = (0.5 * (t[1:] + t[:-1]))[:, None] + half[:, None] * xg[None, :]
    speed_q = np.hypot(x(tq, 1), y(tq, 1))
    s = np.concatenate([[0.0], np.cumsum((speed_q * wg).sum(axis=1) * half)])
    return t, s, np.hypot(x(t, 1), y(t, 1))


class _Problem:
    """The penalised least-squares system for one parametrisation t of the points."""

    def __init__(self, pts: np.ndarray, weights: np.ndarray, t: np.ndarray, period: float):
        self.n = max(int(round(period / KNOT_SPACING_M)), 2 * DEGREE + 2)
        self.period = period
        B = _design(t, self.n, period)
        self.G = (B.T @ sp.diags(weights) @ B).tocsc()
        self.rhs = np.asarray(B.T @ (weights[:, None] * pts))
        self.pen = _penalty(self.n, period).tocsc()

    def solve(self, log_lam: float) -> tuple[BSpline, BSpline]:
        coef = spla.splu((self.G + 10.0**log_lam * self.pen).tocsc()).solve(self.rhs)
        return (_periodic_spline(coef[:, 0], self.n, self.period),
                _periodic_spline(coef[:, 1], self.n, self.period))


def fit_closed_curve(xy: np.ndarray) -> SmoothCurve:
    """Fit the periodic smoothing spline to a closed polyline of unique points (see module docstring).

    Minimises sum_j |r(t_j) - p_j|^2 / sigma^2 + lambda int |r'''|^2 dt; lambda solves the
    discrepancy equation mean_j (e_j / sigma)^2 = 1 over the raw points (e_j: orthogonal distance).
    """
    sigma = estimate_noise_m(xy)
    pts, is_raw = pseudo_points(xy)
    # Residuals are measured in units of sigma, which makes lambda independent of the data's scale.
    weights = np.full(len(pts), 1.0 / sigma**2)
    seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    period = float(seg.sum())
    bracket = LOG_LAMBDA_RANGE
    for _ in range(PASSES):
        prob = _Problem(pts, weights, t, period)
        max_step = 2.0 * period / prob.n

        def misfit(log_lam: float, prob=prob, t=t, max_step=max_step) -> float:
            sx, sy = prob.solve(log_lam)
            _, e = project_to_curve(sx, sy, pts, t, max_step)
            return float(np.mean((e[is_raw] / sigma) ** 2))

        log_lam = _bisect_discrepancy(misfit, bracket)
        sx, sy = prob.solve(log_lam)
        tf, _ = project_to_curve(sx, sy, pts, t, max_step)
        # Parameter correction: the new t_j is the arc length at the foot point.
        tab_t, tab_s, _ = arc_length_table(sx, sy, period)
        t = np.interp(np.mod(tf, period), tab_t, tab_s)
        period = float(tab_s[-1])
        bracket = (log_lam - 1.0, log_lam + 1.0)
    prob = _Problem(pts, weights, t, period)
    sx, sy = prob.solve(log_lam)
    t_raw, _ = project_to_curve(sx, sy, pts[is_raw], t[is_raw], 2.0 * period / prob.n)
    return SmoothCurve(x=sx, y=sy, period=period, lam=10.0**log_lam, sigma_m=sigma,
                       n_pseudo=int((~is_raw).sum()), t_raw=np.mod(t_raw, period))


def _bisect_discrepancy(misfit, bracket: tuple[float, float]) -> float:
    """log10(lambda) where the normalised misfit mean((e_j / sigma)^2) is 1.

    The misfit grows with lambda.  The bracket is widened to LOG_LAMBDA_RANGE if the answer lies
    outside it; at the ends of that range the end is returned.
    """
    lo, hi = bracket
    if misfit(lo) >= 1.0:
        lo, hi = LOG_LAMBDA_RANGE[0], lo
        if misfit(lo) >= 1.0:
            return lo
    elif misfit(hi) <= 1.0:
        lo, hi = hi, LOG_LAMBDA_RANGE[1]
        if misfit(hi) <= 1.0:
            return hi
    while hi - lo > 0.01:
        mid = 0.5 * (lo + hi)
        if misfit(mid) > 1.0:
            hi = mid
        else:
            lo = mid
    return lo


def resample_by_arc_length(curve: SmoothCurve, t_start: float, n: int):
    """Sample the curve at n points uniformly spaced in arc length, starting at parameter t_start.

    Returns (length_m, x, y, psi) with psi = atan2(y', x') (wrapped; the caller unwraps).
    """
    tab_t, tab_s, speed = arc_length_table(curve.x, curve.y, curve.period)
    length = float(tab_s[-1])
    # t(s) as a cubic Hermite spline with dt/ds = 1/|r'|: exact to ~1e-12 on the 0.1 m table.
    t_of_s = CubicHermiteSpline(tab_s, tab_t, 1.0 / speed)
    s0 = float(np.interp(np.mod(t_start, curve.period), tab_t, tab_s))
    s = np.mod(s0 + np.arange(n) * (length / n), length)
    t = t_of_s(s)
    dx, dy = curve.derivs(t, 1)
    return length, curve.x(t), curve.y(t), np.arctan2(dy, dx)
