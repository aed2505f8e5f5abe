"""Normal loads: the balance equations 37-40 (with the ERRATA readings of eq. 38-40)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.model.loads import load_residuals, loads_for_forces
from fe_strategy.model.simulate import LoadSolver
from fe_strategy.model.vehicle import VehicleModel, default_params


@pytest.fixture(scope="module")
def gen2():
    return load_car("gen2")


def _geometry(car):
    bd = car.body
    return (bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.cg_height_m, bd.half_track_front_m,
            bd.half_track_rear_m, bd.mass_kg * bd.gravity_ms2)


def _downforce(car, u):
    a = car.aero
    return 0.5 * a.lift_coefficient * a.air_density_kgm3 * a.frontal_area_m2 * u * u   # eq. 41


@pytest.mark.parametrize("name", ["gen2", "gen3-paper", "gen3"])
@pytest.mark.parametrize("fx, fy, u", [(0.0, 0.0, 0.0), (6000.0, 0.0, 20.0), (-12000.0, 4000.0, 50.0),
                                       (2000.0, -15000.0, 40.0)])
def test_loads_for_forces_satisfy_eq_37_40(name, fx, fy, u):
    car = load_car(name)
    fz = loads_for_forces(car, fx, fy, u)
    res = [float(r) for r in load_residuals(car, fz, fx, fy, u)]
    assert np.max(np.abs(res)) < 1e-12


def test_static_loads_follow_weight_distribution(gen2):
    a, b, _, _, _, weight = _geometry(gen2)
    fz = loads_for_forces(gen2, 0.0, 0.0, 0.0)
    front, rear = weight * b / (a + b) / 2, weight * a / (a + b) / 2
    np.testing.assert_allclose(fz, [front, front, rear, rear], rtol=1e-12)
    assert (fz[0] + fz[1]) / weight == pytest.approx(0.40, abs=1e-3)   # the 40/60 split of the car file


@pytest.mark.parametrize("a_aero", [0.0, 1.0, 1.86, 3.1])
def test_aero_load_goes_where_the_centre_of_pressure_is(gen2, a_aero):
    car = gen2.with_overrides({"aero_centre_from_front_axle_m": a_aero})
    a, b, _, _, _, _ = _geometry(car)
    u = 60.0
    extra = loads_for_forces(car, 0.0, 0.0, u) - loads_for_forces(car, 0.0, 0.0, 0.0)
    faz = _downforce(car, u)
    assert extra.sum() == pytest.approx(faz, rel=1e-12)
    # a_A measured from the front axle: the front takes (L - a_A) / L of the downforce
    assert extra[0] + extra[1] == pytest.approx(faz * (a + b - a_aero) / (a + b), rel=1e-9, abs=1e-9)
    assert extra[0] == pytest.approx(extra[1]) and extra[2] == pytest.approx(extra[3])


def test_acceleration_moves_load_rearward(gen2):
    a, b, h, _, _, _ = _geometry(gen2)
    static = loads_for_forces(gen2, 0.0, 0.0, 30.0)
    for fx in (3000.0, -9000.0):
        d = loads_for_forces(gen2, fx, 0.0, 30.0) - static
        # longitudinal transfer h F_x / L, from the front to the rear (eq. 39)
        assert d[2] + d[3] == pytest.approx(h * fx / (a + b), rel=1e-10)
        assert d[0] + d[1] == pytest.approx(-h * fx / (a + b), rel=1e-10)
        assert np.sign(d[2]) == np.sign(fx) and np.sign(d[0]) == -np.sign(fx)


def test_left_turn_moves_load_to_the_right_wheels(gen2):
    _, _, h, wf, wr, _ = _geometry(gen2)
    fy = 8000.0       # positive F_y: a left turn (y points left)
    d = loads_for_forces(gen2, 0.0, fy, 30.0) - loads_for_forces(gen2, 0.0, 0.0, 30.0)
    assert d[1] > 0 and d[2] > 0 and d[0] < 0 and d[3] < 0     # wheels 2, 3 are on the right
    assert d.sum() == pytest.approx(0.0, abs=1e-9)
    # roll moment (eq. 38 with h): w_f (F_z2 - F_z1) + w_r (F_z3 - F_z4) = h F_y
    assert wf * (d[1] - d[0]) + wr * (d[2] - d[3]) == pytest.approx(h * fy, rel=1e-10)


@pytest.mark.parametrize("share", [0.0, 0.3, 0.5, 0.8, 1.0])
def test_d_is_the_front_share_of_lateral_transfer(gen2, share):
    car = gen2.with_overrides({"lateral_transfer_front_share": share})
    d = loads_for_forces(car, 1000.0, 9000.0, 30.0) - loads_for_forces(car, 1000.0, 0.0, 30.0)
    front, rear = d[1] - d[0], d[2] - d[3]
    assert front / (front + rear) == pytest.approx(share, abs=1e-12)


def test_newton_load_solver_in_a_manoeuvre():
    """In a braking left turn the loads depend on the tyre forces, which depend on the loads."""
    car = load_car("gen3-paper")
    model = VehicleModel(car)
    solver = LoadSolver(model)
    p = default_params(car)
    u, v, r, steer = 35.0, -0.4, 0.35, 0.06
    r_w = car.wheels.wheel_radius_m
    x = [u, v, r, 0.96 * u / r_w, 0.97 * u / r_w, 0.95 * u / r_w, 0.94 * u / r_w, 300.0, 0.6]
    inp = [steer, 0.0, -2500.0]
    guess = loads_for_forces(car, 0.0, 0.0, u)
    fz = np.asarray(solver.rootfinder(ca.DM(guess), ca.vertcat(ca.DM(x), ca.DM(inp), ca.DM(p)))).ravel()
    _, res = model.ode(x, inp, fz, p)
    assert np.max(np.abs(np.asarray(res))) < 1e-9
    outs = dict(zip(model.outputs.name_out(), model.outputs(x, inp, fz, p), strict=True))
    fx_total, fy_total = float(outs["fx_total"]), float(outs["fy_total"])
    assert fx_total < -5000 and fy_total > 5000      # braking hard while turning left
    # the same loads from the linear solve at the converged forces
    np.testing.assert_allclose(fz, loads_for_forces(car, fx_total, fy_total, u), rtol=1e-8)
    assert fz[0] + fz[1] > guess[0] + guess[1]          # braking loads the front
    assert fz[1] > fz[0] and fz[2] > fz[3]              # the left turn loads the right side
