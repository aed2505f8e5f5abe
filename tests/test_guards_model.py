"""Fast guards of the car model (issue 16; docs/testing.md, "Mutation check").

The combined-slip tyre law (eq. 13-16, 25-26) shares one friction budget between the longitudinal and the
lateral force: whatever the slips, the force stays inside the friction ellipse of the load-dependent peak
coefficients, and reaches its edge at the peak combined slip.  Independent longitudinal and lateral limits
would let both forces reach their peaks at once, far outside the ellipse.
"""

from __future__ import annotations

import numpy as np
import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.model import tyre

EPS = 1e-6


def _peak(v1: float, v2: float, t, fz: float) -> float:
    """A Table 2 peak value at load fz, interpolated by hand between the two reference loads (eq. 21-24)."""
    return v1 + (v2 - v1) * (fz - t.fz_ref1_n) / (t.fz_ref2_n - t.fz_ref1_n)


@pytest.mark.parametrize("axle", ["front", "rear"])
@pytest.mark.parametrize("fz", [2000.0, 4500.0, 7000.0])
def test_tyre_force_stays_inside_the_friction_ellipse(axle, fz):
    car = load_car("gen2")
    t = car.tyre_front if axle == "front" else car.tyre_rear
    mu_x = _peak(t.mu_x_max1, t.mu_x_max2, t, fz)
    mu_y = _peak(t.mu_y_max1, t.mu_y_max2, t, fz)
    kappa, alpha = np.meshgrid(np.linspace(-0.3, 0.3, 41), np.linspace(-0.3, 0.3, 41))
    fx, fy = tyre.tyre_forces(kappa.ravel(), alpha.ravel(), fz, t, EPS)
    fx, fy = np.asarray(fx, dtype=float).ravel(), np.asarray(fy, dtype=float).ravel()
    ellipse = (fx / (mu_x * fz)) ** 2 + (fy / (mu_y * fz)) ** 2
    assert np.all(ellipse <= 1.0 + 1e-9)
    assert ellipse.max() > 0.97                     # the grid reaches the edge: the bound is not loose
    # Pure slips reach their own peaks (the ellipse's axes): the budget is shared, not just small.
    pure_x = np.abs(fx[np.abs(alpha.ravel()) < 1e-12]).max() / (mu_x * fz)
    pure_y = np.abs(fy[np.abs(kappa.ravel()) < 1e-12]).max() / (mu_y * fz)
    assert pure_x > 0.97 and pure_y > 0.97
