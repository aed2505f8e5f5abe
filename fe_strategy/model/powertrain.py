"""Powertrain: pedal and paddle torques, brake-by-wire regen blending, differentials, wheel spin
and motor / RESS power (eq. 27-36 as corrected in ERRATA.md).

Torques follow the paper's eq. 28-31: values per wheel.  The inputs are
- ``torque_motor`` T_m (N m per rear wheel): the rear MGU command, positive = drive pedal
  (T_drive), negative = the steering-wheel regen paddle (T_regen_p).  One signed torque replaces
  the complementarity T_drive T_regen = 0 (eq. 33) exactly: both act through the same motor.
- ``torque_brake`` T_b <= 0 (N m): the brake pedal; each front wheel receives k_b T_b and each rear
  wheel (1 - k_b) T_b (eq. 28-31).  On an axle with a motor, the share k_r of that torque is
  regenerative (eq. 34-36), up to what the motor can still absorb (power and torque limits); the
  rest is friction.  The paper fixes k_r; a brake-by-wire car cannot exceed its regen limit, so the
  regenerative part is min(k_r |T|, capacity), smoothed.

Signs: positive torque accelerates the wheel.  Powers: shaft power positive when driving.
"""

from __future__ import annotations

import math

import casadi as ca

from fe_strategy.data.cars import Car
from fe_strategy.model.smooth import smooth_max, smooth_min, smooth_pos

TORQUE_EPS_NM = 2.0      # smoothing of the regen-capacity min (N m per wheel): < 0.2 % of the limits
POWER_EPS_W = 200.0      # smoothing of the drive/regen split when the efficiency is below one


def motor_wheel_torque_limit_nm(gear_ratio: float, motor_torque_nm: float) -> float:
    """Per-wheel torque of a motor driving two wheels through a differential: G T_motor / 2."""
    return 0.5 * gear_ratio * motor_torque_nm


def motor_wheel_speed_limit_rads(gear_ratio: float, motor_speed_rpm: float) -> float:
    """Largest mean wheel speed of the axle (omega_i + omega_j)/2 at the motor speed limit."""
    return motor_speed_rpm * 2.0 * math.pi / 60.0 / gear_ratio


def diff_torque(damping_nms: float, omega_fast, omega_slow):
    """Limited-slip differential torque T_diff = 0.5 k_d (omega_a - omega_b) (eq. 27, ERRATA).

    It is taken from wheel a and given to wheel b: rear T_diff_r = 0.5 k_d (omega_3 - omega_4) with
    eq. 30-31's signs (wheel 3 -T, wheel 4 +T); front T_diff_f = 0.5 k_d (omega_2 - omega_1) with
    eq. 28-29's signs (wheel 1 +T, wheel 2 -T).  Either way torque moves from the faster wheel to
    the slower one, whatever the turn direction.
    """
    return 0.5 * damping_nms * (omega_fast - omega_slow)


def regen_capacity_nm(power_limit_w: float, torque_limit_nm: float, omega_sum, used_nm):
    """Regenerative torque per wheel an axle motor can still absorb, given ``used_nm`` (>= 0) already
    taken by the paddle: min(P_max / (omega_i + omega_j), T_max) - used, and never negative."""
    cap = smooth_min(power_limit_w / omega_sum, torque_limit_nm, TORQUE_EPS_NM) - used_nm
    return smooth_max(cap, 0.0, TORQUE_EPS_NM)


def blended_regen_nm(regen_share, pedal_torque_nm, capacity_nm):
    """Regenerative part (<= 0) of an axle's pedal torque (<= 0): -min(k_r |T|, capacity) (eq. 34-36)."""
    return -smooth_min(-regen_share * pedal_torque_nm, capacity_nm, TORQUE_EPS_NM)


def wheel_torques(car: Car, torque_motor, torque_brake, omega):
    """Torques applied to wheels 1-4 and their split (eq. 27-31 right-hand sides without F_x R).

    Returns a dict: ``applied`` (4 values, N m), ``regen_rear`` and ``regen_front`` (regenerative
    pedal torque per wheel, <= 0), ``friction_front``/``friction_rear`` (friction brake torque per
    wheel, <= 0), ``motor_rear``/``motor_front`` (the torque each motor applies per wheel),
    ``diff_rear``/``diff_front`` (eq. 27).
    """
    dl = car.driveline
    kb, kr = dl.brake_bias_front, dl.regen_share     # numbers, or symbols (NLP parameters)
    pedal_front = kb * torque_brake
    pedal_rear = (1.0 - kb) * torque_brake
    omega_rear = omega[2] + omega[3]
    t_max_rear = motor_wheel_torque_limit_nm(dl.gear_ratio_rear, dl.motor_rear_max_torque_nm)
    # With no pedal overlap the paddle is the only other use of the motor while braking: -T_m.
    paddle_used = smooth_pos(-torque_motor, TORQUE_EPS_NM)
    cap_rear = regen_capacity_nm(dl.regen_rear_max_kw * 1e3, t_max_rear, omega_rear, paddle_used)
    # A number k_r = 0 has no regenerative pedal torque at all; a symbol (an NLP parameter) takes the general form.
    no_regen = isinstance(kr, int | float) and kr <= 0
    regen_rear = 0.0 * torque_brake if no_regen else blended_regen_nm(kr, pedal_rear, cap_rear)
    if car.has_front_motor:
        t_max_front = motor_wheel_torque_limit_nm(dl.gear_ratio_front, dl.motor_front_max_torque_nm)
        cap_front = regen_capacity_nm(dl.regen_front_max_kw * 1e3, t_max_front, omega[0] + omega[1], 0.0)
        regen_front = blended_regen_nm(kr, pedal_front, cap_front)
    else:
        regen_front = 0.0 * torque_brake
    diff_rear = diff_torque(dl.diff_damping_rear_nms, omega[2], omega[3])
    diff_front = diff_torque(dl.diff_damping_front_nms, omega[1], omega[0])
    applied = [
        pedal_front + diff_front,                      # eq. 28
        pedal_front - diff_front,                      # eq. 29
        torque_motor + pedal_rear - diff_rear,         # eq. 30
        torque_motor + pedal_rear + diff_rear,         # eq. 31
    ]
    return {
        "applied": applied,
        "regen_rear": regen_rear,
        "regen_front": regen_front,
        "friction_rear": pedal_rear - regen_rear,
        "friction_front": pedal_front - regen_front,
        "motor_rear": torque_motor + regen_rear,
        "motor_front": regen_front,
        "diff_rear": diff_rear,
        "diff_front": diff_front,
    }


def wheel_spin_rates(car: Car, applied, fx):
    """d omega_i / dt = (T_i - F_xi R) / J_w (eq. 28-31)."""
    w = car.wheels
    r = w.wheel_radius_m
    j = (w.wheel_inertia_front_kgm2, w.wheel_inertia_front_kgm2, w.wheel_inertia_rear_kgm2,
         w.wheel_inertia_rear_kgm2)
    return [(applied[i] - fx[i] * r) / j[i] for i in range(4)]


def motor_powers(torques: dict, omega):
    """Shaft power of each motor from the torques it applies to its wheels (eq. 34-36 as corrected in
    ERRATA: the differential moves torque within an axle and dissipates power; it is not motor power).

    rear: P = (T_m + T_regen,rear)(omega_3 + omega_4); front: P = T_regen,front (omega_1 + omega_2).
    Positive when driving, negative when regenerating.
    """
    p_rear = torques["motor_rear"] * (omega[2] + omega[3])
    p_front = torques["motor_front"] * (omega[0] + omega[1])
    return p_rear, p_front


def ress_power(car: Car, p_rear, p_front):
    """RESS power (positive discharging) from the motor shaft powers and the powertrain efficiency:
    P_shaft / eta when driving, P_shaft eta when regenerating (eta = 1: RESS power = shaft power)."""
    eta = car.driveline.powertrain_efficiency
    if isinstance(eta, int | float) and eta >= 1.0:   # a number; a symbol (NLP parameter) takes the general form
        return p_rear + p_front
    total = 0.0
    for p in (p_rear, p_front):
        pos = smooth_pos(p, POWER_EPS_W)
        total = total + pos / eta + (p - pos) * eta
    return total


def drive_and_regen_power(p_rear, p_front):
    """(P_drive >= 0, P_regen >= 0): shaft power driving and regenerating (eq. 34-36), per the sign of
    each motor's power (exact max, for reporting)."""
    p_drive = ca.fmax(p_rear, 0.0) + ca.fmax(p_front, 0.0)
    p_regen = -ca.fmin(p_rear, 0.0) - ca.fmin(p_front, 0.0)
    return p_drive, p_regen


def diff_dissipation(car: Car, omega):
    """Power dissipated in the differentials, 0.5 k_d (omega_i - omega_j)^2 per axle (from eq. 27)."""
    dl = car.driveline
    return (0.5 * dl.diff_damping_rear_nms * (omega[2] - omega[3]) ** 2
            + 0.5 * dl.diff_damping_front_nms * (omega[0] - omega[1]) ** 2)
