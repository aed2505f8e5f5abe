"""Tyre model (eq. 13-26) and contact-point slips (eq. 15-20, ERRATA eq. 17-18).

Reference values come from Table 2 and from closed forms of eq. 25, never from the code under test.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from fe_strategy.data.cars import load_car
from fe_strategy.model import tyre
from fe_strategy.model.loads import loads_for_forces
from fe_strategy.model.vehicle import OUTPUT_NAMES, VehicleModel, default_params

# Table 2, front and rear: peak values at the reference loads 2000 N and 6000 N
TABLE2 = {
    "front": dict(mu_x=(1.4, 1.12), mu_y=(1.62, 1.3), kappa=(0.11, 0.10), alpha_deg=(9.0, 8.0)),
    "rear": dict(mu_x=(1.75, 1.4), mu_y=(1.8, 1.45), kappa=(0.11, 0.10), alpha_deg=(9.0, 8.0)),
}
Q = 1.9
EPS = 1e-6


@pytest.fixture(scope="module")
def gen2():
    return load_car("gen2")


def _table2_at(axle: str, key: str, fz: float) -> float:
    """Peak value at load fz, interpolated by hand between the two Table 2 loads (eq. 21-24)."""
    v1, v2 = TABLE2[axle][key]
    return v1 + (v2 - v1) * (fz - 2000.0) / 4000.0


def _forces(t, kappa, alpha, fz):
    fx, fy = tyre.tyre_forces(kappa, alpha, fz, t, EPS)
    return float(fx), float(fy)


def test_peak_normalised_slip_closed_form():
    # sin(Q atan(k rho)) is largest at Q atan(k rho) = pi/2, k = pi / (2 atan Q)  (ERRATA eq. 25)
    k = math.pi / (2.0 * math.atan(Q))
    rho = math.tan(math.pi / (2.0 * Q)) / k
    assert rho == pytest.approx(0.756, abs=0.005)
    assert tyre.peak_normalised_slip(Q) == pytest.approx(rho, rel=1e-12)


@pytest.mark.parametrize("axle", ["front", "rear"])
@pytest.mark.parametrize("fz", [2000.0, 4000.0, 6000.0])
def test_pure_longitudinal_peak(gen2, axle, fz):
    t = gen2.tyre_front if axle == "front" else gen2.tyre_rear
    kappa_max = _table2_at(axle, "kappa", fz)
    res = minimize_scalar(lambda k: -_forces(t, k, 0.0, fz)[0], bounds=(0.01, 0.3), method="bounded",
                          options={"xatol": 1e-8})
    peak = -res.fun
    assert peak == pytest.approx(_table2_at(axle, "mu_x", fz) * fz, rel=1e-5)
    assert res.x / kappa_max == pytest.approx(tyre.peak_normalised_slip(Q), abs=2e-3)
    # beyond the peak the force falls (the curve is not flat-topped)
    assert _forces(t, 2.0 * kappa_max, 0.0, fz)[0] < 0.97 * peak


@pytest.mark.parametrize("axle", ["front", "rear"])
@pytest.mark.parametrize("fz", [2000.0, 4000.0, 6000.0])
def test_pure_lateral_peak(gen2, axle, fz):
    t = gen2.tyre_front if axle == "front" else gen2.tyre_rear
    alpha_max = math.radians(_table2_at(axle, "alpha_deg", fz))
    res = minimize_scalar(lambda a: -_forces(t, 0.0, a, fz)[1], bounds=(0.01, 0.4), method="bounded",
                          options={"xatol": 1e-9})
    assert -res.fun == pytest.approx(_table2_at(axle, "mu_y", fz) * fz, rel=1e-5)
    assert res.x / alpha_max == pytest.approx(tyre.peak_normalised_slip(Q), abs=2e-3)


def test_combined_slip_lowers_both_forces(gen2):
    t, fz = gen2.tyre_rear, 4000.0
    for kappa, alpha in [(0.03, 0.03), (0.08, 0.1), (0.2, 0.05), (-0.05, -0.12)]:
        fx_c, fy_c = _forces(t, kappa, alpha, fz)
        fx_p, _ = _forces(t, kappa, 0.0, fz)
        _, fy_p = _forces(t, 0.0, alpha, fz)
        assert abs(fx_c) < abs(fx_p)
        assert abs(fy_c) < abs(fy_p)
        # the resultant never exceeds the larger friction ellipse axis times the load
        mu_big = max(_table2_at("rear", "mu_x", fz), _table2_at("rear", "mu_y", fz))
        assert math.hypot(fx_c, fy_c) <= mu_big * fz


def test_force_directions_and_odd_symmetry(gen2):
    t, fz = gen2.tyre_front, 3500.0
    for kappa in (0.01, 0.07, 0.15):
        fx, fy = _forces(t, kappa, 0.02, fz)
        fxm, fym = _forces(t, -kappa, 0.02, fz)
        assert fx > 0  # drive slip pushes forward
        assert fxm == pytest.approx(-fx, rel=1e-12)
        assert fym == pytest.approx(fy, rel=1e-12)
    for alpha in (0.01, 0.1, 0.2):
        fx, fy = _forces(t, 0.05, alpha, fz)
        fxm, fym = _forces(t, 0.05, -alpha, fz)
        assert fy > 0  # positive slip angle (eq. 17-20: delta > velocity angle) pushes left
        assert fym == pytest.approx(-fy, rel=1e-12)
        assert fxm == pytest.approx(fx, rel=1e-12)


@pytest.mark.parametrize("fz", [2000.0, 4000.0, 6000.0])
def test_finite_derivatives_and_stiffness_at_zero_slip(gen2, fz):
    t = gen2.tyre_rear
    k, a = ca.SX.sym("k"), ca.SX.sym("a")
    fx, fy = tyre.tyre_forces(k, a, fz, t, EPS)
    f = ca.vertcat(fx, fy)
    jac = ca.Function("j", [k, a], [ca.jacobian(f, ca.vertcat(k, a))])(0.0, 0.0).full()
    hess = ca.Function("h", [k, a], [ca.hessian(fx + fy, ca.vertcat(k, a))[0]])(0.0, 0.0).full()
    assert np.all(np.isfinite(jac)) and np.all(np.isfinite(hess))
    gain = math.pi / (2.0 * math.atan(Q))
    kx = _table2_at("rear", "mu_x", fz) * Q * gain * fz / _table2_at("rear", "kappa", fz)
    ky = _table2_at("rear", "mu_y", fz) * Q * gain * fz / math.radians(_table2_at("rear", "alpha_deg", fz))
    assert jac[0, 0] == pytest.approx(kx, rel=1e-4)   # dFx/dkappa
    assert jac[1, 1] == pytest.approx(ky, rel=1e-4)   # dFy/dalpha
    assert abs(jac[0, 1]) < 1e-9 * kx and abs(jac[1, 0]) < 1e-9 * ky


# ---- slips from the contact velocities (eq. 15-20, ERRATA) ---------------------------------------

def _state_outputs(car, u, v, r, steer, omega):
    model = VehicleModel(car)
    x = [u, v, r, *omega, 298.15, 0.5]
    fz = loads_for_forces(car, 0.0, 0.0, u)
    out = model.outputs(x, [steer, 0.0, 0.0], fz, default_params(car))
    return {n: np.asarray(o).ravel() for n, o in zip(OUTPUT_NAMES, out, strict=True)}


def _hand_contact(car, u, v, r, steer):
    """(v_long, alpha) per wheel from eq. 17-20 with w = half track and the ERRATA sign of eq. 17-18."""
    bd = car.body
    a, b, wf, wr = bd.cg_to_front_axle_m, bd.cg_to_rear_axle_m, bd.half_track_front_m, bd.half_track_rear_m
    c, s = math.cos(steer), math.sin(steer)
    v_long = [c * (u - r * wf) + s * (v + r * a),     # eq. 17, wheel 1 front-left
              c * (u + r * wf) + s * (v + r * a),     # eq. 18, wheel 2 front-right
              u + r * wr,                             # eq. 19, wheel 3 rear-right
              u - r * wr]                             # eq. 20, wheel 4 rear-left
    alpha = [steer - math.atan((v + r * a) / (u - r * wf)),
             steer - math.atan((v + r * a) / (u + r * wf)),
             -math.atan((v - r * b) / (u + r * wr)),
             -math.atan((v - r * b) / (u - r * wr))]
    return v_long, alpha


def test_free_rolling_wheels_have_zero_slip_ratio_in_a_turn(gen2):
    u, v, r, steer = 25.0, -0.6, 0.45, 0.08
    v_long, _ = _hand_contact(gen2, u, v, r, steer)
    omega = [vl / gen2.wheels.wheel_radius_m for vl in v_long]
    out = _state_outputs(gen2, u, v, r, steer, omega)
    assert np.max(np.abs(out["kappa"])) < 1e-12
    # the printed minus sign of eq. 17-18 would give the steered wheels a slip far above that tolerance
    printed = math.cos(steer) * (u - r * gen2.body.half_track_front_m) - math.sin(steer) * (v + r * 1.86)
    assert abs(v_long[0] / printed - 1.0) > 1e-3


def test_slip_angles_and_ratios_hand_case(gen2):
    u, v, r, steer = 20.0, 0.5, 0.3, 0.05
    omega = [62.0, 63.0, 64.0, 61.5]
    v_long, alpha = _hand_contact(gen2, u, v, r, steer)
    out = _state_outputs(gen2, u, v, r, steer, omega)
    np.testing.assert_allclose(out["alpha"], alpha, rtol=1e-12)
    kappa = [0.325 * omega[i] / v_long[i] - 1.0 for i in range(4)]
    np.testing.assert_allclose(out["kappa"], kappa, rtol=1e-10)
    # turning left with positive steer, the inner front wheel (1) has the smaller slip angle
    assert alpha[0] < alpha[1]
    # a number by hand: wheel 3, -atan((0.5 - 0.3*1.24) / (20 + 0.3*0.7525)) = -0.00632848 rad
    assert out["alpha"][2] == pytest.approx(-0.00632848, abs=1e-8)
