"""Standard errors, correlations and the identifiability verdict of a weighted least-squares fit.

The residuals are (model - observed) / sd, so the covariance of the fitted parameters is (J^T J)^-1 with J
their Jacobian at the optimum, with no variance factor from the residuals (the sd are taken as known).  A
direction in which J is (numerically) singular is one the observations do not pin down: its variance is
unbounded, and every parameter with a share in it gets an infinite standard error.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CORRELATION_LIMIT", "covariance", "correlation", "verdict"]

#: Two parameters the observations cannot tell apart: |correlation| above this.
CORRELATION_LIMIT = 0.95
# Singular values below this fraction of the largest are the observations' blind directions.
SINGULAR_RCOND = 1e-9
# A parameter takes part in a blind direction when its share of that direction is above this.
BLIND_SHARE = 1e-6


def covariance(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J^T J)^-1 and, per parameter, whether its variance is unbounded (a blind direction of J).

    Blind directions get the variance of the smallest singular value kept (SINGULAR_RCOND times the largest),
    so the correlations still show which parameters move together in them."""
    jac = np.asarray(jac, dtype=float)
    n = jac.shape[1]
    _, s, vt = np.linalg.svd(jac, full_matrices=True)
    s_all = np.zeros(n)
    s_all[: len(s)] = s
    largest = s_all.max() if n else 0.0
    if largest <= 0.0:
        return np.eye(n) * np.inf, np.ones(n, dtype=bool)
    floor = SINGULAR_RCOND * largest
    blind = s_all < floor
    cov = vt.T @ np.diag(1.0 / np.maximum(s_all, floor) ** 2) @ vt
    unbounded = (np.abs(vt[blind]) > BLIND_SHARE).any(axis=0) if blind.any() else np.zeros(n, dtype=bool)
    return cov, unbounded


def standard_errors(cov: np.ndarray, unbounded: np.ndarray) -> np.ndarray:
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return np.where(unbounded, np.inf, se)


def correlation(cov: np.ndarray) -> np.ndarray:
    d = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(d)) or np.any(d == 0):
        out = np.full_like(cov, np.nan)
        np.fill_diagonal(out, 1.0)
        return out
    out = cov / np.outer(d, d)
    np.fill_diagonal(out, 1.0)
    return np.clip(out, -1.0, 1.0)


def with_unit(value: float, unit: str, spec: str = ".4g") -> str:
    """``950 kg``; a dimensionless value without its "-"; "unbounded" for an infinite one."""
    if not np.isfinite(value):
        return "unbounded"
    return format(value, spec) + ("" if unit in ("", "-") else f" {unit}")


def verdict(index: int, names: list[str], units: list[str], corr: np.ndarray, se_data: float, prior_sd: float | None,
            bound: str | None, bound_value: float) -> tuple[bool, str]:
    """(identifiable, the reasons in plain words) of parameter ``index``.

    Not identifiable: |correlation| > CORRELATION_LIMIT with another parameter (named), a standard error
    from the observations alone wider than its prior sd (or unbounded without a prior), or the fit ended on
    a bound (a finding: the observations want it beyond)."""
    name, unit = names[index], units[index]
    reasons = []
    if bound is not None:
        reasons.append(f"pushed to its {bound} bound ({with_unit(bound_value, unit, 'g')}): the observations want "
                       "it beyond the bounds, a finding rather than a result")
    partners = [(names[j], corr[index, j]) for j in range(len(names))
                if j != index and np.isfinite(corr[index, j]) and abs(corr[index, j]) > CORRELATION_LIMIT]
    if partners:
        listed = ", ".join(f"{n} (correlation {r:+.3f})" for n, r in partners)
        reasons.append(f"not identifiable apart from {listed}: the observations fix only a combination of them")
    if prior_sd is not None and not se_data <= prior_sd:
        reasons.append(f"not identifiable from the observations: alone they give +/- {with_unit(se_data, unit)}, "
                       f"wider than its prior sd {with_unit(prior_sd, unit, 'g')}; the prior sets it")
    elif prior_sd is None and not np.isfinite(se_data) and not partners:
        reasons.append("not identifiable: the observations do not pin it down (no prior either)")
    if reasons:
        return False, "; ".join(reasons)
    return True, f"identifiable: the observations pin {name} down to +/- {with_unit(se_data, unit)}"
