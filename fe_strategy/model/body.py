"""Body dynamics: longitudinal, lateral and yaw motion (eq. 8-12), aero loads (eq. 41-42) and
rolling resistance."""

from __future__ import annotations

import casadi as ca

from fe_strategy.data.cars import Car


def aero_downforce(car: Car, u):
    """F_az = 0.5 C_l rho_a A u^2, downforce positive (eq. 41)."""
    a = car.aero
    return 0.5 * a.lift_coefficient * a.air_density_kgm3 * a.frontal_area_m2 * u * u


def aero_drag(car: Car, u):
    """F_ax = 0.5 C_d rho_a A u^2 (eq. 42)."""
    a = car.aero
    return 0.5 * a.drag_coefficient * a.air_density_kgm3 * a.frontal_area_m2 * u * u


def rolling_resistance(car: Car, u):
    """Rolling resistance force C_rr (M g + F_az), opposing the motion (not in the paper; u > 0)."""
    weight = car.body.mass_kg * car.body.gravity_ms2
    return car.aero.rolling_resistance_coeff * (weight + aero_downforce(car, u))


def body_forces(car: Car, steer, fx, fy, u):
    """Total longitudinal and lateral force on the body (eq. 11-12; eq. 11 with rolling resistance).

    fx, fy: tyre forces of wheels 1-4 in their own frames (the fronts steered by ``steer``).
    """
    c, s = ca.cos(steer), ca.sin(steer)
    fx_total = (c * (fx[0] + fx[1]) - s * (fy[0] + fy[1]) + fx[2] + fx[3]
                - aero_drag(car, u) - rolling_resistance(car, u))
    fy_total = c * (fy[0] + fy[1]) + s * (fx[0] + fx[1]) + fy[2] + fy[3]
    return fx_total, fy_total


def yaw_moment(car: Car, steer, fx, fy):
    """Yaw moment of the tyre forces about the CG (eq. 10).

    Derived as sum(x_i F_yi - y_i F_xi) over the wheel positions 1 (a, w_f), 2 (a, -w_f),
    3 (-b, -w_r), 4 (-b, w_r).  The printed eq. 10 repeats F_x1 where F_x4 belongs (ERRATA); the
    front and rear half-tracks may differ (the paper uses one w).
    """
    a, b = car.body.cg_to_front_axle_m, car.body.cg_to_rear_axle_m
    wf, wr = car.body.half_track_front_m, car.body.half_track_rear_m
    c, s = ca.cos(steer), ca.sin(steer)
    return (a * (c * (fy[0] + fy[1]) + s * (fx[0] + fx[1]))
            + wf * (c * fx[1] - s * fy[1])
            - wf * (c * fx[0] - s * fy[0])
            + wr * fx[2] - wr * fx[3]
            - b * (fy[2] + fy[3]))


def body_accelerations(car: Car, u, v, yaw_rate, fx_total, fy_total, mz):
    """(du/dt, dv/dt, d yaw_rate/dt) from eq. 8, 9 and 10."""
    m = car.body.mass_kg
    du = yaw_rate * v + fx_total / m          # eq. 8
    dv = -yaw_rate * u + fy_total / m         # eq. 9
    dr = mz / car.body.yaw_inertia_kgm2       # eq. 10
    return du, dv, dr
