"""The 7-DOF car with its battery, assembled once as CasADi Functions of (state, input, loads, params).

States x (time domain, SI): u, v, yaw_rate, omega1..omega4 (wheel spin, rad/s), t_batt_k, soc.
Inputs:  steer (rad), torque_motor (N m per rear wheel, + drive / - regen paddle), torque_brake
         (N m, <= 0, the brake pedal; see ``powertrain``).
Loads z: fz1..fz4 (N), algebraic: ``load_residual`` (eq. 37-40) must be zero.
Params p: t_ambient_k, resistance_scale, cooling_scale (re-solvable without rebuilding).

``ode`` gives the time derivatives and the load residuals; ``outputs`` gives every quantity a user
wants to see (tyre forces, slips, powers, current, heat terms, ...) under the names in
``OUTPUT_NAMES``.  The optimal control problem and the simulator both call these Functions, so the
physics is written once.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca

from fe_strategy.data.cars import Car
from fe_strategy.model import battery, body, loads, powertrain, tyre

STATE_NAMES = ("u", "v", "yaw_rate", "omega1", "omega2", "omega3", "omega4", "t_batt_k", "soc")
INPUT_NAMES = ("steer", "torque_motor", "torque_brake")
LOAD_NAMES = ("fz1", "fz2", "fz3", "fz4")
PARAM_NAMES = ("t_ambient_k", "resistance_scale", "cooling_scale")

# name -> size of each output of ``VehicleModel.outputs``
OUTPUTS = {
    "fx": 4, "fy": 4, "kappa": 4, "alpha": 4, "v_long": 4, "v_lat": 4, "combined_slip": 4,
    "fx_total": 1, "fy_total": 1, "yaw_moment": 1, "aero_drag": 1, "aero_downforce": 1, "rolling": 1,
    "torque_drive": 1, "torque_regen": 1, "torque_brake": 1,
    "regen_rear": 1, "regen_front": 1, "friction_rear": 1, "friction_front": 1,
    "diff_rear": 1, "diff_front": 1,
    "power_motor_rear": 1, "power_motor_front": 1, "power_drive": 1, "power_regen": 1,
    "power_ress": 1, "power_ress_max": 1,
    "motor_speed_rear_rpm": 1, "motor_speed_front_rpm": 1,
    "current": 1, "ocv": 1, "resistance": 1, "q_irr": 1, "q_rev": 1, "q_cool": 1, "h_comb_a": 1,
    "power_friction_brake": 1, "power_tyre_slip": 1, "power_diff": 1, "power_drag": 1, "power_rolling": 1,
    "kinetic_energy": 1,
}
OUTPUT_NAMES = tuple(OUTPUTS)


def default_params(car: Car, t_ambient_c: float = 25.0, resistance_scale: float = 1.0,
                   cooling_scale: float | None = None) -> list[float]:
    """The parameter vector p for given conditions (cooling scale defaults to the car's)."""
    return [t_ambient_c + 273.15, resistance_scale,
            car.cooling.cooling_scale if cooling_scale is None else cooling_scale]


def evaluate(car: Car, x, inp, fz, p) -> dict:
    """Every model quantity as expressions of (x, inp, fz, p); ``x`` etc. are indexable vectors."""
    u, v, r = x[0], x[1], x[2]
    omega = [x[3], x[4], x[5], x[6]]
    t_batt, soc = x[7], x[8]
    steer, t_motor, t_brake = inp[0], inp[1], inp[2]
    t_amb, r_scale, cool_scale = p[0], p[1], p[2]
    bd, wh = car.body, car.wheels
    positions = tyre.wheel_positions(bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m,
                                     bd.half_track_front_m, bd.half_track_rear_m)
    steers = [steer, steer, 0.0, 0.0]
    tyres = [car.tyre_front, car.tyre_front, car.tyre_rear, car.tyre_rear]
    fx, fy, kappa, alpha, v_long, v_lat, rho = [], [], [], [], [], [], []
    for i in range(4):
        vx, vy = tyre.contact_point_velocity(u, v, r, *positions[i])
        a_i = tyre.slip_angle(vx, vy, steers[i])
        k_i = tyre.slip_ratio(omega[i], wh.wheel_radius_m, vx, vy, steers[i])
        fx_i, fy_i = tyre.tyre_forces(k_i, a_i, fz[i], tyres[i], wh.tyre_slip_epsilon)
        c, s = ca.cos(steers[i]), ca.sin(steers[i])
        fx.append(fx_i)
        fy.append(fy_i)
        kappa.append(k_i)
        alpha.append(a_i)
        v_long.append(c * vx + s * vy)
        v_lat.append(-s * vx + c * vy)
        rho.append(tyre.combined_slip(k_i, a_i, fz[i], tyres[i], wh.tyre_slip_epsilon))
    fx_total, fy_total = body.body_forces(car, steer, fx, fy, u)
    mz = body.yaw_moment(car, steer, fx, fy)
    du, dv, dr = body.body_accelerations(car, u, v, r, fx_total, fy_total, mz)

    tq = powertrain.wheel_torques(car, t_motor, t_brake, omega)
    domega = powertrain.wheel_spin_rates(car, tq["applied"], fx)
    p_rear, p_front = powertrain.motor_powers(tq, omega)
    p_ress = powertrain.ress_power(car, p_rear, p_front)
    p_drive, p_regen = powertrain.drive_and_regen_power(p_rear, p_front)

    ocv = battery.open_circuit_voltage(car, soc)
    res = battery.resistance(car, soc, r_scale)
    dudt = battery.entropic_coefficient(car, soc)
    current = battery.current_a(p_ress, ocv, res)
    q_irr = battery.irreversible_heat_w(current, res)
    q_rev = battery.reversible_heat_w(car, current, t_batt, dudt)
    speed = ca.sqrt(u * u + v * v)
    q_cool = battery.cooling_heat_w(car, speed, t_batt, t_amb, cool_scale)
    dt_batt = battery.temperature_rate(car, q_irr, q_rev, q_cool)
    dsoc = battery.soc_rate(car, current)

    dl = car.driveline
    xdot = [du, dv, dr, *domega, dt_batt, dsoc]
    drag = body.aero_drag(car, u)
    roll = body.rolling_resistance(car, u)
    j = [wh.wheel_inertia_front_kgm2] * 2 + [wh.wheel_inertia_rear_kgm2] * 2
    out = {
        "fx": fx, "fy": fy, "kappa": kappa, "alpha": alpha, "v_long": v_long, "v_lat": v_lat,
        "combined_slip": rho, "fx_total": fx_total, "fy_total": fy_total, "yaw_moment": mz,
        "aero_drag": drag, "aero_downforce": body.aero_downforce(car, u), "rolling": roll,
        "torque_drive": ca.fmax(t_motor, 0.0), "torque_regen": ca.fmin(t_motor, 0.0), "torque_brake": t_brake,
        "regen_rear": tq["regen_rear"], "regen_front": tq["regen_front"],
        "friction_rear": tq["friction_rear"], "friction_front": tq["friction_front"],
        "diff_rear": tq["diff_rear"], "diff_front": tq["diff_front"],
        "power_motor_rear": p_rear, "power_motor_front": p_front,
        "power_drive": p_drive, "power_regen": p_regen, "power_ress": p_ress,
        "power_ress_max": battery.max_power_w(ocv, res),
        "motor_speed_rear_rpm": dl.gear_ratio_rear * 0.5 * (omega[2] + omega[3]) * 60.0 / (2 * ca.pi),
        "motor_speed_front_rpm": dl.gear_ratio_front * 0.5 * (omega[0] + omega[1]) * 60.0 / (2 * ca.pi),
        "current": current, "ocv": ocv, "resistance": res, "q_irr": q_irr, "q_rev": q_rev, "q_cool": q_cool,
        "h_comb_a": battery.cooling_coefficient_wk(car, speed, cool_scale),
        "power_friction_brake": -(tq["friction_front"] * (omega[0] + omega[1])
                                  + tq["friction_rear"] * (omega[2] + omega[3])),
        "power_tyre_slip": sum(fx[i] * (wh.wheel_radius_m * omega[i] - v_long[i]) - fy[i] * v_lat[i]
                               for i in range(4)),
        "power_diff": powertrain.diff_dissipation(car, omega),
        "power_drag": drag * u, "power_rolling": roll * u,
        "kinetic_energy": 0.5 * car.body.mass_kg * (u * u + v * v) + 0.5 * car.body.yaw_inertia_kgm2 * r * r
        + sum(0.5 * j[i] * omega[i] * omega[i] for i in range(4)),
    }
    return {"xdot": xdot, "load_residual": loads.load_residuals(car, fz, fx_total, fy_total, u), **out}


class VehicleModel:
    """The car's equations as CasADi Functions, built once per car."""

    def __init__(self, car: Car):
        self.car = car
        self.nx, self.nu = len(STATE_NAMES), len(INPUT_NAMES)
        self.nz, self.np = len(LOAD_NAMES), len(PARAM_NAMES)
        x = ca.SX.sym("x", self.nx)
        inp = ca.SX.sym("inp", self.nu)
        fz = ca.SX.sym("fz", self.nz)
        p = ca.SX.sym("p", self.np)
        self._sym = (x, inp, fz, p)
        self._expr = evaluate(car, ca.vertsplit(x), ca.vertsplit(inp), ca.vertsplit(fz), ca.vertsplit(p))

    @cached_property
    def ode(self) -> ca.Function:
        """(x, inp, fz, p) -> (xdot, load_residual): the time-domain model."""
        x, inp, fz, p = self._sym
        e = self._expr
        return ca.Function("vehicle_ode", [x, inp, fz, p],
                           [ca.vertcat(*e["xdot"]), ca.vertcat(*e["load_residual"])],
                           ["x", "inp", "fz", "p"], ["xdot", "load_residual"])

    @cached_property
    def outputs(self) -> ca.Function:
        """(x, inp, fz, p) -> every output in OUTPUT_NAMES (4-vectors for per-wheel quantities)."""
        x, inp, fz, p = self._sym
        e = self._expr
        outs = [ca.vertcat(*e[k]) if isinstance(e[k], list) else e[k] for k in OUTPUT_NAMES]
        return ca.Function("vehicle_outputs", [x, inp, fz, p], outs, ["x", "inp", "fz", "p"],
                           list(OUTPUT_NAMES))

    def expression(self, name: str):
        """The symbolic expression of a quantity over the symbols (x, inp, fz, p) of ``symbols``."""
        e = self._expr[name]
        return ca.vertcat(*e) if isinstance(e, list) else e

    @property
    def symbols(self):
        return self._sym
