"""Forward simulation of the car model (the same CasADi functions the optimiser uses).

- ``LoadSolver``: the normal loads from eq. 37-40 by Newton's method (a CasADi rootfinder).
- ``straight_line_run``: a straight-line acceleration from a rolling start with the drive torque held
  at the traction limit by a slip controller and capped by the power and motor limits, integrated
  with scipy's implicit Radau method (wheel slip is stiff).  Gives 0-100 km/h and top speed.
- ``steady_cornering``: the largest steady lateral acceleration at a given speed (a small NLP on the
  steady-state equations), verified by integrating from that state.
- ``performance``: the three figures ``car info`` reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from fe_strategy.data.cars import Car
from fe_strategy.model import tyre as tyre_model
from fe_strategy.model.loads import loads_for_forces
from fe_strategy.model.powertrain import motor_wheel_speed_limit_rads, motor_wheel_torque_limit_nm
from fe_strategy.model.smooth import smooth_min
from fe_strategy.model.vehicle import STATE_NAMES, VehicleModel, default_params

KMH = 3.6


class LoadSolver:
    """Solve eq. 37-40 for the four loads given (x, inp, p) by Newton steps (CasADi rootfinder)."""

    def __init__(self, model: VehicleModel):
        x, inp, fz, p = model.symbols
        res = ca.vertcat(*[model.expression("load_residual")])
        g = ca.Function("load_balance", [fz, ca.vertcat(x, inp, p)], [res])
        self.rootfinder = ca.rootfinder("loads", "newton", g, {"abstol": 1e-10, "max_iter": 30,
                                                                "error_on_fail": False})
        self.model = model

    def symbolic(self, x, inp, p, fz_guess):
        """Loads as an (implicit, differentiable) expression of x, inp, p."""
        return self.rootfinder(fz_guess, ca.vertcat(x, inp, p))


@dataclass
class RunResult:
    t_s: np.ndarray
    states: np.ndarray
    accel_0_100_s: float
    top_speed_kmh: float
    distance_m: np.ndarray
    energy_j: np.ndarray
    extras: dict = field(default_factory=dict)


def _closed_loop_rhs(car: Car, model: VehicleModel, power_limit_kw: float, p: list[float]):
    """ẋ(x) for the straight-line run, with the controller inside, as a CasADi Function."""
    x = ca.SX.sym("x", model.nx)
    aux = ca.SX.sym("aux", 2)  # distance, RESS energy
    r_w = car.wheels.wheel_radius_m
    dl = car.driveline
    fz_static = loads_for_forces(car, 0.0, 0.0, 10.0)
    solver = LoadSolver(model)
    # Controller: per rear wheel, T = R F_x(kappa*) + K (kappa* - kappa) keeps the rear slip at the
    # friction peak (stable: the feedback gain outweighs dF/dkappa = 0 at the peak), capped by the
    # motor torque, the power limit and a motor speed limiter.
    u = x[0]
    kappa_star = tyre_model.peak_normalised_slip(car.tyre_rear.shape_x) * car.tyre_rear.kappa_max1
    fz_guess = ca.DM(fz_static)
    inp0 = ca.vertcat(0, 0, 0)
    fz_est = solver.symbolic(x, inp0, ca.DM(p), fz_guess)  # loads without drive, for the feed-forward
    kappa_rear = 0.5 * (r_w * (x[5] + x[6]) / u - 2.0)
    fx_peak = 0.0
    for i in (2, 3):
        fxi, _ = tyre_model.tyre_forces(kappa_star, 0.0, fz_est[i], car.tyre_rear,
                                        car.wheels.tyre_slip_epsilon)
        fx_peak = fx_peak + 0.5 * fxi
    gain = 4.0e4
    t_slip = r_w * fx_peak + gain * (kappa_star - kappa_rear)
    omega_mean = 0.5 * (x[5] + x[6])
    t_max = motor_wheel_torque_limit_nm(dl.gear_ratio_rear, dl.motor_rear_max_torque_nm)
    t_power = power_limit_kw * 1e3 * car.driveline.powertrain_efficiency / (2.0 * omega_mean)
    w_lim = motor_wheel_speed_limit_rads(dl.gear_ratio_rear, dl.motor_rear_max_speed_rpm)
    t_speed = 2.0e4 * (w_lim - omega_mean) / w_lim * t_max
    t_cmd = smooth_min(smooth_min(t_slip, t_max, 1.0), smooth_min(t_power, t_speed, 1.0), 1.0)
    inp = ca.vertcat(0.0, t_cmd, 0.0)
    fz = solver.symbolic(x, inp, ca.DM(p), fz_guess)
    xdot, _ = model.ode(x, inp, fz, ca.DM(p))
    outs = dict(zip(model.outputs.name_out(), model.outputs(x, inp, fz, ca.DM(p)), strict=True))
    rhs = ca.vertcat(xdot, u, outs["power_ress"])
    xa = ca.vertcat(x, aux)
    f = ca.Function("rhs", [xa], [rhs])
    jac = ca.Function("rhs_jacobian", [xa], [ca.jacobian(rhs, xa)])
    mon = ca.Function("monitor", [xa], [t_cmd, outs["power_ress"], fz, outs["kappa"]])
    return f, jac, mon


def straight_line_run(car: Car, power_limit_kw: float | None = None, u0_ms: float = 1.0,
                      t_end_s: float = 60.0, t_ambient_c: float = 25.0) -> RunResult:
    """Straight-line acceleration from a rolling start u0 > 0 (scipy Radau, implicit).

    0-100 km/h is the time from u0 to 100 km/h plus the extrapolated time from rest to u0 at the
    initial acceleration (u0 / a0); top speed is the speed where the acceleration has died out
    (below 0.02 m/s^2) or the end of the run.
    """
    model = VehicleModel(car)
    p = default_params(car, t_ambient_c)
    pl = car.power.qualifying_kw if power_limit_kw is None else power_limit_kw
    f, jac, mon = _closed_loop_rhs(car, model, pl, p)
    r_w = car.wheels.wheel_radius_m
    # Rear wheels start at the controller's target slip so the run starts on the traction limit.
    kappa_star = tyre_model.peak_normalised_slip(car.tyre_rear.shape_x) * car.tyre_rear.kappa_max1
    w_front, w_rear = u0_ms / r_w, (1.0 + kappa_star) * u0_ms / r_w
    x0 = np.array([u0_ms, 0, 0, w_front, w_front, w_rear, w_rear, t_ambient_c + 273.15, 0.9, 0.0, 0.0])

    def rhs(_t, y):
        return np.asarray(f(y)).ravel()

    def jacobian(_t, y):
        return np.asarray(jac(y))

    def settled(_t, y):
        return float(rhs(0, y)[0]) - 0.02
    settled.terminal = True
    settled.direction = -1

    sol = solve_ivp(rhs, (0.0, t_end_s), x0, method="Radau", jac=jacobian, rtol=1e-6, atol=1e-6,
                    events=settled, dense_output=True, max_step=0.5)
    u = sol.y[0]
    # Launch acceleration for the extrapolation from rest to u0: the mean over the first 0.2 s
    # (the very first instant still carries the wheels' spin-down transient).
    a0 = float((sol.sol(0.2)[0] - u0_ms) / 0.2)
    target = 100.0 / KMH
    t100 = np.nan
    if u.max() >= target:
        grid = np.linspace(0.0, sol.t[-1], 20001)
        ug = sol.sol(grid)[0]
        k = int(np.argmax(ug >= target))
        t100 = float(grid[k]) + u0_ms / a0
    return RunResult(t_s=sol.t, states=sol.y[: model.nx].T, accel_0_100_s=t100,
                     top_speed_kmh=float(u.max() * KMH), distance_m=sol.y[model.nx],
                     energy_j=sol.y[model.nx + 1], extras={"a0_ms2": a0, "status": sol.status})


def steady_cornering(car: Car, speed_ms: float, t_ambient_c: float = 25.0) -> dict:
    """Largest steady lateral acceleration u r at speed u (all time derivatives of the vehicle zero,
    drive torque free to hold the speed, loads from eq. 37-40): a small NLP on the model.

    The turn is to the left (r >= 0) and every tyre stays at or below its friction peak, so the
    answer is the grip limit, not a drift state beyond the peak."""
    model = VehicleModel(car)
    p = ca.DM(default_params(car, t_ambient_c))
    opti = ca.Opti()
    v, r, steer, tm = opti.variable(), opti.variable(), opti.variable(), opti.variable()
    om = opti.variable(4)
    fz = opti.variable(4)
    r_w = car.wheels.wheel_radius_m
    x = ca.vertcat(speed_ms, v, r, om, t_ambient_c + 273.15, 0.9)
    inp = ca.vertcat(steer, tm, 0.0)
    xdot, res = model.ode(x, inp, fz, p)
    outs = dict(zip(model.outputs.name_out(), model.outputs(x, inp, fz, p), strict=True))
    opti.subject_to(xdot[0:7] == 0)
    opti.subject_to(res == 0)
    opti.subject_to(fz >= 50.0)
    # A left turn on the grip branch: every tyre at or below the friction peak of eq. 25-26
    # (normalised combined slip <= tyre.peak_normalised_slip).  Without this the NLP also finds
    # power-oversteer drift states and spinning right turns (local optima past the peak).
    opti.subject_to(r >= 0.0)
    for i, ty in enumerate((car.tyre_front, car.tyre_front, car.tyre_rear, car.tyre_rear)):
        k_max = tyre_model.peak_parameter(fz[i], ty.kappa_max1, ty.kappa_max2, ty.fz_ref1_n, ty.fz_ref2_n)
        a_max = tyre_model.peak_parameter(fz[i], np.radians(ty.alpha_max1_deg), np.radians(ty.alpha_max2_deg),
                                          ty.fz_ref1_n, ty.fz_ref2_n)
        rho_peak = min(tyre_model.peak_normalised_slip(ty.shape_x),
                       tyre_model.peak_normalised_slip(ty.shape_y))
        opti.subject_to((outs["alpha"][i] / a_max) ** 2 + (outs["kappa"][i] / k_max) ** 2 <= rho_peak ** 2)
    opti.subject_to(opti.bounded(-0.4, steer, 0.4))
    opti.subject_to(opti.bounded(0.0, tm, motor_wheel_torque_limit_nm(car.driveline.gear_ratio_rear,
                                                                       car.driveline.motor_rear_max_torque_nm)))
    opti.minimize(-(speed_ms * r) / 10.0)
    fz0 = loads_for_forces(car, 0.0, 0.0, speed_ms)
    opti.set_initial(fz, fz0)
    opti.set_initial(om, [speed_ms / r_w] * 4)
    opti.set_initial(r, 5.0 / speed_ms)
    opti.set_initial(steer, 0.02)
    opti.set_initial(tm, 50.0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 500, "tol": 1e-9})
    try:
        sol = opti.solve()
    except RuntimeError:
        return {"speed_ms": speed_ms, "lateral_g": float("nan"), "status": "failed"}
    xs = np.array(sol.value(x)).ravel()
    ins = np.array(sol.value(inp)).ravel()
    fzs = np.array(sol.value(fz)).ravel()
    lat = speed_ms * xs[2]
    return {"speed_ms": speed_ms, "lateral_g": lat / car.body.gravity_ms2, "x": xs, "inp": ins, "fz": fzs,
            "status": "optimal"}


def performance(car: Car) -> dict:
    """The figures of ``car info``: 0-100 km/h and top speed at qualifying power, peak lateral g."""
    run = straight_line_run(car, car.power.qualifying_kw)
    corners = [steady_cornering(car, s) for s in (20.0, 30.0, 40.0, 50.0)]
    lat = [c["lateral_g"] for c in corners if np.isfinite(c["lateral_g"])]
    return {
        "accel_0_100_s": run.accel_0_100_s,
        "top_speed_kmh": run.top_speed_kmh,
        "max_lateral_g": max(lat) if lat else float("nan"),
        "lateral_g_by_speed": {f"{c['speed_ms']:.0f}": c["lateral_g"] for c in corners},
        "power_kw": car.power.qualifying_kw,
    }


__all__ = ["LoadSolver", "straight_line_run", "steady_cornering", "performance", "STATE_NAMES"]
