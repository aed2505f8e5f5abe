"""Tyres: contact-point slips (eq. 15-20) and the combined-slip force model (eq. 13-14, 21-26).

Wheels are numbered as in the paper: 1 front-left, 2 front-right, 3 rear-right, 4 rear-left.
Body axes: x forward, y left, yaw rate positive anticlockwise seen from above.
"""

from __future__ import annotations

import math

import casadi as ca

from fe_strategy.data.cars import Tyre

# Wheel positions in body axes: (x from the CG, y from the centreline).  Used for slips and moments.
WHEELS = (1, 2, 3, 4)


def wheel_positions(a_m, b_m, w_front_m, w_rear_m):
    """(x, y) of wheels 1-4 relative to the CG; w is half of each axle's track (ERRATA eq. 17-20)."""
    return ((a_m, w_front_m), (a_m, -w_front_m), (-b_m, -w_rear_m), (-b_m, w_rear_m))


def contact_point_velocity(u, v, yaw_rate, x_m, y_m):
    """Velocity of the wheel centre in body axes: v_cg + omega x r (eq. 17-20 numerators)."""
    return u - yaw_rate * y_m, v + yaw_rate * x_m


def slip_angle(vx, vy, steer):
    """Slip angle alpha = delta - atan(vy / vx) (eq. 17-20; delta = 0 on the rear axle)."""
    return steer - ca.atan(vy / vx)


def slip_ratio(wheel_speed, radius_m, vx, vy, steer):
    """Slip ratio kappa = R omega / v_long - 1, with v_long the contact velocity in the steered wheel
    frame: cos(delta) vx + sin(delta) vy (eq. 17-20, sign corrected as in ERRATA eq. 17-18)."""
    v_long = ca.cos(steer) * vx + ca.sin(steer) * vy
    return radius_m * wheel_speed / v_long - 1.0


def peak_parameter(fz, value1, value2, fz_ref1, fz_ref2):
    """Linear interpolation of a peak value in the normal load (eq. 21-24)."""
    return (fz - fz_ref1) * ((value2 - value1) / (fz_ref2 - fz_ref1)) + value1


def shape_gain(shape_q: float) -> float:
    """pi / (2 atan Q): the factor inside eq. 25-26."""
    return math.pi / (2.0 * math.atan(shape_q))


def friction_coefficient(mu_max, shape_q: float, combined_slip):
    """mu = mu_max sin(Q atan(pi / (2 atan Q) rho)) (eq. 25-26); rho already holds the epsilon."""
    return mu_max * ca.sin(shape_q * ca.atan(shape_gain(shape_q) * combined_slip))


def peak_normalised_slip(shape_q: float) -> float:
    """Normalised combined slip where eq. 25 peaks: Q atan(k rho) = pi/2 (about 0.75 for Q = 1.9)."""
    return math.tan(math.pi / (2.0 * shape_q)) / shape_gain(shape_q)


def normalised_slips(kappa, alpha, fz, tyre: Tyre):
    """(kappa_n, alpha_n): slips over the load-dependent slips of the friction peak (eq. 15-16, 23-24)."""
    kappa_max = peak_parameter(fz, tyre.kappa_max1, tyre.kappa_max2, tyre.fz_ref1_n, tyre.fz_ref2_n)
    alpha_max = peak_parameter(fz, math.radians(tyre.alpha_max1_deg), math.radians(tyre.alpha_max2_deg),
                               tyre.fz_ref1_n, tyre.fz_ref2_n)
    return kappa / kappa_max, alpha / alpha_max


def _rho(kappa_n, alpha_n, eps: float):
    return ca.sqrt(alpha_n * alpha_n + kappa_n * kappa_n + eps)


def combined_slip(kappa, alpha, fz, tyre: Tyre, eps: float):
    """rho = sqrt(alpha_n^2 + kappa_n^2 + eps), the normalised combined slip of eq. 13-14 and 25-26."""
    return _rho(*normalised_slips(kappa, alpha, fz, tyre), eps)


def tyre_forces(kappa, alpha, fz, tyre: Tyre, eps: float):
    """Longitudinal and lateral tyre force (eq. 13-16, 21-26) for one wheel.

    kappa: slip ratio (-), alpha: slip angle (rad), fz: normal load (N).  The same small epsilon
    sits inside every square root (eq. 13-14 as printed; ERRATA eq. 25-26) so that the gradient is
    finite at zero slip.  Returns (F_x, F_y) in the wheel frame, N.
    """
    mu_x_max = peak_parameter(fz, tyre.mu_x_max1, tyre.mu_x_max2, tyre.fz_ref1_n, tyre.fz_ref2_n)
    mu_y_max = peak_parameter(fz, tyre.mu_y_max1, tyre.mu_y_max2, tyre.fz_ref1_n, tyre.fz_ref2_n)
    kappa_n, alpha_n = normalised_slips(kappa, alpha, fz, tyre)     # eq. 15-16
    rho = _rho(kappa_n, alpha_n, eps)
    mu_x = friction_coefficient(mu_x_max, tyre.shape_x, rho)   # eq. 25
    mu_y = friction_coefficient(mu_y_max, tyre.shape_y, rho)   # eq. 26
    fx = mu_x * fz * kappa_n / rho                   # eq. 13
    fy = mu_y * fz * alpha_n / rho                   # eq. 14
    return fx, fy
