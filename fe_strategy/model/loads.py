"""Normal tyre loads: the four balance equations 37-40, written as residuals.

The tyre forces depend on the loads (eq. 21-24), so there is no closed form: the optimal control
problem keeps the loads as algebraic variables with these residuals as equality constraints, and
simulation solves them by Newton steps.
"""

from __future__ import annotations

import numpy as np

from fe_strategy.data.cars import Car
from fe_strategy.model.body import aero_downforce


def load_residuals(car: Car, fz, fx_total, fy_total, u):
    """Residuals of eq. 37-40, each divided by M g so that they are of order one.

    eq. 37: sum F_z - M g - F_az = 0
    eq. 38: w_r (F_z4 - F_z3) + w_f (F_z1 - F_z2) + h F_y = 0  (roll moment; h restored, ERRATA)
    eq. 39: b (F_z3 + F_z4) - a (F_z1 + F_z2) - h F_x - (a_A - a) F_az = 0  (pitch moment)
    eq. 40: D (F_z2 + F_z3 - F_z1 - F_z4) - F_z2 + F_z1 = 0  (front share D of lateral transfer)
    """
    bd = car.body
    a, b, h = bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.cg_height_m
    wf, wr = bd.half_track_front_m, bd.half_track_rear_m
    d = car.load_transfer.lateral_transfer_front_share
    a_aero = car.aero.aero_centre_from_front_axle_m
    weight = bd.mass_kg * bd.gravity_ms2
    faz = aero_downforce(car, u)
    r37 = fz[0] + fz[1] + fz[2] + fz[3] - weight - faz
    r38 = wr * (fz[3] - fz[2]) + wf * (fz[0] - fz[1]) + h * fy_total
    r39 = b * (fz[2] + fz[3]) - a * (fz[0] + fz[1]) - h * fx_total - (a_aero - a) * faz
    r40 = d * (fz[1] + fz[2] - fz[0] - fz[3]) - fz[1] + fz[0]
    return [r37 / weight, r38 / weight, r39 / weight, r40 / weight]


def loads_for_forces(car: Car, fx_total: float, fy_total: float, u: float) -> np.ndarray:
    """Solve eq. 37-40 for given total forces (linear in F_z): the loads of a known manoeuvre.

    Used for the static case (forces zero), quasi-steady guesses and the tests.
    """
    bd = car.body
    a, b, h = bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.cg_height_m
    wf, wr = bd.half_track_front_m, bd.half_track_rear_m
    d = car.load_transfer.lateral_transfer_front_share
    a_aero = car.aero.aero_centre_from_front_axle_m
    faz = float(aero_downforce(car, u))
    weight = bd.mass_kg * bd.gravity_ms2
    A = np.array([
        [1.0, 1.0, 1.0, 1.0],
        [wf, -wf, -wr, wr],
        [-a, -a, b, b],
        [1.0 - d, d - 1.0, d, -d],
    ])
    rhs = np.array([weight + faz, -h * fy_total, h * fx_total + (a_aero - a) * faz, 0.0])
    return np.linalg.solve(A, rhs)
