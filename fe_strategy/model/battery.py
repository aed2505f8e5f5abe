"""Battery electro-thermal model (sec. 2.3, eq. 43-50, Table A1).

Lumped battery + coolant thermal mass; heat = irreversible I^2 R(SOC) plus reversible (entropic)
s I T_b dU_oc/dT(SOC) (eq. 46: I > 0 discharging, T_b in kelvin; s = +1 as the paper's results were
computed, -1 as eq. 46 is printed, a car-file choice: ERRATA.md row 46); cooling by a
speed-dependent combined coefficient h_comb(V) A_b (eq. 50).  Curves against SOC are cubic
B-spline interpolants of ``cars/battery_curves.csv`` (C2: no kinks for the optimiser), with the
car's calibration factors: the resistance scale, a low-SOC resistance factor and a factor on dU/dT.

Every function takes CasADi symbols (the optimal control problem) or numbers.  On numpy arrays or
numpy scalars the functions take a numpy path (the lap surrogate integrates this same model along
solved laps): the algebra is the same, a curve is the spline sampled at ``NUMPY_CURVE_POINTS`` SOCs
and interpolated linearly (``curve_samples``), and the cooling coefficient is CasADi's arithmetic
evaluated on the numbers.  Python floats alone keep the CasADi path.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from fe_strategy.data.cars import Car

#: SOCs at which the numpy path samples a curve's spline, spanning its table; linear in between
#: (docs/decisions.md, "How does the numpy battery path evaluate the SOC curves?").
NUMPY_CURVE_POINTS = 4001

#: Cars whose sampled curves are kept by identity (``car.battery_table`` reads the curve file on each access).
CAR_CACHE_SIZE = 16

_CURVES: dict[tuple, ca.Function] = {}
_SAMPLES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_CAR_SAMPLES: dict[int, tuple[Car, dict]] = {}


def _curve(car: Car, key: str) -> ca.Function:
    table = car.battery_table
    cache_key = (key, table["soc"].tobytes(), table[key].tobytes())
    if cache_key not in _CURVES:
        _CURVES[cache_key] = ca.interpolant(f"pack_{key}", "bspline", [table["soc"]], table[key])
    return _CURVES[cache_key]


_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)
_NUMPY_TYPES = (np.ndarray, np.generic)


def _on_numpy(*values) -> bool:
    """True for the numpy path: some value is a numpy array or scalar and none is a CasADi type."""
    numpy = False
    for v in values:
        if isinstance(v, _CASADI_TYPES):
            return False
        numpy = numpy or isinstance(v, _NUMPY_TYPES)
    return numpy


def curve_samples(car: Car, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(SOC, value): the spline of curve ``key`` (a column of the car's battery table) evaluated at
    NUMPY_CURVE_POINTS SOCs from the table's first to its last SOC; the numpy path's look-up table."""
    entry = _CAR_SAMPLES.get(id(car))
    if entry is None:        # a Car is frozen; the entry holds it, so its id is not reused while cached
        if len(_CAR_SAMPLES) >= CAR_CACHE_SIZE:
            _CAR_SAMPLES.clear()
        entry = _CAR_SAMPLES[id(car)] = (car, {})
    per_car = entry[1]
    if key not in per_car:
        table = car.battery_table
        cache_key = (key, table["soc"].tobytes(), table[key].tobytes())
        if cache_key not in _SAMPLES:
            soc = np.linspace(float(table["soc"][0]), float(table["soc"][-1]), NUMPY_CURVE_POINTS)
            _SAMPLES[cache_key] = (soc, np.asarray(_curve(car, key)(soc.reshape(1, -1))).ravel())
        per_car[key] = _SAMPLES[cache_key]
    return per_car[key]


def _curve_at(car: Car, key: str, soc):
    """Curve ``key`` at ``soc``.  The numpy path holds the end values beyond the table (np.interp) where the
    spline would extrapolate its end cubic: a lap started at SOC 0 runs below the table."""
    if isinstance(soc, _NUMPY_TYPES):
        grid, values = curve_samples(car, key)
        return np.interp(soc, grid, values)
    return _curve(car, key)(soc)


def open_circuit_voltage(car: Car, soc):
    """U_oc_b(SOC), pack, V (fig. A3; pack = series x cell)."""
    return _curve_at(car, "ocv_v", soc)


#: The low-SOC resistance weight w(SOC) is 1 up to this SOC ...
LOW_SOC_FULL = 0.10
#: ... and 0 from this one (mid SOC) up; a C2 quintic step in between (``low_soc_weight``).
LOW_SOC_END = 0.50


def _clip01(x):
    if _on_numpy(x):
        return np.clip(x, 0.0, 1.0)
    return ca.fmin(ca.fmax(x, 0.0), 1.0)


def low_soc_weight(soc):
    """w(SOC): 1 for SOC <= LOW_SOC_FULL (10 %), 0 for SOC >= LOW_SOC_END (50 %), and in between
    1 - (10 t^3 - 15 t^4 + 6 t^5) with t = (SOC - 0.1) / 0.4: twice continuously differentiable
    (first and second derivatives zero at both ends), monotone.  Where the low-SOC resistance factor acts: not
    the paper's (eq. 45-46 take R(SOC) as given), a calibration freedom for the shape of fig. A4 below mid SOC
    (issue 22; docs/correlation.md)."""
    t = _clip01((soc - LOW_SOC_FULL) / (LOW_SOC_END - LOW_SOC_FULL))
    return 1.0 - t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def low_soc_resistance_shape(soc, factor):
    """1 + (f - 1) w(SOC): the low-SOC factor f on R(SOC) (eq. 45-46, fig. A4 reshaped below mid SOC):
    f at SOC <= 10 %, 1 at SOC >= 50 %, blended by ``low_soc_weight`` in between; exactly 1 for f = 1."""
    return 1.0 + (factor - 1.0) * low_soc_weight(soc)


def resistance(car: Car, soc, resistance_scale=1.0):
    """R(SOC), ohmic + polarisation, pack, ohm (eq. 45-46, fig. A4), times a scale (sec. 4.3.3) and the car's
    low-SOC shape: R = s R_curve(SOC) (1 + (f - 1) w(SOC)), f = ``battery.low_soc_resistance_factor``
    (``low_soc_resistance_shape``; f = 1: the curve as given)."""
    r_ohm = resistance_scale * _curve_at(car, "r_ohm", soc)
    factor = car.battery.low_soc_resistance_factor
    if isinstance(factor, int | float) and factor == 1.0:   # a number: the curve as given, exactly
        return r_ohm
    return r_ohm * low_soc_resistance_shape(soc, factor)


def entropic_coefficient(car: Car, soc):
    """dU_oc/dT(SOC), pack, V/K (eq. 46, fig. A2), times the car's ``battery.entropic_scale``."""
    return car.battery.entropic_scale * _curve_at(car, "dudt_v_per_k", soc)


def max_power_w(u_oc, r_ohm):
    """The largest power a source U_oc with internal resistance R can deliver: U_oc^2 / (4 R)."""
    return u_oc * u_oc / (4.0 * r_ohm)


def current_a(power_w, u_oc, r_ohm):
    """Battery current for RESS power P (I > 0 discharging): the physical root of
    P = U_oc I - R I^2, written as I = 2P / (U_oc + sqrt(U_oc^2 - 4 R P)) (stable at P = 0 and for
    charging).  The root is guarded so that an optimiser iterate beyond U_oc^2/4R stays finite; the
    optimal control problem constrains P below that limit."""
    disc = u_oc * u_oc - 4.0 * r_ohm * power_w
    if _on_numpy(power_w, u_oc, r_ohm):
        return 2.0 * power_w / (u_oc + np.sqrt(np.maximum(disc, 1e-4 * u_oc * u_oc)))
    disc = ca.fmax(disc, 1e-4 * u_oc * u_oc)
    return 2.0 * power_w / (u_oc + ca.sqrt(disc))


def irreversible_heat_w(current, r_ohm):
    """Q_1 = I^2 R(SOC) (eq. 45-46)."""
    return current * current * r_ohm


def reversible_heat_w(car: Car, current, t_batt_k, dudt):
    """Q_2 = s I T_b dU_oc/dT (eq. 46; I > 0 discharging, T_b in K), s = ``battery.reversible_heat_sign``.

    s = -1 is eq. 46 as printed (Q_2 = -I T_b dU/dT); s = +1 is the sign the paper's results were computed
    with (ERRATA.md row 46): Table 6's peak propulsion heats at SOC 50 %, where dU/dT > 0, need a
    reversible part that adds heat while propelling (docs/decisions.md, "Reversible heat sign")."""
    return car.battery.reversible_heat_sign * current * t_batt_k * dudt


def cooling_coefficient_wk(car: Car, speed_ms, cooling_scale=None):
    """h_comb(V) A_b, W/K (eq. 47-50): A_b [h_nat + h_rad + C (f V)^0.8] times the cooling scale.

    The speed is floored smoothly near zero so the derivative of V^0.8 stays finite at rest.
    """
    if _on_numpy(speed_ms):
        # CasADi's arithmetic on the numbers (numpy's vectorised power differs from it in the last bit).
        value = cooling_coefficient_wk(car, ca.DM(np.asarray(speed_ms, dtype=float)), cooling_scale)
        return np.asarray(value).reshape(np.shape(speed_ms))
    c = car.cooling
    scale = c.cooling_scale if cooling_scale is None else cooling_scale
    speed = ca.sqrt(speed_ms * speed_ms + 0.01)
    return scale * c.battery_area_m2 * (c.h_natural_wm2k + c.h_radiation_wm2k
                                        + c.forced_coeff * (c.air_fraction * speed) ** 0.8)


def cooling_heat_w(car: Car, speed_ms, t_batt_k, t_ambient_k, cooling_scale=None):
    """Q_ht = h_comb(V) A_b (T_b - T_amb): convection and linearised radiation (eq. 47-50)."""
    return cooling_heat_from_coefficient_w(cooling_coefficient_wk(car, speed_ms, cooling_scale), t_batt_k,
                                           t_ambient_k)


def cooling_heat_from_coefficient_w(cooling_wk, t_batt_k, t_ambient_k):
    """Q_ht = h_comb A_b (T_b - T_amb) for a coefficient h_comb A_b already evaluated (W/K), eq. 50."""
    return cooling_wk * (t_batt_k - t_ambient_k)


def thermal_mass_jk(car: Car) -> float:
    """m_b C_b + m_c C_c: battery cells plus coolant (eq. 43 with sec. 2.3's coolant), J/K."""
    b = car.battery
    return b.battery_mass_kg * b.battery_cp_jkgk + b.coolant_mass_kg * b.coolant_cp_jkgk


def temperature_rate(car: Car, q_irr, q_rev, q_cool):
    """dT_b/dt = (Q_1 + Q_2 - Q_ht) / (m_b C_b + m_c C_c) (eq. 43, 50), K/s."""
    return (q_irr + q_rev - q_cool) / thermal_mass_jk(car)


def pack_capacity_ah(car: Car) -> float:
    return car.battery.cells_parallel * car.battery.cell_capacity_ah


def soc_rate(car: Car, current):
    """dSOC/dt = -I / (3600 Q), Q the pack capacity in Ah (coulomb counting), 1/s."""
    return -current / (3600.0 * pack_capacity_ah(car))


def pack_energy_kwh(car: Car, soc_from: float, soc_to: float) -> float:
    """Open-circuit energy between two SOCs, integral of U_oc dQ, kWh (for plausibility checks)."""
    table = car.battery_table
    grid = np.linspace(soc_from, soc_to, 201)
    ocv = np.interp(grid, table["soc"], table["ocv_v"])
    # trapezoidal rule written out: np.trapezoid needs numpy >= 2.0, the project allows 1.24
    integral = float(np.sum(0.5 * (ocv[1:] + ocv[:-1]) * np.diff(grid)))
    return integral * pack_capacity_ah(car) / 1000.0
