"""Battery electro-thermal model (sec. 2.3, eq. 43-50, Table A1), hand values from battery_curves.csv."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from fe_strategy.data.cars import AS_PRINTED_SIGN, CARS_DIR, PAPER_RESULTS_SIGN, load_car
from fe_strategy.model import battery
from fe_strategy.model.loads import loads_for_forces
from fe_strategy.model.vehicle import OUTPUT_NAMES, VehicleModel, default_params


def _csv_rows() -> dict[float, dict[str, float]]:
    with open(CARS_DIR / "battery_curves.csv") as fh:
        rows = csv.DictReader(line for line in fh if not line.startswith("#"))
        return {round(float(r["soc"]), 4): {k: float(v) for k, v in r.items()} for r in rows}


CELLS = _csv_rows()


def _pack_by_hand(soc: float, n_parallel: float = 24.0):
    """Pack = 209 x cell OCV, R = 209 x R_cell / n_p, dU/dT = 209 x cell dU/dT (PARAMETERS.md sec. 1)."""
    row = CELLS[round(soc, 4)]
    return 209.0 * row["cell_ocv_V"], 209.0 * row["cell_R_ohm"] / n_parallel, 209.0 * row["cell_dUdT_V_per_K"]


def _current_by_hand(p, u, r):
    """Textbook root of R I^2 - U I + P = 0 on the low-current branch."""
    return (u - math.sqrt(u * u - 4 * r * p)) / (2 * r)


@pytest.fixture(scope="module")
def gen2():
    return load_car("gen2")


@pytest.fixture(scope="module")
def model(gen2):
    return VehicleModel(gen2)


@pytest.mark.parametrize("p_kw", [250.0, 200.0, 40.0, 0.5, 0.0, -5.0, -150.0, -250.0])
@pytest.mark.parametrize("soc", [0.1, 0.5, 0.95])
def test_current_root_reproduces_the_power(gen2, p_kw, soc):
    u, r = (float(battery.open_circuit_voltage(gen2, soc)), float(battery.resistance(gen2, soc)))
    p = p_kw * 1e3
    i = float(battery.current_a(p, u, r))
    assert u * i - r * i * i == pytest.approx(p, rel=1e-9, abs=1e-6)
    assert np.sign(i) == np.sign(p)                        # I > 0 discharging
    assert i == pytest.approx(_current_by_hand(p, u, r), rel=1e-9, abs=1e-9)
    assert u - i * r > 0.5 * u                             # the low-current (physical) root


@pytest.mark.parametrize("soc", [0.0, 0.1, 0.5, 1.0])
def test_max_power_is_u_squared_over_4r(gen2, soc):
    u, r, _ = _pack_by_hand(soc)
    got = battery.max_power_w(battery.open_circuit_voltage(gen2, soc), battery.resistance(gen2, soc))
    assert float(got) == pytest.approx(u * u / (4 * r), rel=1e-9)


def test_max_power_falls_below_race_power_when_empty(gen2):
    # at 0 % SOC: 522.5 V and 348 mOhm -> 196 kW, less than the 200 kW race limit
    u, r, _ = _pack_by_hand(0.0)
    assert u * u / (4 * r) < 200e3
    assert float(battery.max_power_w(battery.open_circuit_voltage(gen2, 0.0),
                                     battery.resistance(gen2, 0.0))) < 200e3
    # and well above the qualifying power in the usable window
    for soc in (0.2, 0.5, 0.9):
        assert float(battery.max_power_w(battery.open_circuit_voltage(gen2, soc),
                                         battery.resistance(gen2, soc))) > 2 * 250e3


def _outputs(model, soc, t_batt_k, t_motor, speed=40.0):
    car = model.car
    x = [speed, 0.0, 0.0, *([speed / car.wheels.wheel_radius_m] * 4), t_batt_k, soc]
    out = model.outputs(x, [0.0, t_motor, 0.0], loads_for_forces(car, 0.0, 0.0, speed), default_params(car))
    return {n: float(o[0]) for n, o in zip(OUTPUT_NAMES, out, strict=True) if np.asarray(o).size == 1}


@pytest.mark.parametrize("soc", [0.1, 0.5, 0.9])
@pytest.mark.parametrize("t_motor", [600.0, -400.0])
def test_heat_terms_match_hand_values(model, soc, t_motor):
    t_batt = 313.15
    o = _outputs(model, soc, t_batt, t_motor)
    u, r, dudt = _pack_by_hand(soc)
    i = _current_by_hand(o["power_ress"], u, r)
    assert o["ocv"] == pytest.approx(u, rel=1e-12)
    assert o["resistance"] == pytest.approx(r, rel=1e-12)
    assert o["current"] == pytest.approx(i, rel=1e-9)
    assert o["q_irr"] == pytest.approx(i * i * r, rel=1e-9)                   # eq. 45-46
    assert o["q_rev"] == pytest.approx(-i * t_batt * dudt, rel=1e-9, abs=1e-9)  # eq. 46 as printed


def test_reversible_heat_sign_follows_eq_46(model):
    """The shipped cars keep eq. 46 as printed (battery.reversible_heat_sign = -1: Q_rev = -I T dU/dT)."""
    assert model.car.battery.reversible_heat_sign == AS_PRINTED_SIGN
    t_batt = 308.15
    # dU/dT > 0 at 50 % SOC (entropic curve built to the paper's pattern), < 0 at 10 % and 100 %
    assert _pack_by_hand(0.5)[2] > 0 and _pack_by_hand(0.1)[2] < 0 and _pack_by_hand(1.0)[2] < 0
    drive, regen = 600.0, -400.0
    assert _outputs(model, 0.5, t_batt, drive)["q_rev"] < 0      # discharging, dU/dT > 0: cools
    assert _outputs(model, 0.5, t_batt, regen)["q_rev"] > 0      # charging, dU/dT > 0: heats
    assert _outputs(model, 0.1, t_batt, drive)["q_rev"] > 0      # discharging, dU/dT < 0: heats
    assert _outputs(model, 0.1, t_batt, regen)["q_rev"] < 0
    assert _outputs(model, 1.0, t_batt, drive)["q_rev"] > 0
    # the irreversible heat is positive either way
    assert _outputs(model, 0.5, t_batt, regen)["q_irr"] > 0
    assert _outputs(model, 0.5, t_batt, drive)["q_irr"] > 0


def _with_sign(car, sign):
    return car.with_overrides({"reversible_heat_sign": sign}, source="test")


def test_reversible_heat_closed_form_for_both_signs(gen2):
    """Q_rev = s I T_b dU/dT (eq. 46, ERRATA row 46).  At SOC 50 % dU/dT > 0: propelling (I > 0) the sign of the
    paper's results adds heat, the printed sign removes it; regenerating (I < 0) the other way round."""
    t_batt = 317.15
    u, r, dudt = _pack_by_hand(0.5)
    assert dudt > 0
    paper, printed = _with_sign(gen2, PAPER_RESULTS_SIGN), _with_sign(gen2, AS_PRINTED_SIGN)
    for p_kw in (200.0, -150.0):
        i = _current_by_hand(p_kw * 1e3, u, r)
        q_paper = float(battery.reversible_heat_w(paper, i, t_batt, dudt))
        q_printed = float(battery.reversible_heat_w(printed, i, t_batt, dudt))
        assert q_paper == pytest.approx(i * t_batt * dudt, rel=1e-15)
        assert q_printed == pytest.approx(-i * t_batt * dudt, rel=1e-15)
        if p_kw > 0:
            assert q_paper > 0 > q_printed      # propelling at SOC 50 %: adds heat / removes it
        else:
            assert q_printed > 0 > q_paper
    # Through the vehicle model (what the OCP integrates): the sign reaches q_rev and only q_rev.
    o_paper = _outputs(VehicleModel(paper), 0.5, t_batt, 600.0)
    o_printed = _outputs(VehicleModel(printed), 0.5, t_batt, 600.0)
    assert o_paper["q_rev"] == pytest.approx(-o_printed["q_rev"], rel=1e-12) and o_paper["q_rev"] > 0
    assert o_paper["q_irr"] == o_printed["q_irr"] and o_paper["current"] == o_printed["current"]


# Table 6 (SOC 50 %): peak propulsion heat for R(SOC), R + 20 % and R - 50 %, kW; the paper's ratios to case 1.
TABLE6_PEAK_HEAT_KW = (16.97, 19.99, 9.46)
TABLE6_RATIOS = (19.99 / 16.97, 9.46 / 16.97)          # 1.178, 0.557
TABLE6_SCALES = (1.0, 1.2, 0.5)
# How close the paper's sign comes to Table 6's ratios with our curves (measured: 0.020 and 0.005).
TABLE6_RATIO_TOL = 0.025


def _table6_peak_heats_kw(car, resistance_scale=1.0):
    """Q_irr + Q_rev at 200 kW (the race power the peak is reached at), SOC 50 %, 44 C, for the three R cases."""
    u, t_batt = float(battery.open_circuit_voltage(car, 0.5)), 44.0 + 273.15
    dudt = float(battery.entropic_coefficient(car, 0.5))
    out = []
    for scale in TABLE6_SCALES:
        r = float(battery.resistance(car, 0.5, scale * resistance_scale))
        i = float(battery.current_a(200e3, u, r))
        out.append((battery.irreversible_heat_w(i, r) + float(battery.reversible_heat_w(car, i, t_batt, dudt))) / 1e3)
    return np.array(out)


def test_table6_peak_heats_need_the_sign_of_the_papers_results(gen2):
    """The evidence of ERRATA row 46 (docs/decisions.md, "Reversible heat sign"): with our curves only
    Q_rev = +I T dU/dT gives Table 6's ratios; the printed sign gives far less than half the heat at half R."""
    paper = _table6_peak_heats_kw(_with_sign(gen2, PAPER_RESULTS_SIGN))
    printed = _table6_peak_heats_kw(_with_sign(gen2, AS_PRINTED_SIGN))
    assert paper == pytest.approx([16.18, 19.38, 8.93], abs=0.01)        # issue 22's numbers
    assert printed == pytest.approx([10.66, 13.78, 3.60], abs=0.01)
    paper_ratios, printed_ratios = paper[1:] / paper[0], printed[1:] / printed[0]
    assert paper_ratios == pytest.approx([1.198, 0.552], abs=0.01)
    assert printed_ratios == pytest.approx([1.293, 0.338], abs=0.01)
    for ours, table in zip(paper_ratios, TABLE6_RATIOS, strict=True):
        assert abs(ours - table) <= TABLE6_RATIO_TOL                   # the paper's sign: Table 6's ratios
    assert printed_ratios[1] < 0.5                                     # printed: less than half at half R
    assert abs(printed_ratios[0] - TABLE6_RATIOS[0]) > 4 * TABLE6_RATIO_TOL


def test_table6_peak_heats_fit_with_the_papers_sign_only(gen2):
    """An R level and an entropic scale fitted to Table 6's three heats: with the paper's sign R x 1.008 and
    dU/dT x 1.19 leave residuals under 0.14 kW; with the printed sign no values come within 1 kW of all three."""
    from scipy.optimize import least_squares

    def residuals(sign, x):
        car = gen2.with_overrides({"reversible_heat_sign": sign, "entropic_scale": x[1]}, source="test")
        return _table6_peak_heats_kw(car, x[0]) - np.array(TABLE6_PEAK_HEAT_KW)

    bounds = ([0.2, 0.0], [5.0, 3.0])   # the entropic scale's range as a condition
    paper = least_squares(lambda x: residuals(PAPER_RESULTS_SIGN, x), [1.0, 1.0], bounds=bounds)
    printed = least_squares(lambda x: residuals(AS_PRINTED_SIGN, x), [1.0, 1.0], bounds=bounds)
    assert paper.x == pytest.approx([1.008, 1.19], abs=0.01)
    assert np.max(np.abs(paper.fun)) < 0.14
    assert np.max(np.abs(printed.fun)) > 1.0


def test_low_soc_weight_is_a_smooth_step_from_10_to_50_percent():
    soc = np.array([0.0, 0.05, 0.1, 0.3, 0.5, 0.7, 1.0])
    assert np.array_equal(battery.low_soc_weight(soc), [1.0, 1.0, 1.0, 0.5, 0.0, 0.0, 0.0])
    grid = np.linspace(0.0, 1.0, 2001)
    w = battery.low_soc_weight(grid)
    assert np.all(np.diff(w) <= 0)                                        # monotone
    # C2 at both ends of the step: the one-sided cubic makes the difference quotients O(h) and O(h^2) there,
    # against a slope of 4.7 /SOC and a curvature of 36 /SOC^2 inside.
    h = 1e-4
    for end in (battery.LOW_SOC_FULL, battery.LOW_SOC_END):
        left, mid, right = (battery.low_soc_weight(np.array([end + d]))[0] for d in (-h, 0.0, h))
        assert abs(right - left) / (2 * h) < 1e-5
        assert abs(right - 2 * mid + left) / h**2 < 0.05
    assert float(battery.low_soc_weight(0.3)) == 0.5                     # the CasADi path (the OCP's)


def test_low_soc_factor_scales_r_below_mid_soc_only(gen2):
    twice = gen2.with_overrides({"low_soc_resistance_factor": 2.0}, source="test")
    soc = np.array([0.02, 0.1, 0.3, 0.5, 0.8])
    ratio = battery.resistance(twice, soc, 0.9) / battery.resistance(gen2, soc, 0.9)
    assert ratio == pytest.approx([2.0, 2.0, 1.5, 1.0, 1.0], rel=1e-12)  # 1 + (f - 1) w(SOC)
    assert float(battery.resistance(twice, 0.3)) == pytest.approx(1.5 * float(battery.resistance(gen2, 0.3)),
                                                                  rel=1e-12)
    # At factor 1 (the shipped cars) the curve is exactly the table's, on both paths.
    assert np.array_equal(battery.resistance(gen2, soc), gen2.battery.resistance_scale * np.interp(
        soc, *battery.curve_samples(gen2, "r_ohm")))


def test_entropic_scale_multiplies_du_dt(gen2):
    half = gen2.with_overrides({"entropic_scale": 0.5}, source="test")
    soc = np.array([0.1, 0.5, 1.0])
    assert battery.entropic_coefficient(half, soc) == pytest.approx(0.5 * battery.entropic_coefficient(gen2, soc),
                                                                    rel=1e-15)
    assert float(battery.entropic_coefficient(half, 0.5)) == pytest.approx(0.5 * _pack_by_hand(0.5)[2], rel=1e-9)


@pytest.mark.parametrize("name", ["gen2", "gen3-paper"])
def test_calibrated_cooling_is_about_280_w_per_k_at_race_speed(name):
    """gen2: set by hand on fig. 14 to 280 W/K at 36 m/s.  gen3-paper: the fitted Gen2's at every speed (sec.
    4.4 assumes the same battery and cooling; paper_energy_heat_paddle.toml fitted gen2-fit's)."""
    car = load_car(name)
    if name == "gen2":
        assert float(battery.cooling_coefficient_wk(car, 36.0)) == pytest.approx(280.0, rel=0.03)
    else:
        gen2_fit = load_car("gen2-fit")
        for speed in (10.0, 36.0, 60.0):
            assert float(battery.cooling_coefficient_wk(car, speed)) == \
                float(battery.cooling_coefficient_wk(gen2_fit, speed))
    # eq. 50: Q_ht = h_comb(V) A_b (T_b - T_amb), zero at ambient and rising with speed
    assert float(battery.cooling_heat_w(car, 36.0, 298.15, 298.15)) == 0.0
    assert float(battery.cooling_coefficient_wk(car, 60.0)) > float(battery.cooling_coefficient_wk(car, 20.0))


def test_gen3_cooling_is_the_physical_estimate():
    # PARAMETERS.md sec. 2 table: Gen3 hA = 73 W/K at 30 m/s, 101 W/K at 50 m/s
    car = load_car("gen3")
    assert float(battery.cooling_coefficient_wk(car, 30.0)) == pytest.approx(73.0, abs=1.5)
    assert float(battery.cooling_coefficient_wk(car, 50.0)) == pytest.approx(101.0, abs=1.5)


@pytest.mark.parametrize("name", ["gen2", "gen3-paper", "gen3"])
def test_thermal_mass_is_table_a1(name):
    assert battery.thermal_mass_jk(load_car(name)) == pytest.approx(317 * 1015 + 20 * 1800, rel=1e-12)


def test_temperature_and_soc_rates(model):
    car = model.car
    soc, t_batt = 0.5, 308.15
    x = [40.0, 0.0, 0.0, *([40.0 / 0.325] * 4), t_batt, soc]
    inp = [0.0, 700.0, 0.0]
    fz = loads_for_forces(car, 0.0, 0.0, 40.0)
    p = default_params(car, t_ambient_c=25.0)
    xdot = np.asarray(model.ode(x, inp, fz, p)[0]).ravel()
    o = _outputs(model, soc, t_batt, 700.0)
    # eq. 43 + 50 with the coolant: (Q1 + Q2 - Q_ht) / (m_b C_b + m_c C_c)
    q_ht = o["h_comb_a"] * (t_batt - 298.15)
    assert o["q_cool"] == pytest.approx(q_ht, rel=1e-12)
    assert xdot[7] == pytest.approx((o["q_irr"] + o["q_rev"] - q_ht) / 357755.0, rel=1e-9)
    # coulomb counting on a 24 x 3.0 Ah pack
    assert xdot[8] == pytest.approx(-o["current"] / (3600.0 * 72.0), rel=1e-12)
    assert xdot[8] < 0


def test_gen3_pack_has_23_parallel_strings():
    car = load_car("gen3")
    _, r, _ = _pack_by_hand(0.5, n_parallel=23.0)
    assert float(battery.resistance(car, 0.5)) == pytest.approx(r, rel=1e-12)
    assert float(battery.resistance(car, 0.5, 0.5)) == pytest.approx(0.5 * r, rel=1e-12)  # sec. 4.3.3 scale


def test_pack_energy_matches_parameters_md():
    # PARAMETERS.md sec. 1: 55.3 kWh by the integral of the OCV over 0-100 % SOC on the 72 Ah pack
    car = load_car("gen2")
    assert battery.pack_energy_kwh(car, 0.0, 1.0) == pytest.approx(55.3, rel=0.01)
    # the OCV rises with SOC: the upper half holds more energy
    assert battery.pack_energy_kwh(car, 0.5, 1.0) > battery.pack_energy_kwh(car, 0.0, 0.5)


def test_numpy_path_follows_the_casadi_splines(gen2):
    # On numpy arrays the curves are the CasADi splines sampled at NUMPY_CURVE_POINTS SOCs, linear in between:
    # within 1e-6 of each curve's size (docs/decisions.md); floats alone keep the CasADi path (the OCP's).
    import casadi as ca

    soc = np.linspace(0.0, 1.0, 257)
    for func in (battery.open_circuit_voltage, battery.resistance, battery.entropic_coefficient):
        on_numpy = func(gen2, soc)
        assert isinstance(on_numpy, np.ndarray) and on_numpy.shape == soc.shape
        spline = np.array([float(func(gen2, float(s))) for s in soc])
        assert np.max(np.abs(on_numpy - spline)) < 1e-6 * np.max(np.abs(spline))
        assert isinstance(func(gen2, 0.5), ca.DM)
    u, r = battery.open_circuit_voltage(gen2, soc), battery.resistance(gen2, soc)
    p = np.linspace(-250e3, 250e3, soc.size)
    current = battery.current_a(p, u, r)
    assert isinstance(current, np.ndarray)
    by_casadi = np.array([float(battery.current_a(float(a), float(b), float(c))) for a, b, c in zip(p, u, r,
                                                                                                     strict=True)])
    assert np.allclose(current, by_casadi, rtol=1e-13, atol=1e-9)
    speed = np.linspace(0.0, 80.0, 81)
    cooling = battery.cooling_coefficient_wk(gen2, speed)
    assert np.array_equal(cooling, [float(battery.cooling_coefficient_wk(gen2, float(v))) for v in speed])


def test_numpy_path_holds_the_curves_beyond_the_table(gen2):
    # A lap started at SOC 0 runs below the table: the numpy path holds the end values there.
    low = float(gen2.battery_table["soc"][0])
    for func in (battery.open_circuit_voltage, battery.resistance, battery.entropic_coefficient):
        assert func(gen2, np.array([low - 0.05]))[0] == pytest.approx(float(func(gen2, low)), rel=1e-12)


def test_lap_integrator_uses_the_vehicle_models_battery(model):
    # The surrogate's integrator steps this module's functions: its rates are the OCP's ODE (eq. 43-50).
    from fe_strategy.strategy.battery_integrator import BatteryIntegrator

    car = model.car
    soc, t_batt = 0.42, 311.15
    x = [40.0, 0.0, 0.0, *([40.0 / 0.325] * 4), t_batt, soc]
    inp = [0.0, 650.0, 0.0]
    xdot = np.asarray(model.ode(x, inp, loads_for_forces(car, 0.0, 0.0, 40.0), default_params(car, 25.0))[0]).ravel()
    o = _outputs(model, soc, t_batt, 650.0)
    integrator = BatteryIntegrator(car, 25.0)
    soc_rate, t_rate = integrator.rates(o["power_ress"], integrator.cooling_wk(40.0)[0], np.array(soc),
                                        np.array(t_batt))
    assert float(t_rate) == pytest.approx(xdot[7], rel=1e-6)
    assert float(soc_rate) == pytest.approx(xdot[8], rel=1e-6)
