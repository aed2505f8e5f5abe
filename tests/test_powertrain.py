"""Powertrain (eq. 27-36 with the ERRATA readings): differentials, pedal and paddle torques, regen
blending, motor and RESS power."""

from __future__ import annotations

import numpy as np
import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.model import powertrain
from fe_strategy.model.loads import loads_for_forces
from fe_strategy.model.vehicle import OUTPUT_NAMES, VehicleModel, default_params


@pytest.fixture(scope="module")
def models():
    return {n: VehicleModel(load_car(n)) for n in ("gen2", "gen3-paper", "gen3")}


def _out(model, u, t_motor=0.0, t_brake=0.0, omega=None, steer=0.0, r=0.0):
    car = model.car
    if omega is None:
        omega = [u / car.wheels.wheel_radius_m] * 4
    x = [u, 0.0, r, *omega, 303.15, 0.5]
    fz = loads_for_forces(car, 0.0, 0.0, u)
    out = model.outputs(x, [steer, t_motor, t_brake], fz, default_params(car))
    return {n: np.asarray(o).ravel() if np.asarray(o).size > 1 else float(o)
            for n, o in zip(OUTPUT_NAMES, out, strict=True)}


def _spin_torques(model, u, omega, t_motor=0.0, t_brake=0.0):
    """Applied wheel torques recovered from the wheel equations: J domega/dt + F_x R (eq. 28-31)."""
    car = model.car
    x = [u, 0.0, 0.0, *omega, 303.15, 0.5]
    inp = [0.0, t_motor, t_brake]
    fz = loads_for_forces(car, 0.0, 0.0, u)
    xdot, _ = model.ode(x, inp, fz, default_params(car))
    xdot = np.asarray(xdot).ravel()
    o = _out(model, u, t_motor, t_brake, omega)
    w = car.wheels
    j = [w.wheel_inertia_front_kgm2] * 2 + [w.wheel_inertia_rear_kgm2] * 2
    return np.array([j[i] * xdot[3 + i] + o["fx"][i] * w.wheel_radius_m for i in range(4)])


# ---- differentials (eq. 27) ----------------------------------------------------------------------

@pytest.mark.parametrize("name, axle", [("gen2", "rear"), ("gen3-paper", "rear"), ("gen3-paper", "front")])
@pytest.mark.parametrize("faster", ["left", "right"])
def test_differential_moves_torque_from_the_faster_to_the_slower_wheel(models, name, axle, faster):
    model = models[name]
    car = model.car
    u = 30.0
    w0 = u / car.wheels.wheel_radius_m
    dw = 4.0
    omega = [w0] * 4
    # wheels: 1 front-left, 2 front-right, 3 rear-right, 4 rear-left
    left, right = (0, 1) if axle == "front" else (3, 2)
    omega[left] += dw / 2 if faster == "left" else -dw / 2
    omega[right] += -dw / 2 if faster == "left" else dw / 2
    k_d = car.driveline.diff_damping_front_nms if axle == "front" else car.driveline.diff_damping_rear_nms
    base = _spin_torques(model, u, [w0] * 4)
    torques = _spin_torques(model, u, omega) - base
    fast, slow = (left, right) if faster == "left" else (right, left)
    assert torques[fast] == pytest.approx(-0.5 * k_d * dw, rel=1e-6)
    assert torques[slow] == pytest.approx(0.5 * k_d * dw, rel=1e-6)
    o = _out(model, u, omega=omega)
    assert o["power_diff"] == pytest.approx(0.5 * k_d * dw ** 2, rel=1e-9)
    assert o["power_diff"] >= 0.0


def test_gen2_has_no_front_differential(models):
    car = models["gen2"].car
    u = 30.0
    w0 = u / car.wheels.wheel_radius_m
    omega = [w0 + 3.0, w0 - 3.0, w0, w0]
    d = _spin_torques(models["gen2"], u, omega) - _spin_torques(models["gen2"], u, [w0] * 4)
    assert np.max(np.abs(d)) < 1e-9
    assert _out(models["gen2"], u, omega=omega)["power_diff"] == 0.0


@pytest.mark.parametrize("k_d", [0.0, 5.0, 10.47, 40.0])
def test_diff_dissipation_is_half_kd_dw_squared(k_d):
    car = load_car("gen3-paper").with_overrides({"diff_damping_rear_nms": k_d,
                                                  "diff_damping_front_nms": 2 * k_d})
    omega = [100.0, 97.0, 101.5, 99.0]
    got = float(powertrain.diff_dissipation(car, omega))
    assert got == pytest.approx(0.5 * k_d * 2.5 ** 2 + 0.5 * 2 * k_d * 3.0 ** 2, rel=1e-12, abs=1e-12)


# ---- drive --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["gen2", "gen3-paper", "gen3"])
@pytest.mark.parametrize("t_motor", [50.0, 400.0, 1200.0])
def test_drive_power_is_torque_times_rear_wheel_speeds(models, name, t_motor):
    model = models[name]
    omega = [150.0, 150.0, 152.0, 149.0]
    o = _out(model, 48.0, t_motor=t_motor, omega=omega)
    assert o["power_motor_rear"] == pytest.approx(t_motor * (152.0 + 149.0), rel=1e-4)
    assert o["power_drive"] == pytest.approx(o["power_motor_rear"], rel=1e-5, abs=1.0)
    # no pedal: the front motor idles (the regen smoothing leaves well under a watt)
    assert o["power_motor_front"] == pytest.approx(0.0, abs=1.0)
    assert o["power_regen"] == pytest.approx(0.0, abs=1.0)
    assert o["power_friction_brake"] == pytest.approx(0.0, abs=1.0)


def test_regen_paddle_is_negative_motor_torque(models):
    o = _out(models["gen2"], 40.0, t_motor=-300.0)
    w = 40.0 / 0.325
    assert o["power_motor_rear"] == pytest.approx(-300.0 * 2 * w, rel=1e-3)
    assert o["power_regen"] == pytest.approx(300.0 * 2 * w, rel=1e-3)
    assert o["power_drive"] == 0.0


# ---- brake pedal and regen blending (eq. 28-31, 34-36) ------------------------------------------

def test_gen2_high_speed_braking_caps_rear_regen_at_the_limit(models):
    model = models["gen2"]
    car = model.car
    u = 70.0
    omega_rear_sum = 2 * u / car.wheels.wheel_radius_m
    t_brake = -4000.0
    o = _out(model, u, t_brake=t_brake)
    pedal_rear = (1 - car.driveline.brake_bias_front) * t_brake       # per rear wheel (eq. 30-31)
    limit = car.driveline.regen_rear_max_kw * 1e3
    assert abs(pedal_rear) * omega_rear_sum > 2 * limit                # the pedal asks for far more
    assert -o["power_motor_rear"] <= limit + 500.0                    # capped at 250 kW (+ smoothing)
    assert -o["power_motor_rear"] >= limit - 2500.0                   # and regen uses the whole limit
    # the rest is friction: regen + friction = the rear pedal torque, per wheel
    assert o["regen_rear"] + o["friction_rear"] == pytest.approx(pedal_rear, rel=1e-12)
    assert o["friction_rear"] < 0.5 * pedal_rear
    # Gen2 fronts are friction only
    assert o["regen_front"] == 0.0
    assert o["power_motor_front"] == 0.0
    assert o["friction_front"] == pytest.approx(car.driveline.brake_bias_front * t_brake, rel=1e-12)
    friction = -(o["friction_front"] * 2 * u / 0.325 + o["friction_rear"] * omega_rear_sum)
    assert o["power_friction_brake"] == pytest.approx(friction, rel=1e-9)


@pytest.mark.parametrize("name, overrides",
                         [("gen2", {}), ("gen2", {"regen_share": 0.65}), ("gen3-paper", {})])
def test_low_speed_regen_share_is_k_r(name, overrides):
    car = load_car(name).with_overrides(overrides) if overrides else load_car(name)
    model = VehicleModel(car)
    t_brake = -1500.0
    o = _out(model, 8.0, t_brake=t_brake)
    kb, kr = car.driveline.brake_bias_front, car.driveline.regen_share
    pedal_rear = (1 - kb) * t_brake
    assert o["regen_rear"] == pytest.approx(kr * pedal_rear, rel=2e-3)
    assert o["friction_rear"] == pytest.approx((1 - kr) * pedal_rear, rel=2e-3, abs=0.5)
    if car.has_front_motor:
        assert o["regen_front"] == pytest.approx(kr * kb * t_brake, rel=2e-3)


def test_gen3_paper_regenerates_on_the_front_axle_and_gen2_does_not(models):
    for name in ("gen3-paper", "gen2"):
        o = _out(models[name], 45.0, t_brake=-2500.0)
        if name == "gen3-paper":
            assert o["power_motor_front"] < -50e3
            assert o["regen_front"] < 0.0
            assert -o["power_motor_front"] <= models[name].car.driveline.regen_front_max_kw * 1e3 + 500.0
        else:
            assert o["power_motor_front"] == 0.0
            assert o["regen_front"] == 0.0
        assert o["power_motor_rear"] < 0.0


@pytest.mark.parametrize("name", ["gen2", "gen3-paper", "gen3"])
def test_brake_torque_reaches_the_wheels_with_the_bias(models, name):
    model = models[name]
    kb = model.car.driveline.brake_bias_front
    u = 40.0
    w0 = u / model.car.wheels.wheel_radius_m
    t_brake = -1800.0
    d = _spin_torques(model, u, [w0] * 4, t_brake=t_brake) - _spin_torques(model, u, [w0] * 4)
    np.testing.assert_allclose(d, [kb * t_brake] * 2 + [(1 - kb) * t_brake] * 2, rtol=1e-9, atol=1e-9)


# ---- efficiency -----------------------------------------------------------------------------------

def test_efficiency_below_one_separates_ress_and_shaft_power(models):
    model = models["gen3"]
    eta = model.car.driveline.powertrain_efficiency
    assert eta < 1.0
    drive = _out(model, 40.0, t_motor=500.0)
    assert drive["power_ress"] > drive["power_motor_rear"] > 0
    # (+ at most 2 x 15 W: the smoothed drive/regen split of an idle motor, POWER_EPS_W)
    assert drive["power_ress"] == pytest.approx(drive["power_motor_rear"] / eta, rel=1e-4, abs=30.0)
    regen = _out(model, 40.0, t_motor=-400.0, t_brake=-2000.0)
    shaft = regen["power_motor_rear"] + regen["power_motor_front"]
    assert shaft < 0 and regen["power_motor_front"] < 0
    assert 0 > regen["power_ress"] > shaft                       # less comes back than the shafts give
    assert regen["power_ress"] == pytest.approx(shaft * eta, rel=1e-4, abs=30.0)
    # the paper cars have no efficiency: RESS power = shaft power
    paper = _out(models["gen2"], 40.0, t_motor=500.0)
    assert paper["power_ress"] == pytest.approx(paper["power_motor_rear"], rel=1e-12)


def test_front_regen_charges_the_ress(models):
    """Both motors' shaft power reaches the RESS: with eta = 1 it is their sum (gen3-paper braking)."""
    o = _out(models["gen3-paper"], 45.0, t_motor=-100.0, t_brake=-2500.0)
    assert o["power_motor_front"] < 0 and o["power_motor_rear"] < 0
    assert o["power_ress"] == pytest.approx(o["power_motor_rear"] + o["power_motor_front"], rel=1e-12)
    assert o["power_regen"] == pytest.approx(-o["power_ress"], rel=1e-12)
    assert o["current"] < 0                                   # charging
