"""Lap time as a function of energy per lap: the polynomial fit of eq. 54a and its HDF5 form.

A sweep of energy-capped minimum-lap-time solves gives points (energy cap, energy used, lap time).
Eq. 54a fits a quartic ``t_lap(E_p)`` through them.  Caps the car does not reach are excluded from
the fit: there the lap time no longer depends on the cap, and a polynomial forced through that flat
tail would bend the curve where it matters.  The fitted domain is the range of the binding caps; the
polynomial is never evaluated outside it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from fe_strategy.errors import UserError
from fe_strategy.ocp.conditions import BINDING_TOL_REL, CONDITION_INFO
from fe_strategy.strategy.monotone_fit import FLAT_SLOPE, MONOTONE_SAMPLES, least_squares_non_increasing

#: HDF5 group of a results file that holds the energy curve.
FIT_GROUP = "fits/energy"

#: Energies this close to a domain end count as on it: sums like 34 * (51 / 34) round off.
EDGE_TOL_KWH = 1e-9

#: A cap is binding unless the car used clearly less than it (the one declaration: ocp.conditions).
DEFAULT_BINDING_TOL_KWH = CONDITION_INFO["energy_cap_kwh"].binding_tol
DEFAULT_BINDING_TOL_REL = BINDING_TOL_REL


class CurveDomainError(UserError, ValueError):
    """An energy per lap outside the fitted domain of an :class:`EnergyCurve`."""


def _horner(coefficients: tuple[float, ...], x: float) -> float:
    # Plain floats: the race planner evaluates the curve a few hundred thousand times per plan.
    value = 0.0
    for c in coefficients:
        value = value * x + c
    return value


def _fmt(value: float) -> str:
    return f"{value:.4g}"


@dataclass(frozen=True)
class EnergyCurve:
    """Lap time versus energy per lap, ``t_lap(E_p)`` (eq. 54a), valid on ``domain_kwh``.

    ``coefficients`` are highest power first, as :func:`numpy.polyfit`.  Above the domain the car is
    not limited by the cap, so the lap time is ``unconstrained_lap_s`` when that is known.
    ``source`` names where the curve came from, for error messages.
    """

    coefficients: tuple[float, ...]
    domain_kwh: tuple[float, float]
    unconstrained_lap_s: float | None = None
    unconstrained_energy_kwh: float | None = None
    rmse_s: float | None = None
    n_points: int = 0
    source: str = field(default="energy curve", compare=False)
    #: The unconstrained least-squares fit's rmse when the curve is the monotone (constrained) fit
    #: instead; None when the unconstrained fit was already non-increasing on the domain.
    free_rmse_s: float | None = None

    def __post_init__(self) -> None:
        src = self.source
        try:
            coefficients = tuple(float(c) for c in np.ravel(self.coefficients))
            domain = tuple(float(d) for d in np.ravel(self.domain_kwh))
        except (TypeError, ValueError):
            raise UserError(f"{src}: coefficients and domain must be numbers") from None
        if not coefficients or not all(math.isfinite(c) for c in coefficients):
            raise UserError(f"{src}: coefficients {list(coefficients)} must be one or more finite numbers")
        if len(domain) != 2 or not all(math.isfinite(d) for d in domain):
            raise UserError(f"{src}: domain {list(domain)} must be two finite energies LO,HI in kWh")
        lo, hi = domain
        if lo < 0:
            raise UserError(f"{src}: domain {lo:g},{hi:g} kWh starts below zero; energies per lap are >= 0")
        if not lo < hi:
            raise UserError(f"{src}: domain {lo:g},{hi:g} kWh is empty or reversed; give LO,HI with LO < HI")
        object.__setattr__(self, "coefficients", coefficients)
        object.__setattr__(self, "domain_kwh", (lo, hi))
        for name in ("unconstrained_lap_s", "unconstrained_energy_kwh", "rmse_s", "free_rmse_s"):
            value = getattr(self, name)
            if value is not None:
                value = float(value)
                # HDF5 stores "absent" as NaN.
                object.__setattr__(self, name, None if math.isnan(value) else value)
        t_u, e_u = self.unconstrained_lap_s, self.unconstrained_energy_kwh
        if t_u is not None and not (math.isfinite(t_u) and t_u > 0):
            raise UserError(f"{src}: unconstrained lap time {t_u:g} s must be a positive number")
        if e_u is not None and not (math.isfinite(e_u) and e_u > 0):
            raise UserError(f"{src}: unconstrained energy {e_u:g} kWh must be a positive number")
        object.__setattr__(self, "n_points", int(self.n_points))
        t_min = self.extrema_s(lo, hi)[0]
        if t_min <= 0:
            raise UserError(
                f"{src}: the curve gives a lap time of {t_min:.4g} s inside its domain {lo:g}-{hi:g} kWh; "
                "lap times must be positive"
            )

    # -- evaluation ---------------------------------------------------------------------------------

    @property
    def degree(self) -> int:
        return len(self.coefficients) - 1

    def polynomial_s(self, energy_kwh: float) -> float:
        """Eq. 54a evaluated as a polynomial, for energies already checked to lie in the domain."""
        return _horner(self.coefficients, energy_kwh)

    def lap_time_s(self, energy_kwh):
        """Lap time for an energy per lap (eq. 54a), scalar or array.

        Inside the domain: the polynomial.  Above it: the unconstrained lap time (the cap no longer
        binds; the quartic itself would turn upward past its minimum), or an error if that is not
        known.  Below it: an error.
        """
        e = np.asarray(energy_kwh, dtype=float)
        lo, hi = self.domain_kwh
        if not np.all(np.isfinite(e)):
            raise CurveDomainError(f"{self.source}: energy per lap must be a finite number of kWh")
        if np.any(e < lo - EDGE_TOL_KWH):
            low = float(np.min(e))
            raise CurveDomainError(
                f"{self.source}: {low:.4g} kWh per lap is below the fitted domain {lo:.4g}-{hi:.4g} kWh; "
                "the curve is not known there"
            )
        above = e > hi + EDGE_TOL_KWH
        if np.any(above) and self.unconstrained_lap_s is None:
            high = float(np.max(e))
            raise CurveDomainError(
                f"{self.source}: {high:.4g} kWh per lap is above the fitted domain {lo:.4g}-{hi:.4g} kWh "
                "and the unconstrained lap time is not known (give --unconstrained-lap-s)"
            )
        inside = np.polyval(self.coefficients, np.clip(e, lo, hi))
        t = np.where(above, self.unconstrained_lap_s if self.unconstrained_lap_s is not None else 0.0, inside)
        return float(t) if t.ndim == 0 else t

    def unconstrained_point(self) -> tuple[float, float] | None:
        """(lap time, energy per lap) of a lap with the cap off, or None if the lap time is not known.

        Without a known unconstrained energy the lap is taken to use the top of the domain: the curve
        says that any cap above it gives the unconstrained lap time.
        """
        if self.unconstrained_lap_s is None:
            return None
        energy = self.unconstrained_energy_kwh
        return self.unconstrained_lap_s, (self.domain_kwh[1] if energy is None else energy)

    # -- shape ----------------------------------------------------------------------------------------

    @cached_property
    def critical_points_kwh(self) -> tuple[float, ...]:
        """Real stationary points of the polynomial strictly inside the domain, ascending."""
        lo, hi = self.domain_kwh
        derivative = np.polyder(np.asarray(self.coefficients))
        if derivative.size <= 1 or not np.any(derivative):
            return ()
        roots = np.roots(derivative)
        # A near-double root can come back with a tiny imaginary part; a spurious breakpoint is harmless,
        # a missing one would break the monotone-piece argument below.
        real = [float(r.real) for r in roots if abs(r.imag) <= 1e-6 * (1.0 + abs(r.real))]
        return tuple(sorted(x for x in real if lo < x < hi))

    def _pieces(self, lo: float, hi: float) -> list[tuple[float, float]]:
        # Between consecutive stationary points the polynomial is monotonic.
        cuts = [lo, *(c for c in self.critical_points_kwh if lo < c < hi), hi]
        return list(zip(cuts[:-1], cuts[1:], strict=True))

    def extrema_s(self, lo_kwh: float, hi_kwh: float) -> tuple[float, float, float, float]:
        """(t_min, energy at t_min, t_max, energy at t_max) of eq. 54a on [lo, hi] inside the domain.

        Exact: a polynomial takes its extrema on an interval at the ends or at stationary points.
        Ties go to the lower energy.
        """
        candidates = [lo_kwh, *(c for c in self.critical_points_kwh if lo_kwh < c < hi_kwh), hi_kwh]
        values = [(self.polynomial_s(e), e) for e in candidates]
        t_min, e_min = min(values)
        t_max, e_max = max(values, key=lambda v: (v[0], -v[1]))
        return t_min, e_min, t_max, e_max

    def is_decreasing(self) -> bool:
        """True when the lap time never rises with energy anywhere in the domain (by more than 1 ns: the
        monotone fit's slope may touch zero, and a double root leaves rounding)."""
        lo, hi = self.domain_kwh
        return all(self.polynomial_s(b) <= self.polynomial_s(a) + 1e-9 for a, b in self._pieces(lo, hi))

    def first_energy_in_band(
        self, band_lo_s: float, band_hi_s: float, lo_kwh: float | None = None, hi_kwh: float | None = None
    ) -> float | None:
        """Lowest energy in [lo, hi] whose lap time lies in [band_lo, band_hi]; None if there is none.

        Exact up to root bracketing: each monotonic piece meets the band in one interval.
        """
        lo = self.domain_kwh[0] if lo_kwh is None else lo_kwh
        hi = self.domain_kwh[1] if hi_kwh is None else hi_kwh
        for a, b in self._pieces(lo, hi):
            ta, tb = self.polynomial_s(a), self.polynomial_s(b)
            if band_lo_s <= ta <= band_hi_s:
                return a
            # Entering the band from below (rising piece) or from above (falling piece).
            level = band_lo_s if ta < band_lo_s else band_hi_s
            if (ta - level) * (tb - level) <= 0:
                return brentq(lambda e, lv=level: self.polynomial_s(e) - lv, a, b, xtol=1e-14, rtol=1e-15)
        return None

    def energy_for_lap_time(self, lap_time_s: float) -> float:
        """Least energy per lap inside the domain that gives this lap time (inverse of eq. 54a)."""
        energy = self.first_energy_in_band(lap_time_s, lap_time_s)
        if energy is None:
            t_min, _, t_max, _ = self.extrema_s(*self.domain_kwh)
            raise CurveDomainError(
                f"{self.source}: a lap time of {lap_time_s:.4g} s is outside what the curve gives on its "
                f"domain ({t_min:.4g}-{t_max:.4g} s)"
            )
        return energy

    # -- presentation ---------------------------------------------------------------------------------

    def format(self) -> str:
        """The curve as the paper writes it (4 significant figures).

        ``t_lap = 2.717 E^4 - 20.53 E^3 + 64.13 E^2 - 97.43 E + 139.6``
        """
        terms: list[str] = []
        for i, c in enumerate(self.coefficients):
            if c == 0:
                continue
            power = self.degree - i
            var = "" if power == 0 else ("E" if power == 1 else f"E^{power}")
            body = f"{_fmt(abs(c))} {var}".strip()
            if not terms:
                terms.append(body if c > 0 else f"-{body}")
            else:
                terms.append(f"{'-' if c < 0 else '+'} {body}")
        return "t_lap = " + (" ".join(terms) if terms else "0")

    def to_dict(self) -> dict:
        return {
            "coefficients": list(self.coefficients),
            "domain_kwh": list(self.domain_kwh),
            "unconstrained_lap_s": self.unconstrained_lap_s,
            "unconstrained_energy_kwh": self.unconstrained_energy_kwh,
            "rmse_s": self.rmse_s,
            "free_rmse_s": self.free_rmse_s,
            "monotone_constrained": self.free_rmse_s is not None,
            "n_points": self.n_points,
            "degree": self.degree,
        }


@dataclass(frozen=True, eq=False)
class FitResult:
    """A fitted curve and, per sweep point, whether its cap bound and its residual (NaN if not fitted)."""

    curve: EnergyCurve
    energy_cap_kwh: np.ndarray
    energy_used_kwh: np.ndarray
    lap_time_s: np.ndarray
    binding: np.ndarray
    residual_s: np.ndarray


def is_binding(
    energy_cap_kwh,
    energy_used_kwh,
    binding_tol_kwh: float = DEFAULT_BINDING_TOL_KWH,
    binding_tol_rel: float = DEFAULT_BINDING_TOL_REL,
) -> np.ndarray:
    """True where the solver used (about) all of the cap; an infinite cap never binds."""
    cap = np.asarray(energy_cap_kwh, dtype=float)
    used = np.asarray(energy_used_kwh, dtype=float)
    with np.errstate(invalid="ignore"):
        slack = cap - used
        tol = np.maximum(binding_tol_kwh, binding_tol_rel * np.abs(cap))
        return np.isfinite(cap) & ~(slack > tol)


def fit_energy_curve(
    energy_cap_kwh,
    energy_used_kwh,
    lap_time_s,
    degree: int = 4,
    binding_tol_kwh: float = DEFAULT_BINDING_TOL_KWH,
    binding_tol_rel: float = DEFAULT_BINDING_TOL_REL,
    source: str = "fit",
    monotone: bool = True,
) -> FitResult:
    """Least-squares polynomial ``t_lap(E_p)`` through the binding sweep points (eq. 54a).

    Points whose energy used is below the cap by more than both tolerances did not feel the cap and are
    excluded.  The fit is in the energy actually used (equal to the cap where it binds); the domain is
    the range of the binding caps.  The fastest non-binding point, if any, gives the unconstrained lap.

    ``monotone``: more energy never makes the best lap slower (a lap under a tighter cap is feasible
    under the looser one), so where the unconstrained fit rises somewhere on the domain the curve is the
    least-squares fit with t'(E) <= 0 at ``MONOTONE_SAMPLES`` energies of the domain instead (its
    ``free_rmse_s`` keeps the unconstrained fit's rmse).  On data it already fits non-increasing, the
    unconstrained fit is returned unchanged.
    """
    cap = np.asarray(energy_cap_kwh, dtype=float).ravel()
    used = np.asarray(energy_used_kwh, dtype=float).ravel()
    lap = np.asarray(lap_time_s, dtype=float).ravel()
    if not (cap.size == used.size == lap.size):
        raise UserError(
            f"{source}: energy caps ({cap.size}), energies used ({used.size}) and lap times ({lap.size}) "
            "must have one entry per sweep point"
        )
    if int(degree) != degree or degree < 1:
        raise UserError(f"{source}: --degree {degree} must be a whole number >= 1")
    degree = int(degree)
    if not (np.all(np.isfinite(used)) and np.all(np.isfinite(lap))):
        raise UserError(
            f"{source}: energies used and lap times must be finite (a failed solve in the sweep?)"
        )
    if np.any(np.isnan(cap)):
        raise UserError(f"{source}: energy caps must be numbers (use inf for an uncapped run)")
    binding = is_binding(cap, used, binding_tol_kwh, binding_tol_rel)
    n_binding = int(np.count_nonzero(binding))
    n_distinct = np.unique(used[binding]).size
    if n_distinct < degree + 1:
        raise UserError(
            f"{source}: {n_binding} binding sweep points ({n_distinct} distinct energies) cannot fit "
            f"a degree {degree} curve; it needs at least {degree + 1} "
            "(add caps below the car's unconstrained energy)"
        )
    x, y = used[binding], lap[binding]
    domain = (float(np.min(cap[binding])), float(np.max(cap[binding])))
    coefficients = _least_squares(x, y, degree)
    free_rmse = None
    if monotone and np.max(_slope_on(coefficients, domain)) > FLAT_SLOPE:
        free_rmse = float(np.sqrt(np.mean((y - np.polyval(coefficients, x)) ** 2)))
        coefficients = _least_squares_non_increasing(x, y, degree, domain, source)
    residual = np.full(cap.shape, np.nan)
    residual[binding] = y - np.polyval(coefficients, x)
    rmse = float(np.sqrt(np.mean(residual[binding] ** 2)))
    t_u = e_u = None
    if np.any(~binding):
        free = np.flatnonzero(~binding)
        fastest = free[np.argmin(lap[free])]
        t_u, e_u = float(lap[fastest]), float(used[fastest])
    curve = EnergyCurve(
        coefficients=tuple(coefficients),
        domain_kwh=domain,
        unconstrained_lap_s=t_u,
        unconstrained_energy_kwh=e_u,
        rmse_s=rmse,
        n_points=n_binding,
        source=source,
        free_rmse_s=free_rmse,
    )
    return FitResult(curve, cap, used, lap, binding, residual)


def _least_squares(x: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """The unconstrained least-squares polynomial, highest power first."""
    # Polynomial.fit scales the abscissa to [-1, 1] first, which keeps the normal equations well conditioned.
    ascending = np.polynomial.Polynomial.fit(x, y, degree).convert().coef
    coefficients = np.zeros(degree + 1)
    coefficients[degree + 1 - ascending.size :] = ascending[::-1]
    return coefficients


def _slope_on(coefficients: np.ndarray, domain: tuple[float, float]) -> np.ndarray:
    """t'(E) at MONOTONE_SAMPLES energies of the domain, s/kWh."""
    return np.polyval(np.polyder(coefficients), np.linspace(*domain, MONOTONE_SAMPLES))


def _least_squares_non_increasing(x: np.ndarray, y: np.ndarray, degree: int, domain: tuple[float, float],
                                  source: str) -> np.ndarray:
    """Least squares with t'(E) <= 0 at MONOTONE_SAMPLES energies of the domain, highest power first.
    The basis is powers of u = (E - mid) / half, u in [-1, 1], for conditioning."""
    mid, half = 0.5 * (domain[0] + domain[1]), 0.5 * (domain[1] - domain[0])
    vander = np.vander((x - mid) / half, degree + 1, increasing=True)
    grid = np.linspace(-1.0, 1.0, MONOTONE_SAMPLES)
    slope = np.zeros((grid.size, degree + 1))
    for k in range(1, degree + 1):
        slope[:, k] = k * grid ** (k - 1)
    in_u = np.polynomial.Polynomial(least_squares_non_increasing(vander, y, slope, source))
    in_e = in_u(np.polynomial.Polynomial([-mid / half, 1.0 / half])).coef
    coefficients = np.zeros(degree + 1)
    coefficients[degree + 1 - in_e.size :] = in_e[::-1]
    return coefficients


# -- HDF5 ---------------------------------------------------------------------------------------------


def _nan_if_none(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def write_fit(h5group, curve: EnergyCurve):
    """Write the curve as attributes of ``/fits/energy`` under an open h5py file or group.

    If the group handed in is itself ``.../fits/energy`` the attributes go there.  Existing attributes
    are replaced.  Returns the group written.
    """
    group = h5group if h5group.name.rstrip("/").endswith(FIT_GROUP) else h5group.require_group(FIT_GROUP)
    attrs = {
        "coefficients": np.asarray(curve.coefficients, dtype=float),
        "domain_kwh": np.asarray(curve.domain_kwh, dtype=float),
        "unconstrained_lap_s": _nan_if_none(curve.unconstrained_lap_s),
        "unconstrained_energy_kwh": _nan_if_none(curve.unconstrained_energy_kwh),
        "rmse_s": _nan_if_none(curve.rmse_s),
        "free_rmse_s": _nan_if_none(curve.free_rmse_s),
        "n_points": np.int64(curve.n_points),
        "degree": np.int64(curve.degree),
    }
    for key, value in attrs.items():
        group.attrs[key] = value
    return group


def _curve_from_group(group, filename: str) -> EnergyCurve:
    if "coefficients" not in group.attrs:
        if FIT_GROUP not in group:
            raise UserError(
                f"{filename}: no energy-curve fit (HDF5 group /{FIT_GROUP}); fit the sweep first with "
                f"`fe-strategy fit {filename}`"
            )
        group = group[FIT_GROUP]
    where = f"{filename}:{group.name}"
    missing = [k for k in ("coefficients", "domain_kwh") if k not in group.attrs]
    if missing:
        raise UserError(f"{where}: attribute {missing[0]!r} is missing; the fit group is incomplete")

    def attr(name: str):
        return group.attrs[name] if name in group.attrs else None

    return EnergyCurve(
        coefficients=tuple(np.ravel(attr("coefficients"))),
        domain_kwh=tuple(np.ravel(attr("domain_kwh"))),
        unconstrained_lap_s=attr("unconstrained_lap_s"),
        unconstrained_energy_kwh=attr("unconstrained_energy_kwh"),
        rmse_s=attr("rmse_s"),
        n_points=int(attr("n_points") or 0),
        source=where,
        free_rmse_s=attr("free_rmse_s"),
    )


def read_fit(path_or_group) -> EnergyCurve:
    """Read the curve from a results file (opened read-only) or from an open h5py file or group."""
    import h5py

    if not isinstance(path_or_group, str | os.PathLike):
        return _curve_from_group(path_or_group, path_or_group.file.filename)
    path = Path(path_or_group)
    if not path.is_file():
        raise UserError(f"{path}: no such file; give a results file (.h5) that holds an energy fit")
    try:
        if not h5py.is_hdf5(path):
            raise UserError(f"{path}: not an HDF5 file; give a results file (.h5) that holds an energy fit")
        with h5py.File(path, "r") as f:
            return _curve_from_group(f, str(path))
    except OSError as exc:
        raise UserError(f"{path}: cannot be read as HDF5 ({exc})") from None
