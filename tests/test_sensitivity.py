"""Lap-time sensitivities from the NLP multipliers (envelope theorem) against finite differences.

test_circuit at 30 intervals, a lap under a binding energy cap and a binding temperature cap (so every
parameter moves the lap time), the driveline efficiency at 0.97 (so a central difference exists).  The
regeneration and battery-shape parameters (regen share, brake bias, entropic scale, low-SOC resistance
factor, the paddle's torque share) are checked the same way on a second lap, from SOC 20 % with the regen share
at 0.8 and the paddle held to 0.6 of the motor's torque, where they act: the brake pedal is used under the
energy cap, the paddle reaches its limit, dU/dT is not zero and the low-SOC weight is 0.9.  The NLP is
built once for the module; every finite-difference lap is a warm re-solve with one parameter moved by
+/- a fifth of its typical change, and nothing is rebuilt or compiled on the way.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp import codegen
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.ipopt import SolverOptions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem
from fe_strategy.ocp.sensitivity import SENSITIVITIES
from fe_strategy.strategy.energy_curve import fit_energy_curve

pytestmark = pytest.mark.slow

# What the issue asks of the envelope result: within 5 % of the finite difference, or 2 ms of lap time
# over a typical change of the parameter, whichever is larger.
REL_TOL = 0.05
ABS_TOL_S = 0.002
FD_STEP_OF_TYPICAL = 0.2
BASE = dict(power_mode="race", energy_cap_kwh=0.5, delta_t_cap_k=0.45, driveline_efficiency=0.97)
# The second lap: the regen share below its bound of 1 (a central difference), from below mid SOC.
REGEN_BASE = dict(BASE, regen_share=0.8, soc0=0.2, paddle_torque_share=0.6)
# The parameters checked on the second lap.  Each must act there, or its check would pass on nothing: it moves
# the lap by at least ACTING_MIN_S over a typical change (far above the warm re-solves' noise, which leaves
# the other parameters within microseconds of their envelope values), and its envelope value agrees with the
# central difference within REL_TOL without the 2 ms floor.  The brake bias acts weakly (about 0.7 ms per
# 2 %): the regen paddle sets the rear braking apart from the pedal.
ON_REGEN_LAP = ("regen_share", "brake_bias_front", "entropic_scale", "low_soc_resistance_factor", "paddle_torque_share")
ACTING_MIN_S = 2e-4


@pytest.fixture(scope="module")
def solved():
    car = load_car("gen2")
    problem = LapProblem(load_track("test_circuit"), car, Mesh(intervals=30),
                         options=SolverOptions(cold_starts=("racing_line",)))
    base = LapConditions(**BASE).resolve(car)
    lap = problem.solve(base)
    assert lap.stats.status == "optimal"
    # Both caps bind, so their multipliers and every parameter's effect are in play.
    assert lap.energy_kwh == pytest.approx(0.5, abs=1e-4) and lap.delta_t_k == pytest.approx(0.45, abs=1e-4)
    warm = problem.solve(base, warm_start=lap)       # builds the warm NLP once, before the counts
    regen_base = LapConditions(**REGEN_BASE).resolve(car)
    regen_lap = problem.solve(regen_base, warm_start=lap)
    assert regen_lap.stats.status == "optimal"
    assert regen_lap.energy_kwh == pytest.approx(0.5, abs=1e-4) and regen_lap.delta_t_k == pytest.approx(0.45, abs=1e-4)
    return problem, base, lap, warm, problem.builds, len(codegen.COMPILED), regen_base, regen_lap


@pytest.mark.parametrize("sens", SENSITIVITIES, ids=[s.name for s in SENSITIVITIES])
def test_envelope_sensitivity_matches_central_differences_of_warm_resolves(solved, sens):
    problem, base, lap, _, builds, compiled, regen_base, regen_lap = solved
    if sens.name in ON_REGEN_LAP:
        base, lap = regen_base, regen_lap
    value = getattr(base, sens.name)
    step = FD_STEP_OF_TYPICAL * sens.typical_change
    laps = []
    for sign in (1.0, -1.0):
        moved = problem.solve(dataclasses.replace(base, **{sens.name: value + sign * step}), warm_start=lap,
                              any_power_limit=True)
        assert moved.stats.status == "optimal"
        laps.append(moved.lap_time_s)
    fd = (laps[0] - laps[1]) / (2.0 * step)
    envelope = lap.sensitivity[sens.name]
    effect_gap_s = abs(envelope - fd) * sens.typical_change
    assert effect_gap_s <= max(REL_TOL * abs(fd) * sens.typical_change, ABS_TOL_S), (sens.name, envelope, fd)
    # A changed parameter value re-solves the same NLP: nothing built, nothing compiled.
    assert problem.builds == builds and len(codegen.COMPILED) == compiled
    if sens.name in ON_REGEN_LAP:
        assert abs(fd) * sens.typical_change >= ACTING_MIN_S, (sens.name, fd)
        assert effect_gap_s <= REL_TOL * abs(fd) * sens.typical_change, (sens.name, envelope, fd)


def test_every_parameter_moves_the_lap_the_physical_way(solved):
    """Signs a race engineer expects: mass, drag and rolling resistance cost time; grip, downforce, width,
    efficiency, power, energy and a looser temperature cap gain it; more resistance costs, more cooling
    gains (under a binding temperature cap)."""
    s = solved[2].sensitivity
    assert s["mass_kg"] > 0 and s["drag_area_m2"] > 0 and s["rolling_resistance"] > 0 and s["resistance_scale"] > 0
    assert max(s["mu_scale"], s["lift_area_m2"], s["width_offset_m"], s["driveline_efficiency"],
               s["power_limit_kw"], s["energy_cap_kwh"], s["delta_t_cap_k"], s["cooling_scale"]) < 0


def test_regeneration_and_battery_shape_move_the_lap_the_physical_way(solved):
    """On the second lap (binding energy and temperature caps, from SOC 20 %): more regeneration gains time;
    more resistance below mid SOC costs it; dU/dT < 0 at SOC 20 %, so with the printed sign (gen2's) the
    reversible heat adds heat while propelling and a larger entropic scale costs time."""
    s = solved[-1].sensitivity
    assert s["regen_share"] < 0 and s["low_soc_resistance_factor"] > 0 and s["entropic_scale"] > 0
    assert s["paddle_torque_share"] < 0   # a stronger paddle harvests more: a looser limit gains time


def test_energy_cap_sensitivity_is_the_slope_of_the_fitted_energy_curve(solved):
    """An energy sweep (warm chain, temperature cap off), its quartic fit (eq. 54a), and the envelope slope
    at the interior caps: within 10 % of the fitted curve's slope."""
    problem, base, lap, *_ = solved
    caps = np.linspace(0.40, 0.60, 6)
    sweep = []
    start = lap
    for cap in caps:
        start = problem.solve(dataclasses.replace(base, energy_cap_kwh=float(cap), delta_t_cap_k=None),
                              warm_start=start)
        assert start.stats.status == "optimal"
        sweep.append(start)
    fit = fit_energy_curve(caps, [s.energy_kwh for s in sweep], [s.lap_time_s for s in sweep], monotone=False)
    slope = np.polyder(np.asarray(fit.curve.coefficients))
    for cap, sol in zip(caps[1:-1], sweep[1:-1], strict=True):
        fitted = float(np.polyval(slope, cap))
        assert sol.sensitivity["energy_cap_kwh"] == pytest.approx(fitted, rel=0.10), cap
