"""Least squares under "non-increasing": the fit of a lap time that more energy can never make slower.

A lap solved under a tighter energy cap is feasible under the looser one, so the best lap time is a
non-increasing function of the energy allowed.  A fit through laps that carry a local optimum's bump
(or through too few points) may rise somewhere; constrained at sampled points of its domain, it cannot.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from fe_strategy.errors import UserError

#: The constraint t'(E) <= 0 is imposed at this many evenly spaced points of the fit's domain.
MONOTONE_SAMPLES = 201
#: A slope below this (s per unit of the fit's abscissa) counts as flat: rounding is not a rise.
FLAT_SLOPE = 1e-9


def least_squares_non_increasing(basis: np.ndarray, y: np.ndarray, slope: np.ndarray, source: str) -> np.ndarray:
    """Coefficients c minimising |basis c - y|^2 subject to slope c <= 0 (the derivative of the fitted
    function at the sample points), by SLSQP from a constant (feasible) start.  ``basis``: (n, k) with a
    constant first column; ``slope``: (m, k)."""
    y = np.asarray(y, dtype=float)
    mean, scale = float(np.mean(y)), max(float(np.std(y)), 1e-3)   # scaled targets: a well-posed QP
    target = (y - mean) / scale

    def cost(c):
        r = basis @ c - target
        return 0.5 * float(r @ r), basis.T @ r

    res = minimize(cost, np.zeros(basis.shape[1]), jac=True, method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda c: -slope @ c, "jac": lambda c: -slope}],
                   options={"maxiter": 1000, "ftol": 1e-15})
    if not res.success or np.max(slope @ res.x) > 1e-9:
        raise UserError(f"{source}: the non-increasing least-squares fit did not converge ({res.message})")
    coef = res.x * scale
    coef[0] += mean
    return coef
