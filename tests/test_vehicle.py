"""The assembled 7-DOF car: energy balance of a manoeuvre, and simulation against the real car."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from fe_strategy.data.cars import load_car
from fe_strategy.model import simulate
from fe_strategy.model.loads import loads_for_forces
from fe_strategy.model.vehicle import VehicleModel, default_params

KMH = 3.6
# The motor's shaft work and the losses, each integrated as an extra state next to the car's.
WORK = ("power_motor_rear", "power_motor_front")
LOSSES = ("power_drag", "power_rolling", "power_tyre_slip", "power_diff", "power_friction_brake")


class OpenLoop:
    """The car under constant inputs, loads from the Newton LoadSolver, integrated with Radau."""

    def __init__(self, car, u0):
        self.car = car
        model = VehicleModel(car)
        self.nx = model.nx
        p = ca.DM(default_params(car))
        x = ca.SX.sym("x", model.nx)
        q = ca.SX.sym("q", len(WORK + LOSSES))
        inp = ca.SX.sym("inp", model.nu)
        fz = simulate.LoadSolver(model).symbolic(x, inp, p, ca.DM(loads_for_forces(car, 0.0, 0.0, u0)))
        xdot, res = model.ode(x, inp, fz, p)
        outs = dict(zip(model.outputs.name_out(), model.outputs(x, inp, fz, p), strict=True))
        rhs = ca.vertcat(xdot, *[outs[n] for n in WORK + LOSSES])
        xa = ca.vertcat(x, q)
        self.f = ca.Function("f", [xa, inp], [rhs])
        self.jac = ca.Function("rhs_jacobian", [xa, inp], [ca.jacobian(rhs, xa)])
        self.monitor = ca.Function("monitor", [xa, inp], [outs["kinetic_energy"], outs["kappa"], res, xdot])

    def run(self, y0, phases, rtol=1e-9, atol=1e-9):
        """phases: [(duration_s, (steer, torque_motor, torque_brake)), ...]; returns the end state."""
        y = np.asarray(y0, dtype=float)
        for duration, inp in phases:
            sol = solve_ivp(lambda _t, yy, inp=inp: np.asarray(self.f(yy, inp)).ravel(), (0.0, duration), y,
                            method="Radau", jac=lambda _t, yy, inp=inp: np.asarray(self.jac(yy, inp)),
                            rtol=rtol, atol=atol)
            assert sol.success, sol.message
            y = sol.y[:, -1]
            assert np.all(y[3:7] > 0.0), "a wheel locked and spun backwards: manoeuvre too harsh"
        return y


# ---- energy balance ------------------------------------------------------------------------------

def _phases(steer, t_brake):
    return [
        (1.0, (0.0, 500.0, 0.0)),                 # accelerate straight
        (1.5, (steer, 250.0, 0.0)),               # turn left under drive
        (1.5, (0.8 * steer, -150.0, t_brake)),    # brake in the turn: pedal (friction + regen) and paddle
    ]


# Gen3's front MGU takes the whole pedal below its 250 kW limit: start it fast and brake harder (with
# less steer) so that the limit bites and the friction brakes work too.
@pytest.mark.parametrize("name, u0, steer, t_brake", [("gen3-paper", 30.0, 0.03, -700.0),
                                                      ("gen2", 30.0, 0.03, -700.0),
                                                      ("gen3", 60.0, 0.008, -900.0)])
def test_motor_work_equals_kinetic_energy_change_plus_losses(name, u0, steer, t_brake):
    car = load_car(name)
    phases = _phases(steer, t_brake)
    sim = OpenLoop(car, u0)
    r_w = car.wheels.wheel_radius_m
    y0 = np.r_[u0, 0.0, 0.0, [u0 / r_w] * 4, 300.0, 0.6, np.zeros(len(WORK + LOSSES))]
    y1 = sim.run(y0, phases)
    ke0 = float(sim.monitor(y0, phases[0][1])[0])
    ke1, kappa, res, _ = sim.monitor(y1, phases[-1][1])
    assert np.max(np.abs(np.asarray(res))) < 1e-8          # the loads satisfy eq. 37-40 throughout
    assert np.max(np.abs(np.asarray(kappa))) < 0.3         # no wheel locked or spun up
    e = dict(zip(WORK + LOSSES, y1[sim.nx:], strict=True))
    work = e["power_motor_rear"] + e["power_motor_front"]
    residual = work - (float(ke1) - ke0) - sum(e[n] for n in LOSSES)
    scale = sum(abs(v) for v in e.values()) + abs(float(ke1) - ke0)
    tol = 1e-6 * scale
    assert abs(residual) < tol
    # every loss is a loss, and each is big enough that the wrong sign would break the balance
    for n in LOSSES:
        assert e[n] > 10 * tol, (n, e[n], tol)
    assert abs(float(ke1) - ke0) > 10 * tol
    assert e["power_motor_rear"] > 10 * tol
    if car.has_front_motor:
        assert e["power_motor_front"] < -10 * tol     # the front MGU regenerates under the pedal
    else:
        assert e["power_motor_front"] == 0.0          # Gen2: no front MGU
    # the yaw and wheel-spin terms are part of the kinetic energy (0.5 I_z r^2 + 0.5 J omega^2)
    assert y1[2] > 0.05


# ---- straight line against the real car ----------------------------------------------------------

@pytest.fixture(scope="module")
def gen2_quali():
    return simulate.straight_line_run(load_car("gen2"), 250.0)


def test_gen2_acceleration_and_top_speed_against_fia(gen2_quali):
    # FIA / Formula E Gen2 figures: 0-100 km/h 2.8 s, 280 km/h
    assert gen2_quali.accel_0_100_s == pytest.approx(2.8, rel=0.15)
    assert gen2_quali.top_speed_kmh == pytest.approx(280.0, rel=0.15)


def test_gen2_launch_is_no_faster_than_the_motor_torque_allows(gen2_quali):
    car = load_car("gen2")
    w, dl = car.wheels, car.driveline
    axle_force = 2 * 0.5 * dl.gear_ratio_rear * dl.motor_rear_max_torque_nm / w.wheel_radius_m
    spin = 2 * (w.wheel_inertia_front_kgm2 + w.wheel_inertia_rear_kgm2) / w.wheel_radius_m ** 2
    m_eff = car.body.mass_kg + spin
    a_max = axle_force / m_eff                    # no drag, no rolling resistance: an upper bound
    assert gen2_quali.extras["a0_ms2"] < a_max
    assert gen2_quali.accel_0_100_s > (100 / KMH) / a_max
    assert gen2_quali.accel_0_100_s < 1.1 * (100 / KMH) / a_max   # torque-limited up to 100 km/h at 250 kW
    # the RESS delivers at least the kinetic energy gained
    v = gen2_quali.states[:, 0]
    assert gen2_quali.energy_j[-1] > 0.5 * car.body.mass_kg * (v[-1] ** 2 - v[0] ** 2)
    assert np.all(np.diff(gen2_quali.distance_m) >= 0)


def _drag_limited_speed(car, shaft_power_w):
    a, bd = car.aero, car.body
    def surplus(v):
        drag = 0.5 * a.drag_coefficient * a.air_density_kgm3 * a.frontal_area_m2 * v * v            # eq. 42
        down = 0.5 * a.lift_coefficient * a.air_density_kgm3 * a.frontal_area_m2 * v * v             # eq. 41
        return shaft_power_w - (drag + a.rolling_resistance_coeff * (bd.mass_kg * bd.gravity_ms2 + down)) * v
    return brentq(surplus, 1.0, 300.0)


@pytest.mark.parametrize("name, power_kw", [("gen2", 200.0), ("gen2", 250.0), ("gen3", 200.0)])
def test_top_speed_is_the_power_or_motor_speed_limit(name, power_kw):
    car = load_car(name)
    dl = car.driveline
    v_power = _drag_limited_speed(car, power_kw * 1e3 * dl.powertrain_efficiency)
    v_motor = dl.motor_rear_max_speed_rpm * 2 * math.pi / 60 / dl.gear_ratio_rear * car.wheels.wheel_radius_m
    run = simulate.straight_line_run(car, power_kw)
    v_top = run.top_speed_kmh / KMH
    assert v_top <= min(v_power, v_motor) * 1.001
    assert v_top >= 0.98 * min(v_power, v_motor)      # minus the rear wheels' drive slip (about 1 %)


# ---- cornering -----------------------------------------------------------------------------------

def _grip_bound_g(car, speed):
    """Sum of mu_y,max(F_z) F_z over the wheels at the loads without lateral transfer, / M g.

    The peak friction falls with load (Table 2), so load transfer can only lower it: an upper bound."""
    fz = loads_for_forces(car, 0.0, 0.0, speed)
    total = 0.0
    for i, t in enumerate((car.tyre_front, car.tyre_front, car.tyre_rear, car.tyre_rear)):
        mu = t.mu_y_max1 + (t.mu_y_max2 - t.mu_y_max1) * (fz[i] - t.fz_ref1_n) / (t.fz_ref2_n - t.fz_ref1_n)
        total += mu * fz[i]
    return total / (car.body.mass_kg * car.body.gravity_ms2)


@pytest.mark.parametrize("name", ["gen2", "gen3-paper", "gen3"])
def test_peak_lateral_acceleration_is_plausible(name):
    car = load_car(name)
    low, high = simulate.steady_cornering(car, 20.0), simulate.steady_cornering(car, 50.0)
    assert low["status"] == high["status"] == "optimal"
    assert 1.4 <= high["lateral_g"] <= 2.3
    assert 1.2 <= low["lateral_g"] <= 2.0
    assert high["lateral_g"] > low["lateral_g"] + 0.1       # downforce (eq. 41) adds grip with speed
    for c, s in ((low, 20.0), (high, 50.0)):
        assert 0.8 * _grip_bound_g(car, s) < c["lateral_g"] < _grip_bound_g(car, s)
        # the returned state is a left turn at speed: lateral acceleration u r
        assert c["x"][0] == s and c["x"][2] > 0
        assert c["lateral_g"] == pytest.approx(s * c["x"][2] / car.body.gravity_ms2, rel=1e-12)


@pytest.mark.parametrize("name, speed",
                         [("gen2", 30.0), ("gen2", 40.0), ("gen2-fit", 40.0), ("gen3-paper", 40.0), ("gen3", 50.0)])
def test_steady_cornering_is_a_stable_equilibrium(name, speed):
    car = load_car(name)
    sc = simulate.steady_cornering(car, speed)
    assert sc["status"] == "optimal"
    sim = OpenLoop(car, speed)
    inp = tuple(sc["inp"])
    y0 = np.r_[sc["x"], np.zeros(len(WORK + LOSSES))]
    _, _, res, xdot = sim.monitor(y0, inp)
    assert np.max(np.abs(np.asarray(res))) < 1e-8
    assert np.max(np.abs(np.asarray(xdot)[:7])) < 1e-6
    # stays put for 0.5 s
    y1 = sim.run(y0, [(0.5, inp)])
    scale = np.array([speed, 1.0, 1.0, *([speed / car.wheels.wheel_radius_m] * 4)])
    assert np.max(np.abs(y1[:7] - y0[:7]) / scale) < 1e-6
    # and a small disturbance of the lateral velocity and yaw rate dies away (no drift state)
    kick = np.zeros_like(y0)
    kick[1], kick[2] = 0.05, 0.005
    # (a lightly damped yaw oscillation on the fitted cars: at 0.5 s it can be near a peak, by 2 s it is gone)
    y2 = sim.run(y0 + kick, [(2.0, inp)])
    assert abs(y2[1] - y0[1]) < 0.1 * kick[1] and abs(y2[2] - y0[2]) < 0.1 * kick[2]


def test_performance_figures():
    """`car info`'s figures for Gen2 at qualifying power, each against bounds from the car's parameters."""
    car = load_car("gen2")
    perf = simulate.performance(car)
    b, a, w, dl, tyre = car.body, car.aero, car.wheels, car.driveline, car.tyre_rear
    m, g, r = b.mass_kg, b.gravity_ms2, w.wheel_radius_m
    wheelbase = b.cg_to_front_axle_m + b.cg_to_rear_axle_m
    power_w = perf["power_kw"] * 1e3 * dl.powertrain_efficiency
    q_drag = 0.5 * a.air_density_kgm3 * a.drag_coefficient * a.frontal_area_m2
    q_lift = 0.5 * a.air_density_kgm3 * a.lift_coefficient * a.frontal_area_m2
    assert perf["power_kw"] == car.power.qualifying_kw
    # Top speed: where the power is all spent on drag and rolling resistance (with downforce), or where the
    # motor reaches its speed limit if that comes first; the driven wheels' slip (about 1 %) and the tyre
    # and differential losses keep it a little below.
    v_power = brentq(lambda v: (q_drag * v * v + a.rolling_resistance_coeff * (m * g + q_lift * v * v)) * v
                     - power_w, 1.0, 200.0)
    v_motor = dl.motor_rear_max_speed_rpm * 2 * math.pi / 60 / dl.gear_ratio_rear * r
    v_top = perf["top_speed_kmh"] / KMH
    assert 0.97 * min(v_power, v_motor) < v_top <= min(v_power, v_motor)
    # 0-100 km/h (rear drive): no quicker than the motor torque, the tyre's best friction with all the
    # longitudinal load transfer onto the rear axle, or the power allow (accelerating the car's mass only);
    # no slower than the static rear load at the tyre's lowest peak friction, the motor torque or the
    # power at 100 km/h allow, less drag and rolling resistance at 100 km/h, with the wheels' inertia.
    v100 = 100.0 / KMH
    a_best = min(dl.motor_rear_max_torque_nm * dl.gear_ratio_rear / r / m,
                 tyre.mu_x_max1 * g * b.cg_to_front_axle_m / (wheelbase - tyre.mu_x_max1 * b.cg_height_m))
    t_best = max(v100 / a_best, 0.5 * m * v100**2 / power_w)
    m_eff = m + 2 * (w.wheel_inertia_front_kgm2 + w.wheel_inertia_rear_kgm2) / r**2
    a_worst = min(tyre.mu_x_max2 * m * g * b.cg_to_front_axle_m / wheelbase,
                  dl.motor_rear_max_torque_nm * dl.gear_ratio_rear / r, power_w / v100) / m_eff \
        - (q_drag * v100**2 + a.rolling_resistance_coeff * m * g) / m_eff
    assert t_best < perf["accel_0_100_s"] < v100 / a_worst
    # Lateral: grip grows with speed (downforce, eq. 41), below the friction of the unloaded tyres.
    by_speed = {float(k): v for k, v in perf["lateral_g_by_speed"].items()}
    assert sorted(by_speed) == [20.0, 30.0, 40.0, 50.0]
    g_list = [by_speed[s] for s in sorted(by_speed)]
    assert all(x < y for x, y in zip(g_list, g_list[1:], strict=False))
    for speed, lateral in by_speed.items():
        assert 0.8 * _grip_bound_g(car, speed) < lateral < _grip_bound_g(car, speed), speed
    assert perf["max_lateral_g"] == by_speed[50.0]
