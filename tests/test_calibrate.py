"""`fe-strategy calibrate` with an analytic fake lap: recovery, identifiability, bad input, failures, held-out.

``AnalyticLap`` has LapProblem's constructor and ``solve``; its lap time, energy and temperature rise are
known smooth functions of the case conditions (mass, friction scale, aero areas, width offset, ...), and it
gives the lap-time sensitivity as the solver does (here by central differences of its own formula).  So
synthetic observations made with known parameters must be recovered, and the pair ``lift_area_m2`` and
``width_offset_m``, which enter its lap time and energy only through their sum, cannot be told apart.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import assert_one_line_exit_2

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.solution import LapSolution, SolveStats
from fe_strategy.study import store
from fe_strategy.study.calibration import evaluate, load_calibration, read_record, resolve_calibration, run_calibration
from fe_strategy.study.calibration.fit import CalibrationReporter
from fe_strategy.study.calibration.held_out import held_out_path

# Exact synthetic data are fitted to this relative accuracy (the fit's own tolerance is far tighter).
RECOVERY_REL = 1e-5
SENSITIVITY_NAMES = ("mass_kg", "mu_scale", "lift_area_m2", "drag_area_m2", "width_offset_m", "rolling_resistance",
                     "driveline_efficiency", "resistance_scale", "cooling_scale", "regen_share", "brake_bias_front",
                     "entropic_scale", "low_soc_resistance_factor")


def analytic_figures(c: LapConditions) -> tuple[float, float, float]:
    """(lap time s, energy kWh, temperature rise K) of resolved conditions: smooth, with known dependences."""
    power = c.power_limit_kw / 200.0
    mass = c.mass_kg / 900.0
    grip = c.mu_scale * (1.0 + 0.04 * (c.lift_area_m2 + c.width_offset_m))   # the pair only through its sum
    # Mass and drag act differently at each power limit, so laps at two limits can tell them apart.
    # The NLP takes the product of the resistance scale and factor (LapConditions.params); a little of the
    # pack's resistance reaches the lap (a thermally capped lap slows with it).
    resistance = c.resistance_scale * getattr(c, "resistance_factor", 1.0)
    lap_s = (60.0 * mass ** (0.2 + 0.2 * power) * grip**-0.5 * power**-0.25
             * (1.0 + 0.08 * (c.drag_area_m2 - 0.9) * power) + 200.0 * (c.rolling_resistance - 0.01)
             + 0.3 * (resistance - 1.0))
    energy_kwh = (1.4 * mass**0.7 * power**0.6 * (1.0 + 0.3 * (c.drag_area_m2 - 0.9) * power**2)
                  / c.driveline_efficiency)
    delta_t_k = 1.5 * resistance * energy_kwh**2 / math.sqrt(c.cooling_scale)
    return lap_s, energy_kwh, delta_t_k


def analytic_flows(c: LapConditions) -> tuple[float, float]:
    """(RESS energy propelling, regenerated), kWh, of resolved conditions: the net energy of ``analytic_figures``
    plus a regeneration that grows with the regen share, with the rear brake share the more the higher the power
    (so laps at two power limits tell the two shares apart), and falls with drag."""
    energy_kwh = analytic_figures(c)[1]
    power = c.power_limit_kw / 200.0
    regen_kwh = 0.5 * c.regen_share * (1.0 + 0.8 * (0.6 - c.brake_bias_front) * power**2) * (c.mass_kg / 900.0) / (
        1.0 + 0.5 * (c.drag_area_m2 - 0.9))
    return energy_kwh + regen_kwh, regen_kwh


def synthetic_solution(track, c: LapConditions, status: str = "optimal") -> LapSolution:
    """A LapSolution of ``analytic_figures`` and ``analytic_flows`` (resolved conditions): t(s), energy,
    temperature, and constant propelling and regenerating RESS powers (their lap integrals are the flows)."""
    lap_s, energy_kwh, delta_t_k = analytic_figures(c)
    propel_kwh, regen_kwh = analytic_flows(c)
    s = np.linspace(0.0, float(track.length_m), 41)
    frac = s / s[-1]
    ones = np.ones_like(s)
    channels = {"s": s, "t": lap_s * (frac + 0.02 * np.sin(2 * np.pi * frac)), "energy_j": energy_kwh * 3.6e6 * frac,
                "t_batt_c": c.t_batt0_c + delta_t_k * frac, "sf": ones * lap_s / s[-1],
                "power_drive_ress": ones * propel_kwh * 3.6e6 / lap_s,
                "power_regen_ress": ones * regen_kwh * 3.6e6 / lap_s}
    stats = SolveStats(status=status, ipopt_status="Solve_Succeeded" if status == "optimal" else "Failed",
                       message="synthetic", iterations=1, solve_time_s=0.0, time_in_functions_s=0.0,
                       time_in_solver_s=0.0, n_variables=1, n_constraints=1)
    return LapSolution(stats=stats, channels=channels, conditions=dataclasses.asdict(c),
                       quadrature_weights_m=np.diff(s))


class AnalyticLap:
    """LapProblem's interface around ``analytic_figures``.  Class-level log: ``solves`` (one (conditions, the
    warm start's conditions or None) per solve), ``builds``; ``fail_when(conditions)`` -> True fails a solve."""

    solves: list = []
    builds = 0
    fail_when = None

    def __init__(self, track, car, mesh=None, phases=None, options=None):
        self.track, self.car = track, car
        type(self).builds += 1

    def solve(self, conditions, warm_start=None, **kw):
        cls = type(self)
        c = conditions.resolve(self.car)
        cls.solves.append((c, None if warm_start is None else warm_start.conditions))
        if cls.fail_when is not None and cls.fail_when(c):
            return synthetic_solution(self.track, c, "failed")
        sol = synthetic_solution(self.track, c)
        sol.sensitivity = {name: self._slope(c, name) for name in SENSITIVITY_NAMES}
        # The real NLP's parameter is the product of the resistance scale and factor: its sensitivity is per
        # unit of that product.
        sol.sensitivity["resistance_scale"] /= c.resistance_factor
        return sol

    @staticmethod
    def _slope(c: LapConditions, name: str) -> float:
        h = 1e-6 * max(abs(getattr(c, name)), 1.0)
        # A plain namespace: a central difference may step past a condition's range (efficiency 1).
        up, down = (analytic_figures(SimpleNamespace(**{**dataclasses.asdict(c), name: getattr(c, name) + d}))[0]
                    for d in (h, -h))
        return (up - down) / (2 * h)


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(AnalyticLap, "solves", [])
    monkeypatch.setattr(AnalyticLap, "builds", 0)
    monkeypatch.setattr(AnalyticLap, "fail_when", None)
    monkeypatch.setattr(evaluate, "PROBLEM_FACTORY", AnalyticLap)
    return AnalyticLap


TRUTH = {"mass_kg": 950.0, "mu_scale": 1.05, "drag_area_m2": 1.0, "resistance_scale": 1.2}


def synthetic(**fields) -> LapSolution:
    """The fake's lap of this case (outside any calibration: nothing is logged)."""
    car = load_car("gen2")
    return synthetic_solution(load_track("test_circuit"), LapConditions(**fields).resolve(car))


def observed(quantity: str, power_mode: str | None = None, sector=None, **values) -> float:
    """What the fake gives for this case with these parameter values (the synthetic observation)."""
    sol = synthetic(power_mode=power_mode, **values)
    if sector is not None:
        s, t = sol["s"], sol["t"]
        return float(np.interp(sector[1], s, t) - np.interp(sector[0], s, t))
    return float(getattr(sol, quantity))


def free_table(name, low, high, **extra) -> str:
    lines = ["[[free]]", f'name = "{name}"', f"low = {low!r}", f"high = {high!r}"]
    lines += [f"{k} = {v!r}" for k, v in extra.items()]
    return "\n".join(lines) + "\n"


def observation(obs_id, quantity, value, sd, table="observations", **fields) -> str:
    lines = [f"[[{table}]]", f'id = "{obs_id}"', f'quantity = "{quantity}"', f"value = {value!r}", f"sd = {sd!r}"]
    for k, v in fields.items():
        lines.append(f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"')
    return "\n".join(lines) + "\n"


HEAD = 'track = "test_circuit"\ncar = "gen2"\n[mesh]\nintervals = 10\n'


@pytest.fixture
def write_cal(tmp_path):
    def write(body: str, name: str = "cal", top: str = "") -> object:
        path = tmp_path / f"{name}.toml"
        path.write_text(f'name = "{name}"\n' + top + HEAD + body)
        return path
    return write


SECTOR = [300.0, 900.0]


LOW_KW, HIGH_KW = 120.0, 250.0   # two power limits far enough apart to tell mass from drag


def recovery_body(held_out: str = "") -> str:
    free = (free_table("mass_kg", 850.0, 1050.0) + free_table("mu_scale", 0.8, 1.2)
            + free_table("drag_area_m2", 0.6, 1.4) + free_table("resistance_scale", 0.5, 2.0))
    low, high = {"power_limit_kw": LOW_KW}, {"power_limit_kw": HIGH_KW}
    obs = (observation("lap_low", "lap_time_s", observed("lap_time_s", **low, **TRUTH), 0.01, **low)
           + observation("lap_high", "lap_time_s", observed("lap_time_s", **high, **TRUTH), 0.01, **high)
           + observation("energy_low", "energy_kwh", observed("energy_kwh", **low, **TRUTH), 0.0002, **low)
           + observation("energy_high", "energy_kwh", observed("energy_kwh", **high, **TRUTH), 0.0002, **high)
           + observation("heat_low", "delta_t_k", observed("delta_t_k", **low, **TRUTH), 0.05, **low)
           + observation("sector_high", "sector_time_s", observed("", sector=SECTOR, **high, **TRUTH), 0.01,
                         sector=SECTOR, **high))
    return free + obs + held_out


def test_recovers_known_parameters_within_their_standard_errors(fake, write_cal, tmp_path):
    result = run_calibration(write_cal(recovery_body()), tmp_path / "out" / "cal.h5")
    for name, truth in TRUTH.items():
        p = result.parameter(name)
        assert abs(p.value - truth) <= RECOVERY_REL * abs(truth), (name, p.value, truth)
        assert abs(p.value - truth) <= p.se, (name, p.value, truth, p.se)
        assert 0 < p.se < math.inf and p.identifiable, (name, p.verdict)
    assert all(abs(r.residual_sd) < 1e-3 for r in result.fitted)
    # Two laps (race, qualifying): every solve after a lap's first starts from that lap's own last solution.
    first: dict[float, bool] = {}
    for conditions, start in fake.solves:
        if conditions.power_limit_kw in first:
            assert start is not None and start["power_limit_kw"] == conditions.power_limit_kw
        first[conditions.power_limit_kw] = True
    assert fake.builds == 1   # one car, one problem, re-solved
    assert result.solves == len(fake.solves)


def test_lap_times_use_the_sensitivities_and_no_extra_solve(fake, write_cal, tmp_path):
    truth = {"mass_kg": 950.0, "drag_area_m2": 1.0}
    body = (free_table("mass_kg", 850.0, 1050.0) + free_table("drag_area_m2", 0.6, 1.4)
            + observation("low", "lap_time_s", observed("lap_time_s", power_limit_kw=LOW_KW, **truth), 0.01,
                          power_limit_kw=LOW_KW)
            + observation("high", "lap_time_s", observed("lap_time_s", power_limit_kw=HIGH_KW, **truth), 0.01,
                          power_limit_kw=HIGH_KW))
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    record = read_record(tmp_path / "cal.h5")
    assert not any(kind.startswith("fd:") for kind in record["kind"])
    assert result.solves == 2 * result.evaluations == len(fake.solves)
    for name, value in truth.items():
        assert result.parameter(name).value == pytest.approx(value, rel=RECOVERY_REL)


def test_a_pair_entering_only_through_its_sum_is_not_identifiable(fake, write_cal, tmp_path):
    truth = {"mass_kg": 950.0, "lift_area_m2": 2.0, "width_offset_m": -0.3}
    body = (free_table("mass_kg", 850.0, 1050.0) + free_table("lift_area_m2", 1.0, 3.0)
            + free_table("width_offset_m", -1.0, 1.0)
            + observation("race", "lap_time_s", observed("lap_time_s", "race", **truth), 0.01, power_mode="race")
            + observation("quali", "lap_time_s", observed("lap_time_s", "qualifying", **truth), 0.01,
                          power_mode="qualifying")
            + observation("energy", "energy_kwh", observed("energy_kwh", "race", **truth), 0.002, power_mode="race"))
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    lift, width, mass = (result.parameter(n) for n in ("lift_area_m2", "width_offset_m", "mass_kg"))
    assert not lift.identifiable and "width_offset_m" in lift.verdict
    assert not width.identifiable and "lift_area_m2" in width.verdict
    i, j = result.names.index("lift_area_m2"), result.names.index("width_offset_m")
    assert abs(result.correlation[i][j]) > 0.95
    assert mass.identifiable and mass.value == pytest.approx(950.0, rel=RECOVERY_REL)
    # The sum is what the laps pin down.
    assert lift.value + width.value == pytest.approx(truth["lift_area_m2"] + truth["width_offset_m"], rel=1e-4)


def test_a_prior_the_observations_do_not_improve_on_is_reported(fake, write_cal, tmp_path):
    body = (free_table("mass_kg", 850.0, 1050.0) + free_table("rolling_resistance", 0.0, 0.05, prior_sd=0.002)
            + observation("race", "lap_time_s", observed("lap_time_s", "race", mass_kg=950.0), 0.01,
                          power_mode="race"))
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    crr = result.parameter("rolling_resistance")
    assert not crr.identifiable and "prior" in crr.verdict
    assert crr.se <= crr.prior_sd


def test_a_parameter_pushed_to_its_bound_is_a_finding(fake, write_cal, tmp_path):
    body = (free_table("mass_kg", 850.0, 920.0)
            + observation("race", "lap_time_s", observed("lap_time_s", "race", mass_kg=950.0), 0.01,
                          power_mode="race"))
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    mass = result.parameter("mass_kg")
    assert mass.bound == "high" and mass.value == pytest.approx(920.0) and not mass.identifiable
    assert "pushed to its high bound" in mass.verdict


def test_held_out_observations_are_reported_and_never_fitted(fake, write_cal, tmp_path):
    without = run_calibration(write_cal(recovery_body(), "a"), tmp_path / "a.h5")
    solves_without = len(fake.solves)
    fake.solves.clear()
    held = observation("lap_attack", "lap_time_s", 70.0, 0.01, table="held_out", power_mode="attack", soc0=0.8)
    held += observation("energy_race_held", "energy_kwh", 1.5, 0.01, table="held_out", power_mode="race",
                        t_ambient_c=30.0)
    held += observation("heat_high", "delta_t_k", 3.0, 0.1, table="held_out", power_limit_kw=HIGH_KW)
    with_held = run_calibration(write_cal(recovery_body(held), "b"), tmp_path / "b.h5")
    assert with_held.values == without.values                       # identical, bit for bit
    assert [r.model for r in with_held.fitted] == [r.model for r in without.fitted]
    assert len(fake.solves) == solves_without + 2                   # the two held-out laps, once each
    attack = load_car("gen2").power_limit_kw("attack")
    solved_attack = [i for i, (c, _) in enumerate(fake.solves) if c.power_limit_kw == attack and c.soc0 == 0.8]
    assert solved_attack and min(solved_attack) >= len(fake.solves) - 2   # solved after the fit only
    ids = {r.id: r for r in with_held.held_out}
    assert set(ids) == {"lap_attack", "energy_race_held", "heat_high"}
    model = synthetic(power_mode="attack", soc0=0.8, **with_held.values)
    assert ids["lap_attack"].model == pytest.approx(model.lap_time_s, rel=1e-12)
    assert ids["lap_attack"].residual_sd == pytest.approx((model.lap_time_s - 70.0) / 0.01)
    assert ids["heat_high"].case_id == "lap_high"   # shares a fitted lap: no extra solve


def test_a_resistance_factor_scales_the_fitted_resistance(fake, write_cal, tmp_path):
    """An observation at R + 20 % (resistance_factor 1.2) is a lap at 1.2 times the fitted scale: the fit
    recovers the scale from laps and rises at factors 1 and 1.2, its lap-time Jacobian through the factor."""
    truth = 1.1
    body = free_table("resistance_scale", 0.5, 2.0, start=0.8)
    for factor in (1.0, 1.2):
        fields = {"power_mode": "race", "resistance_factor": factor}
        body += observation(f"lap_f{factor}", "lap_time_s", observed("lap_time_s", **fields,
                            resistance_scale=truth), 0.01, **fields)
        hot = {**fields, "t_ambient_c": 30.0}   # a lap of its own: the lap-time cases use the sensitivity
        body += observation(f"dt_f{factor}", "delta_t_k", observed("delta_t_k", **hot, resistance_scale=truth),
                            0.01, **hot)
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    assert result.parameter("resistance_scale").value == pytest.approx(truth, rel=RECOVERY_REL)
    # Its standard error is that of the Jacobian with every row through the factor: the lap-time rows (from
    # the sensitivity, per unit of the NLP's product) and the rises (finite differences) alike.
    rows = []
    for factor in (1.0, 1.2):
        c = LapConditions(power_mode="race", resistance_factor=factor, resistance_scale=truth,
                          t_ambient_c=30.0).resolve(load_car("gen2"))
        rise = [analytic_figures(dataclasses.replace(c, resistance_scale=truth + d))[2] for d in (1e-6, -1e-6)]
        rows += [0.3 * factor / 0.01, (rise[0] - rise[1]) / 2e-6 / 0.01]
    expected_se = 1.0 / math.sqrt(sum(r * r for r in rows))
    assert result.parameter("resistance_scale").se == pytest.approx(expected_se, rel=1e-3)


def test_held_out_cases_are_solved_as_a_study_chained_among_themselves(fake, write_cal, tmp_path):
    """The held-out laps go through the study runner: stored in their own results file, warm-started along a
    chain of held-out neighbours (never one warm step from a fitted lap), at the fitted values."""
    held = "".join(observation(f"race_e{cap}", "lap_time_s", 70.0, 0.01, table="held_out", power_mode="race",
                               energy_cap_kwh=cap, soc0=0.6) for cap in (1.5, 1.4, 1.3))
    result = run_calibration(write_cal(recovery_body(held)), tmp_path / "cal.h5")
    path = held_out_path(tmp_path / "cal.h5")
    stored = {s.case_id: s for s in store.read_summaries(path)}
    assert set(stored) == {"race_e1.5", "race_e1.4", "race_e1.3"} and all(s.ok for s in stored.values())
    # One cold start, then each held-out case warm from another held-out case.
    starts = sorted(s.warm_start_from for s in stored.values())
    assert starts[0] == "" and set(starts[1:]) <= set(stored)
    fitted_limits = {LOW_KW, HIGH_KW}
    for conditions, start in fake.solves:
        if conditions.soc0 == 0.6 and start is not None:
            assert start["power_limit_kw"] not in fitted_limits and start["soc0"] == 0.6
    for r in result.held_out:     # the model values are the stored laps', at the fitted values
        assert r.model == pytest.approx(stored[r.case_id].lap_time_s, rel=1e-12)
        sol = synthetic(power_mode="race", energy_cap_kwh=float(r.case_id.split("_e")[1]), soc0=0.6, **result.values)
        assert r.model == pytest.approx(sol.lap_time_s, rel=1e-9)


def test_cli_writes_record_report_car_and_track(fake, cli, write_cal, tmp_path):
    truth = {"mass_kg": 950.0, "width_offset_m": -0.5}
    body = (free_table("mass_kg", 850.0, 1050.0) + free_table("width_offset_m", -1.5, 1.0)
            + observation("race", "lap_time_s", observed("lap_time_s", "race", **truth), 0.01, power_mode="race",
                          source="synthetic race lap")
            + observation("energy", "energy_kwh", observed("energy_kwh", "race", **truth), 0.002, power_mode="race")
            + observation("quali", "lap_time_s", observed("lap_time_s", "qualifying", **truth), 0.01,
                          power_mode="qualifying"))
    out = tmp_path / "res" / "cal.h5"
    code, stdout, stderr = cli("calibrate", write_cal(body), "--out", out)
    assert code == 0, stderr
    assert "iteration 1: cost" in stderr and "solves" in stderr
    record = read_record(out)
    assert record["result"]["parameters"][0]["name"] == "mass_kg"
    assert record["values"].shape[1] == 2 and len(record["kind"]) == len(record["cost"])
    fitted = [p["value"] for p in record["result"]["parameters"]]
    at_fit = [i for i, k in enumerate(record["kind"]) if k == "point" and list(record["values"][i]) == fitted]
    assert at_fit and list(record["model"][at_fit[0]]) == [r["model"] for r in record["result"]["fitted"]]
    assert record["observations"] == ["race", "energy", "quali"]
    report = (tmp_path / "res" / "cal.md").read_text()
    assert "## Fitted values" in report and "mass_kg" in report and "synthetic race lap" in report
    car = load_car(tmp_path / "res" / "cal-car.toml")
    assert car.body.mass_kg == pytest.approx(950.0, rel=RECOVERY_REL)
    assert car.body.sources["mass_kg"] == "C: fitted by cal.toml on race, energy, quali"
    assert car.body.car_width_m == load_car("gen2").body.car_width_m   # the rest is gen2's
    track = load_track(tmp_path / "res" / "cal-track.toml")
    base = load_track("test_circuit")
    s = np.linspace(0.0, base.length_m, 50, endpoint=False)
    assert np.allclose(track.w_left(s) - base.w_left(s), -0.5, atol=1e-4)
    assert np.allclose(track.w_right(s) - base.w_right(s), -0.5, atol=1e-4)


def test_energy_flows_are_fitted_by_finite_differences(fake, write_cal, tmp_path):
    """RESS propelling and regenerated energy per lap (Table 7's quantities) as observations: the new free
    parameters regen_share and brake_bias_front are recovered from them through finite-difference columns."""
    truth = {"regen_share": 0.8, "brake_bias_front": 0.55, "drag_area_m2": 1.0}
    low, high = {"power_limit_kw": LOW_KW}, {"power_limit_kw": HIGH_KW}
    body = (free_table("regen_share", 0.0, 1.0, start=1.0) + free_table("brake_bias_front", 0.3, 1.0)
            + free_table("drag_area_m2", 0.6, 1.4)
            + observation("lap_low", "lap_time_s", observed("lap_time_s", **low, **truth), 0.01, **low)
            + observation("lap_high", "lap_time_s", observed("lap_time_s", **high, **truth), 0.01, **high)
            + observation("propel_low", "propel_kwh", observed("propel_kwh", **low, **truth), 0.001, **low)
            + observation("regen_low", "regen_kwh", observed("regen_kwh", **low, **truth), 0.001, **low)
            + observation("propel_high", "propel_kwh", observed("propel_kwh", **high, **truth), 0.001, **high)
            + observation("regen_high", "regen_kwh", observed("regen_kwh", **high, **truth), 0.001, **high))
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    for name, value in truth.items():
        p = result.parameter(name)
        assert p.value == pytest.approx(value, rel=RECOVERY_REL), (name, p.value)
        assert p.identifiable, (name, p.verdict)
    units = {r.id: r.unit for r in result.fitted}
    assert units["propel_low"] == units["regen_low"] == "kWh"
    record = read_record(tmp_path / "cal.h5")
    assert {"fd:regen_share", "fd:brake_bias_front", "fd:drag_area_m2"} <= set(record["kind"])
    assert "propel_kwh" in record and "regen_kwh" in record            # each lap's flows, every evaluation
    at_fit = synthetic(**low, **result.values)
    assert at_fit.propel_kwh == pytest.approx(observed("propel_kwh", **low, **truth), rel=1e-6)
    assert at_fit.regen_kwh == pytest.approx(observed("regen_kwh", **low, **truth), rel=1e-6)
    assert at_fit.propel_kwh - at_fit.regen_kwh == pytest.approx(at_fit.energy_kwh, rel=1e-12)


def test_workers_give_the_same_fit(fake, write_cal, tmp_path):
    serial = run_calibration(write_cal(recovery_body(), "s"), tmp_path / "s.h5")
    parallel = run_calibration(write_cal(recovery_body(), "p"), tmp_path / "p.h5", workers=2)
    assert parallel.workers == 2
    assert parallel.values == serial.values and parallel.solves == serial.solves


def test_a_failed_solve_stops_with_exit_1_and_keeps_the_record(fake, cli, write_cal, tmp_path):
    fake.fail_when = staticmethod(lambda c: c.mass_kg > 930.0)
    body = (free_table("mass_kg", 850.0, 1050.0)
            + observation("race", "lap_time_s", observed("lap_time_s", "race", mass_kg=950.0), 0.01,
                          power_mode="race"))
    out = tmp_path / "cal.h5"
    code, _, stderr = cli("calibrate", write_cal(body), "--out", out)
    assert code == 1
    assert "case race failed" in stderr and str(out) in stderr
    record = read_record(out)
    assert record["result"] is None
    assert record["status"][-1] == ["failed"] and record["status"][0] == ["optimal"]
    assert len(record["kind"]) >= 2
    assert not (tmp_path / "cal-car.toml").exists()


def test_a_fit_cut_short_by_max_evaluations_says_so(fake, write_cal, tmp_path):
    result = run_calibration(write_cal(recovery_body(), top="max_evaluations = 1\n"), tmp_path / "cal.h5")
    assert result.evaluations == 1 and any("before converging" in n for n in result.notes)
    done = run_calibration(write_cal(recovery_body(), "full"), tmp_path / "full.h5")
    assert not any("before converging" in n for n in done.notes)


class _Progress(CalibrationReporter):
    def __init__(self):
        self.lines = []

    def iteration(self, progress):
        self.lines.append(progress)


def test_progress_per_iteration(fake, write_cal, tmp_path):
    reporter = _Progress()
    result = run_calibration(write_cal(recovery_body()), tmp_path / "cal.h5", reporter=reporter)
    assert [p.iteration for p in reporter.lines] == list(range(1, result.iterations + 1))
    assert reporter.lines[0].values["mass_kg"] == pytest.approx(900.0)   # the car's value: the default start
    assert all(b.solves > a.solves for a, b in zip(reporter.lines, reporter.lines[1:], strict=False))
    assert reporter.lines[-1].cost <= reporter.lines[0].cost


# ---------------------------------------------------------------------------------------------------------
# Bad input: one line naming the file and the field, exit 2, nothing solved

GOOD_OBS = observation("race", "lap_time_s", 70.0, 0.01, power_mode="race")
BAD_INPUT = {
    "unknown parameter": (free_table("downforce", 0.0, 1.0) + GOOD_OBS, "free[0].name"),
    "unknown quantity": (free_table("mass_kg", 850.0, 1050.0)
                         + observation("race", "top_speed_kmh", 250.0, 1.0, power_mode="race"),
                         "observations[0] (id 'race'): quantity"),
    "unknown quantity lists the energy flows": (
        free_table("mass_kg", 850.0, 1050.0) + observation("race", "regen_kj", 250.0, 1.0, power_mode="race"),
        "heat_regen_kj, propel_kwh, regen_kwh"),
    "regen share above one": (free_table("regen_share", 0.5, 1.2) + GOOD_OBS,
                              "free[0] (name 'regen_share'): high = 1.2: outside what regen_share allows; allowed: "
                              "a number in [0, 1]"),
    "brake bias at zero": (free_table("brake_bias_front", 0.0, 0.8) + GOOD_OBS,
                           "free[0] (name 'brake_bias_front'): low = 0"),
    "entropic scale above three": (free_table("entropic_scale", 0.0, 4.0) + GOOD_OBS,
                                   "free[0] (name 'entropic_scale'): high = 4"),
    "low-SOC factor below half": (free_table("low_soc_resistance_factor", 0.2, 2.0) + GOOD_OBS,
                                  "free[0] (name 'low_soc_resistance_factor'): low = 0.2"),
    "start outside bounds": (free_table("mass_kg", 850.0, 1050.0, start=1100.0) + GOOD_OBS,
                             "free[0] (name 'mass_kg'): start = 1100"),
    "prior outside bounds": (free_table("mass_kg", 850.0, 1050.0, prior=800.0, prior_sd=10.0) + GOOD_OBS,
                             "free[0] (name 'mass_kg'): prior = 800"),
    "the car's value outside bounds": (free_table("mass_kg", 920.0, 1050.0) + GOOD_OBS,
                                       "free[0] (name 'mass_kg'): start"),
    "fewer observations than free parameters": (free_table("mass_kg", 850.0, 1050.0)
                                                + free_table("mu_scale", 0.8, 1.2) + GOOD_OBS, "observations:"),
    "held-out identical to a fitted one": (
        free_table("mass_kg", 850.0, 1050.0) + GOOD_OBS
        + observation("again", "lap_time_s", 71.0, 0.01, table="held_out", power_mode="race"),
        "held_out[0] (id 'again')"),
    "held-out identical through defaults": (
        free_table("mass_kg", 850.0, 1050.0) + observation("race", "lap_time_s", 70.0, 0.01)
        + observation("again", "lap_time_s", 71.0, 0.01, table="held_out", power_mode="race", soc0=1.0),
        "held_out[0] (id 'again')"),
    "low above high": (free_table("mass_kg", 1050.0, 850.0) + GOOD_OBS, "free[0] (name 'mass_kg'): low"),
    "bound outside what the parameter allows": (free_table("mu_scale", 0.0, 1.2) + GOOD_OBS,
                                                "free[0] (name 'mu_scale'): low = 0"),
    "width offset narrower than the car": (free_table("width_offset_m", -5.0, 1.0) + GOOD_OBS,
                                           "free[0] (name 'width_offset_m'): low"),
    "free parameter set by an observation": (
        free_table("mass_kg", 850.0, 1050.0) + observation("race", "lap_time_s", 70.0, 0.01, mass_kg=900.0),
        "observations[0] (id 'race'): mass_kg"),
    "sector time without a sector": (free_table("mass_kg", 850.0, 1050.0)
                                     + observation("s1", "sector_time_s", 10.0, 0.01),
                                     "observations[0] (id 's1'): sector"),
    "sector beyond the lap": (free_table("mass_kg", 850.0, 1050.0)
                              + observation("s1", "sector_time_s", 10.0, 0.01, sector=[100.0, 99999.0]),
                              "observations[0] (id 's1'): sector"),
    "sd not positive": (free_table("mass_kg", 850.0, 1050.0) + observation("race", "lap_time_s", 70.0, 0.0),
                        "observations[0] (id 'race'): sd"),
    "unknown key": (free_table("mass_kg", 850.0, 1050.0, step=1.0) + GOOD_OBS, "free[0] (name 'mass_kg'): step"),
    "duplicate id": (free_table("mass_kg", 850.0, 1050.0) + GOOD_OBS
                     + observation("race", "energy_kwh", 1.5, 0.01, table="held_out"), "held_out[0].id"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUT))
def test_bad_input_is_one_line_exit_2_and_nothing_solved(case, fake, cli, write_cal, tmp_path):
    body, field = BAD_INPUT[case]
    path = write_cal(body)
    out = tmp_path / "never.h5"
    code, _, stderr = cli("calibrate", path, "--out", out)
    assert_one_line_exit_2(code, stderr, str(path), field)
    assert fake.solves == [] and fake.builds == 0
    assert not out.exists()


def test_a_foreign_output_file_is_left_alone(fake, cli, write_cal, tmp_path):
    out = tmp_path / "notes.h5"
    out.write_text("not a record")
    code, _, stderr = cli("calibrate", write_cal(free_table("mass_kg", 850.0, 1050.0) + GOOD_OBS), "--out", out)
    assert code == 2 and "not an fe-strategy calibration record" in stderr
    assert out.read_text() == "not a record" and fake.solves == []


def test_the_readme_calibration_example_is_a_valid_file(tmp_path):
    from pathlib import Path

    from fe_strategy.study.calibration import load_calibration, resolve_calibration

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Calibration", 1)[1]
    example = section.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "my_laps.toml"
    path.write_text(example)
    cal = resolve_calibration(load_calibration(path), path)
    assert [p.name for p in cal.parameters] == ["mass_kg", "width_offset_m"]
    assert [o.quantity for o in cal.observations] == ["lap_time_s", "sector_time_s"] and len(cal.held_out) == 1


# ---------------------------------------------------------------------------------------------------------
# Track sidecars: [width] offset_m


def _sidecar_with_offset(tmp_path, shipped: str, width_table: str):
    from fe_strategy.data.track import TRACKS_DIR

    text = (TRACKS_DIR / f"{shipped}.toml").read_text()
    head, _, rest = text.partition("\n[width]")
    if rest:  # drop the shipped [width] table (it ends at the next table)
        rest = rest[rest.find("\n[") if "\n[" in rest else len(rest):]
    text = head.replace('data = "', f'data = "{TRACKS_DIR}/') + "\n" + width_table + rest
    text = text.replace('licence_file = "', f'licence_file = "{TRACKS_DIR}/')
    path = tmp_path / f"{shipped}-offset.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("shipped, width_table", [
    ("test_circuit", '[width]\ntotal_m = 10.0\noffset_m = -0.75\nstatus = "calibrated"\nreason = "test"\n'),
    ("berlin_2018", '[width]\noffset_m = -0.75\nstatus = "calibrated"\nreason = "test"\n'),   # the data's widths
    ("marrakesh", '[width]\ntotal_m = 12.0\noffset_m = -0.75\nstatus = "calibrated"\nreason = "test"\n'),
])
def test_a_sidecar_width_offset_moves_both_edges_by_exactly_that(tmp_path, shipped, width_table):
    base = load_track(shipped)
    moved = load_track(_sidecar_with_offset(tmp_path, shipped, width_table))
    s = np.linspace(0.0, base.length_m, 997, endpoint=False)
    assert np.allclose(moved.w_left(s) - base.w_left(s), -0.75, rtol=0, atol=1e-9)
    assert np.allclose(moved.w_right(s) - base.w_right(s), -0.75, rtol=0, atol=1e-9)
    assert np.allclose(moved.curvature(s), base.curvature(s), rtol=0, atol=1e-12)
    assert "offset -0.75 m" in moved.source


@pytest.mark.parametrize("shipped, width_table, field", [
    ("test_circuit", '[width]\ntotal_m = 10.0\noffset_m = "wide"\nstatus = "calibrated"\nreason = "x"\n',
     "width.offset_m"),
    ("test_circuit", '[width]\ntotal_m = 10.0\noffset_m = -6.0\nstatus = "calibrated"\nreason = "x"\n',
     "half-width"),
    ("marrakesh", '[width]\noffset_m = 0.5\nstatus = "calibrated"\nreason = "x"\n', "no track widths"),
])
def test_a_bad_width_offset_is_one_clear_error(tmp_path, shipped, width_table, field):
    from fe_strategy.errors import UserError

    with pytest.raises(UserError, match=field):
        load_track(_sidecar_with_offset(tmp_path, shipped, width_table))


def test_the_offset_sidecar_writer_copies_the_circuit_and_adds_to_its_offset(tmp_path):
    from fe_strategy.data.track import track_sidecar, write_offset_sidecar

    first = write_offset_sidecar(track_sidecar("marrakesh"), tmp_path / "a" / "m1.toml", -0.5, "C: fitted by x on a")
    second = write_offset_sidecar(first, tmp_path / "b" / "m2.toml", 0.2, "C: fitted by y on b")
    base, once, twice = load_track("marrakesh"), load_track(first), load_track(second)
    s = np.linspace(0.0, base.length_m, 500, endpoint=False)
    assert np.allclose(once.w_left(s) - base.w_left(s), -0.5, atol=1e-9)
    assert np.allclose(twice.w_right(s) - base.w_right(s), -0.3, atol=1e-9)
    text = second.read_text()
    assert 'status = "calibrated"' in text and "C: fitted by y on b" in text
    assert "marrakesh_moulay_el_hassan_zaggyai.json" in text
    inside = write_offset_sidecar(track_sidecar("test_circuit"), tmp_path / "c.toml", 0.1, "C: z")
    assert load_track(inside).w_left(0.0) == pytest.approx(5.1, abs=1e-12)


def test_recovers_mass_and_width_with_the_shared_fake_problem(fake_problem, write_cal, tmp_path):
    """The study runner's fake (conftest): a quasi-steady lap whose sensitivities are its own differences."""
    from fe_strategy.ocp.mesh import Mesh

    truth = {"mass_kg": 950.0, "width_offset_m": -0.5}
    car, track = load_car("gen2"), load_track("test_circuit")
    problem = fake_problem(track, car, Mesh(intervals=10))
    laps = {mode: problem.solve(LapConditions(power_mode=mode, **truth)) for mode in ("race", "qualifying")}
    body = (free_table("mass_kg", 850.0, 1050.0) + free_table("width_offset_m", -1.5, 1.0)
            + "".join(observation(m, "lap_time_s", laps[m].lap_time_s, 0.005, power_mode=m) for m in laps)
            + observation("energy", "energy_kwh", laps["race"].energy_kwh, 0.001, power_mode="race"))
    fake_problem.calls.clear()
    result = run_calibration(write_cal(body), tmp_path / "cal.h5")
    for name, value in truth.items():
        p = result.parameter(name)
        assert abs(p.value - value) <= max(p.se, 1e-9), (name, p.value, p.se)
        assert p.se < 0.1 * abs(p.start - value)   # the observations, not the start, set it
    assert result.solves == len(fake_problem.calls)


SHIPPED = sorted((Path(__file__).resolve().parents[1] / "studies" / "calibration").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_calibration_files_resolve(path):
    """Every shipped calibration file is valid against today's cars and circuits, and holds laps out."""
    cal = resolve_calibration(load_calibration(path), path)
    assert cal.observations and cal.held_out
    assert {o.id for o in cal.observations}.isdisjoint(o.id for o in cal.held_out)


def test_paddle_torque_share_is_a_free_parameter_written_into_the_car(write_cal):
    """The paddle's share starts at the car's value and a fit writes it into the car's own field."""
    from fe_strategy.model.parameters import fitted_car

    body = free_table("paddle_torque_share", 0.2, 1.0, prior_sd=0.3)
    body += observation("regen", "regen_kwh", 0.7, 0.03, power_mode="race", energy_cap_kwh=1.6)
    cal = resolve_calibration(load_calibration(write_cal(body)), None)
    assert [(p.name, p.start) for p in cal.parameters] == [("paddle_torque_share", 1.0)]
    assert cal.cases[0].conditions({"paddle_torque_share": 0.4}).paddle_torque_share == 0.4
    written = fitted_car(load_car("gen2"), {"paddle_torque_share": 0.4}, "C: test")
    assert written.driveline.paddle_torque_share == 0.4
    assert written.driveline.sources["paddle_torque_share"] == "C: test"
