"""The lap problem's right-hand side in distance s and its path constraints, at one node.

Built once as an SX ``casadi.Function`` of scaled (state, control, algebraic, parameter, curvature)
and mapped over all collocation points by the transcription.  Two variants share everything:

- ``full``: the paper's 7-DOF car, wheel spins as states (eq. 28-31).
- ``quasi_static``: the same car with quasi-static wheels (slip ratios algebraic, wheel torque
  balance T_i = F_xi R), used only to build the initial guess of the full problem (homotopy).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from fe_strategy.data.cars import Car
from fe_strategy.model import curvilinear
from fe_strategy.model import parameters as model_parameters
from fe_strategy.model.powertrain import motor_wheel_speed_limit_rads
from fe_strategy.model.tyre import wheel_positions
from fe_strategy.model.vehicle import evaluate
from fe_strategy.ocp import variables
from fe_strategy.ocp.conditions import BATTERY_PARAMETERS, PARAMETERS

# No pedal overlap (eq. 32-33): drive torque T_d >= 0 and the two braking torques (pedal T_b <= 0,
# regen paddle T_p <= 0) are separate inputs; their complementarity T_d (T_b + T_p) = 0 is imposed by
# an exact penalty in the cost (``overlap`` below), which IPOPT handles far better than the relaxed
# constraint T_d T_b >= -eps (that leaves a feasible slab of width eps next to every bound).
BATTERY_POWER_MARGIN = 0.95   # RESS power stays below 95 % of U_oc^2 / 4R
POWER_SCALE_W = 1.0e5         # power constraints in units of 100 kW

PATH_FULL = ("load_37", "load_38", "load_39", "load_40", "power_ress", "power_motor_rear",
             "battery_power_margin", "motor_speed_rear", "motor_speed_front")
PATH_QS = PATH_FULL + ("wheel_balance_1", "wheel_balance_2", "wheel_balance_3", "wheel_balance_4",
                       "combined_slip_1", "combined_slip_2", "combined_slip_3", "combined_slip_4")


@dataclass
class NodeFunctions:
    variant: str
    state_names: tuple[str, ...]
    alg_names: tuple[str, ...]
    path_names: tuple[str, ...]
    x_scale: np.ndarray
    w_scale: np.ndarray
    z_scale: np.ndarray
    rhs: ca.Function        # (xs, ws, zs, p, curv) -> (dxs/ds, g, S_f, pedal overlap)
    outputs: ca.Function    # (x, z, p, curv) unscaled -> model outputs + sf, wheel speeds


def _wheel_speeds_from_slip(car: Car, u, v, r, steer, kappa):
    """Wheel spin that gives slip ratio kappa: omega = (1 + kappa) v_long / R (eq. 17-20 inverted)."""
    bd = car.body
    pos = wheel_positions(bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.half_track_front_m, bd.half_track_rear_m)
    steers = [steer, steer, 0.0, 0.0]
    out = []
    for i in range(4):
        vx = u - r * pos[i][1]
        vy = v + r * pos[i][0]
        v_long = ca.cos(steers[i]) * vx + ca.sin(steers[i]) * vy
        out.append((1.0 + kappa[i]) * v_long / car.wheels.wheel_radius_m)
    return out


def build_node_functions(car: Car, variant: str = "full") -> NodeFunctions:
    if variant not in ("full", "quasi_static"):
        raise ValueError(variant)
    qs = variant == "quasi_static"
    state_names = variables.names("state", variant)
    alg_names = variables.names("algebraic", variant)
    path_names = PATH_QS if qs else PATH_FULL
    x_scale = variables.scale_vector(car, state_names)
    w_scale = variables.scale_vector(car, variables.CONTROLS)
    z_scale = variables.scale_vector(car, alg_names)
    nx, nw, nz = len(state_names), len(variables.CONTROLS), len(alg_names)

    xs = ca.SX.sym("xs", nx)
    ws = ca.SX.sym("ws", nw)
    zs = ca.SX.sym("zs", nz)
    p = ca.SX.sym("p", len(PARAMETERS))
    curv = ca.SX.sym("curvature")
    x = xs * x_scale
    w = ws * w_scale
    z = zs * z_scale
    X = dict(zip(state_names, ca.vertsplit(x), strict=True))
    Z = dict(zip(alg_names, ca.vertsplit(z), strict=True))
    battery_p, model_car = _split_parameters(car, p)

    derivs, g = _node_equations(model_car, X, Z, w, battery_p, curv, qs)
    fs = ca.vertcat(*[derivs[n] for n in state_names]) / x_scale
    gv = ca.vertcat(*[g[n] for n in path_names])
    sf = curvilinear.time_per_distance(X["u"], X["v"], X["n"], X["xi"], curv)
    overlap = pedal_overlap(car, X)
    rhs = ca.Function(f"lap_rhs_{variant}", [xs, ws, zs, p, curv], [fs, gv, sf, overlap],
                      ["xs", "ws", "zs", "p", "curvature"], ["dxs_ds", "g", "sf", "overlap"])

    # Unscaled outputs at a node, for the solution record.
    xu = ca.SX.sym("x", nx)
    zu = ca.SX.sym("z", nz)
    Xu = dict(zip(state_names, ca.vertsplit(xu), strict=True))
    Zu = dict(zip(alg_names, ca.vertsplit(zu), strict=True))
    vx, fz, inp, pv, omega = _vehicle_vectors(model_car, Xu, Zu, battery_p, qs)
    e = evaluate(model_car, vx, inp, fz, pv)
    sf = curvilinear.time_per_distance(Xu["u"], Xu["v"], Xu["n"], Xu["xi"], curv)
    names = [k for k in e if k not in ("xdot",)]
    outs = [ca.vertcat(*e[k]) if isinstance(e[k], list) else e[k] for k in names]
    outputs = ca.Function(f"lap_outputs_{variant}", [xu, zu, p, curv],
                          [*outs, sf, ca.vertcat(*omega)], ["x", "z", "p", "curvature"], [*names, "sf", "omega"])
    return NodeFunctions(variant, state_names, alg_names, path_names, x_scale, w_scale, z_scale, rhs, outputs)


def _split_parameters(car: Car, p):
    """The battery's parameters (list, order ``BATTERY_PARAMETERS``) and the car with the model parameters
    as these symbols (order ``model.parameters.NAMES``)."""
    values = ca.vertsplit(p)
    n_battery = len(BATTERY_PARAMETERS)
    return values[:n_battery], model_parameters.apply(car, dict(zip(model_parameters.NAMES, values[n_battery:],
                                                                     strict=True)))


def pedal_overlap(car: Car, X: dict):
    """Scaled pedal overlap (T_d / T_s)(-(T_b + T_p) / T_s) >= 0, zero when eq. 32-33 hold."""
    t_s = variables.motor_torque_scale_nm(car)
    return (X["torque_drive"] / t_s) * (-(X["torque_brake"] + X["torque_regen"]) / t_s)


def _vehicle_vectors(car: Car, X: dict, Z: dict, p: list, qs: bool):
    t_amb, r_scale, c_scale, t_b0, soc0 = p
    if qs:
        omega = _wheel_speeds_from_slip(car, X["u"], X["v"], X["yaw_rate"], X["steer"],
                                        [Z[f"kappa{i}"] for i in range(1, 5)])
    else:
        omega = [X[f"omega{i}"] for i in range(1, 5)]
    vx = [X["u"], X["v"], X["yaw_rate"], *omega, t_b0 + X["dt_batt"], soc0 + X["dsoc"]]
    fz = [Z[f"fz{i}"] for i in range(1, 5)]
    # The model's signed rear-motor torque: drive (>= 0) plus regen paddle (<= 0).
    inp = [X["steer"], X["torque_drive"] + X["torque_regen"], X["torque_brake"]]
    return vx, fz, inp, [t_amb, r_scale, c_scale], omega


def _rolling_wheel_acceleration(car: Car, X: dict, xdot, steer_rate_rads, kappa):
    """d omega_i/dt of a wheel turning at omega = (1 + kappa) v_long / R with kappa held: (1 + kappa)
    (d v_long / dt) / R, from the body's accelerations and the steer rate (eq. 17-20 differentiated)."""
    bd = car.body
    pos = wheel_positions(bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.half_track_front_m, bd.half_track_rear_m)
    du, dv, dr = xdot[0], xdot[1], xdot[2]
    out = []
    for i in range(4):
        x_m, y_m = pos[i]
        vx, vy = X["u"] - X["yaw_rate"] * y_m, X["v"] + X["yaw_rate"] * x_m
        dvx, dvy = du - dr * y_m, dv + dr * x_m
        if i < 2:
            c, s = ca.cos(X["steer"]), ca.sin(X["steer"])
            dv_long = c * dvx + s * dvy + steer_rate_rads * (-s * vx + c * vy)
        else:
            dv_long = dvx
        out.append((1.0 + kappa[i]) * dv_long / car.wheels.wheel_radius_m)
    return out


def _node_equations(car: Car, X: dict, Z: dict, w, p, curv, qs: bool):
    """d(state)/ds and the path constraints (scaled to order one) at one node."""
    vx, fz, inp, pv, omega = _vehicle_vectors(car, X, Z, list(p), qs)
    e = evaluate(car, vx, inp, fz, pv)
    xdot = e["xdot"]
    sf = curvilinear.time_per_distance(X["u"], X["v"], X["n"], X["xi"], curv)     # eq. 5
    derivs = {
        "n": sf * curvilinear.lateral_rate(X["u"], X["v"], X["xi"]),            # eq. 6
        "xi": curvilinear.heading_rate(X["yaw_rate"], curv, sf),                # eq. 7
        "u": sf * xdot[0], "v": sf * xdot[1], "yaw_rate": sf * xdot[2],           # eq. 8-10 in s
        "dt_batt": sf * xdot[7], "dsoc": sf * xdot[8],                           # eq. 43, SOC
        "energy": sf * e["power_ress"],                                          # net RESS energy
        "steer": w[0], "torque_drive": w[1], "torque_regen": w[2], "torque_brake": w[3],
    }
    if not qs:
        for i in range(4):
            derivs[f"omega{i + 1}"] = sf * xdot[3 + i]                          # eq. 28-31 in s
    dl = car.driveline
    ps = POWER_SCALE_W
    w_rear = motor_wheel_speed_limit_rads(dl.gear_ratio_rear, dl.motor_rear_max_speed_rpm)
    w_front = motor_wheel_speed_limit_rads(dl.gear_ratio_front, dl.motor_front_max_speed_rpm)
    g = {
        "load_37": e["load_residual"][0], "load_38": e["load_residual"][1],
        "load_39": e["load_residual"][2], "load_40": e["load_residual"][3],
        "power_ress": e["power_ress"] / ps,
        "power_motor_rear": e["power_motor_rear"] / ps,
        "battery_power_margin": (e["power_ress"] - BATTERY_POWER_MARGIN * e["power_ress_max"]) / ps,
        "motor_speed_rear": 0.5 * (omega[2] + omega[3]) / w_rear,
        "motor_speed_front": 0.5 * (omega[0] + omega[1]) / w_front,
    }
    if qs:
        t_nom = variables.motor_torque_scale_nm(car)
        j = [car.wheels.wheel_inertia_front_kgm2] * 2 + [car.wheels.wheel_inertia_rear_kgm2] * 2
        spin_up = _rolling_wheel_acceleration(car, X, xdot, w[0] / sf, [Z[f"kappa{i}"] for i in range(1, 5)])
        for i in range(4):
            # J omega_dot = T_i - F_xi R with omega_dot the rolling wheel's (eq. 28-31 at a frozen slip):
            # the full model's wheel spins then start consistent with the guess's torques and forces.
            g[f"wheel_balance_{i + 1}"] = j[i] * (xdot[3 + i] - spin_up[i]) / t_nom
            # The guess stage stays on the stable side of the friction peak (eq. 25 peak).
            g[f"combined_slip_{i + 1}"] = e["combined_slip"][i]
    return derivs, g

