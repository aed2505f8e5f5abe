"""`fe-strategy calibrate` with the real solver, once: a mass and a width offset recovered from two laps.

Two observation laps of test_circuit are solved first with a known mass and width offset (at 100 kW, and
at race power under a binding 0.5 kWh energy cap); the calibration then starts away from both and fits them
to those two lap times, with the lap-time Jacobian from the solver's own sensitivities.  It must recover
both within their standard errors, and those must be small against the distance it had to travel.

The two conditions are chosen so that mass and width act differently on them (d t/d m over d t/d w differs
by about a third) and so that, at this coarse mesh, a warm chain of re-solves lands on the same lap as a
cold solve: qualifying power (250 kW) and 60 kW do not (their chains end 0.2-0.4 s away from the cold lap,
a local optimum, docs/correlation.md).

Each observed lap is the faster of a cold solve at the truth and a warm solve there from the lap at the
start values (the study runner's best-lap rule): a single cold start lands in another local optimum on
another floating-point path (measured: the 100 kW lap cold 43.709 s compiled, 43.758 s under CasADi's VM;
warm from the start's lap 43.7087 s in both), and a fit to a lap its own warm chain cannot reach would
recover the wrong mass (972 kg, docs/testing.md, "Spread across environments").  For the same reason the
cold solves run both starts through both stages (`full_stage_starts = 0`, not the default one refined start:
decisions.md "Multi-start cold solves"): with the racing line
alone, the 100 kW lap at the start values landed 0.14 s slow on another floating-point path (43.165 s
against 43.027 s, once the regen share and the brake bias became NLP parameters, 2026-12-18), the fit's
warm chain followed that branch, and it ended at 885 kg.
"""

from __future__ import annotations

from functools import partial

import pytest

from fe_strategy.data.cars import load_car
from fe_strategy.data.track import load_track
from fe_strategy.ocp.conditions import LapConditions
from fe_strategy.ocp.ipopt import SolverOptions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem
from fe_strategy.study.calibration import read_record, run_calibration

pytestmark = pytest.mark.slow

INTERVALS = 30
TRUTH = {"mass_kg": 950.0, "width_offset_m": -0.5}
START = {"mass_kg": 900.0, "width_offset_m": 0.0}
LAP_SD_S = 0.005
CASES = {"p100": {"power_limit_kw": 100.0}, "capped": {"power_mode": "race", "energy_cap_kwh": 0.5}}
# Both cold starts refined: the first solve of each lap is cold, the rest are warm.
OPTIONS = SolverOptions(full_stage_starts=0)


def _toml_fields(fields: dict) -> str:
    return "".join(f'{k} = "{v}"\n' if isinstance(v, str) else f"{k} = {v!r}\n" for k, v in fields.items())


def _best_lap(problem: LapProblem, fields: dict):
    """The faster of a cold lap at the truth and a warm one from the lap at the start values."""
    cold = problem.solve(LapConditions(**fields, **TRUTH))
    at_start = problem.solve(LapConditions(**fields, **START))
    warm = problem.solve(LapConditions(**fields, **TRUTH), warm_start=at_start)
    return min((lap for lap in (cold, warm) if lap.stats.ok), key=lambda lap: lap.lap_time_s, default=cold)


def test_recovers_a_mass_and_a_width_offset_from_two_laps(tmp_path):
    problem = LapProblem(load_track("test_circuit"), load_car("gen2"), Mesh(intervals=INTERVALS), options=OPTIONS)
    laps = {cid: _best_lap(problem, fields) for cid, fields in CASES.items()}
    assert all(lap.stats.ok for lap in laps.values()), {c: lap.stats.message for c, lap in laps.items()}
    observations = "".join(
        f'[[observations]]\nid = "{cid}"\n{_toml_fields(CASES[cid])}quantity = "lap_time_s"\n'
        f"value = {laps[cid].lap_time_s!r}\nsd = {LAP_SD_S}\n" for cid in CASES)
    path = tmp_path / "real.toml"
    path.write_text(
        f'track = "test_circuit"\ncar = "gen2"\nmax_evaluations = 15\n[mesh]\nintervals = {INTERVALS}\n'
        f'[[free]]\nname = "mass_kg"\nlow = 850.0\nhigh = 1000.0\nstart = {START["mass_kg"]}\n'
        f'[[free]]\nname = "width_offset_m"\nlow = -1.5\nhigh = 0.5\nstart = {START["width_offset_m"]}\n'
        + observations)
    result = run_calibration(path, tmp_path / "real.h5", problem_factory=partial(LapProblem, options=OPTIONS))
    for name, truth in TRUTH.items():
        p = result.parameter(name)
        assert abs(p.value - truth) <= p.se, (name, p.value, truth, p.se, p.verdict)
        assert p.se < 0.25 * abs(START[name] - truth), (name, p.se)
    # The lap-time Jacobian came from the sensitivities: no finite-difference solve.
    assert not any(kind.startswith("fd:") for kind in read_record(tmp_path / "real.h5")["kind"])
    assert result.solves == len(CASES) * result.evaluations
