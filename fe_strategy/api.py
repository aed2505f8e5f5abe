"""The curated Python API: a lap of one car on one circuit, solved and swept as the CLI does.

    import fe_strategy as fe
    lap = fe.Lap(fe.load_track("marrakesh"), fe.load_car("gen2"))   # or fe.Lap("marrakesh", "gen2")
    sol = lap.solve(fe.Conditions(power_mode="race", energy_cap_kwh=1.6))
    print(sol.lap_time_s, sol.energy_kwh, sol["u"].max())
    sweep = lap.sweep(energy_cap_kwh=[2.0, 1.8, 1.6])      # the study runner's warm chains
    print(sweep.lap_time_s, sweep.fit(degree=2).format())

``Lap.solve`` builds the NLP once (on first use) and re-solves it; ``Lap.sweep`` runs the cases through
the study runner (the same chains, warm starts, boundary polish and results file as ``fe-strategy
sweep energy``), so its laps equal the CLI's.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fe_strategy.data.arguments import as_car, as_track
from fe_strategy.data.cars import Car
from fe_strategy.data.track import Track
from fe_strategy.errors import OptionError
from fe_strategy.ocp.conditions import CONDITION_FIELDS, LapConditions, Phase
from fe_strategy.ocp.ipopt import SolverOptions
from fe_strategy.ocp.mesh import Mesh
from fe_strategy.ocp.problem import LapProblem
from fe_strategy.ocp.solution import LapSolution
from fe_strategy.strategy.curve_store import fit_file
from fe_strategy.strategy.energy_curve import EnergyCurve
from fe_strategy.study import store
from fe_strategy.study.runner import run_study
from fe_strategy.study.spec import ResolvedCase, ResolvedStudy, grid_case_id, parse_study

__all__ = ["Lap", "SweepResult"]


@dataclass
class SweepResult:
    """The laps of a sweep by its swept values, as stored in ``path``."""

    parameter: str
    values: list[Any]
    case_ids: list[str]
    path: Path
    solutions: dict[Any, LapSolution] = field(default_factory=dict)   # value -> lap (solved cases only)
    statuses: dict[Any, str] = field(default_factory=dict)           # value -> optimal / failed / ...

    @property
    def lap_time_s(self) -> dict[Any, float]:
        return {v: sol.lap_time_s for v, sol in self.solutions.items()}

    @property
    def energy_kwh(self) -> dict[Any, float]:
        return {v: sol.energy_kwh for v, sol in self.solutions.items()}

    def fit(self, degree: int = 4) -> EnergyCurve:
        """The lap-time curve t(E) of eq. 54a through the binding caps of an energy sweep (a SpecError
        if the points cannot carry that degree)."""
        if self.parameter != "energy_cap_kwh":
            raise OptionError("parameter", "{option}: only an energy_cap_kwh sweep has an energy curve")
        return fit_file(self.path, degree=degree, case_ids=self.case_ids).curve


class Lap:
    """One car on one circuit on one mesh (and phase layout): solve it, or sweep a condition.

    ``track`` and ``car``: a Track and a Car, or a shipped name or a path each (loaded with ``load_track`` and
    ``load_car``, as a study file's are); anything else is an OptionError naming the argument."""

    def __init__(self, track: Track | str | Path, car: Car | str | Path, mesh: Mesh | None = None,
                 phases: list[Phase] | None = None, options: SolverOptions | None = None):
        self.track, self.car = as_track(track), as_car(car)
        self.mesh = mesh or Mesh()
        self.phases = tuple(phases or ())
        self.options = options
        self._problem: LapProblem | None = None

    @property
    def problem(self) -> LapProblem:
        """The lap's NLP, built on first use and kept."""
        if self._problem is None:
            self._problem = LapProblem(self.track, self.car, self.mesh, list(self.phases), self.options)
        return self._problem

    def conditions(self, conditions: LapConditions | None = None, **fields_) -> LapConditions:
        """``conditions`` (default: race mode, no caps) with ``fields_`` set on top, resolved with the car."""
        base = conditions or LapConditions()
        unknown = sorted(set(fields_) - set(CONDITION_FIELDS) - {"power_mode"})
        if unknown:
            raise OptionError(unknown[0], "{option}: not a lap condition; conditions: "
                              + ", ".join(("power_mode", *CONDITION_FIELDS)))
        values = {**{k: getattr(base, k) for k in ("power_mode", *CONDITION_FIELDS)}, **fields_}
        if "power_limit_kw" in fields_:
            values["power_mode"] = fields_.get("power_mode")
        elif "power_mode" in fields_:
            values["power_limit_kw"] = None
        return LapConditions(**values).resolve(self.car)

    def solve(self, conditions: LapConditions | None = None, warm_start: LapSolution | None = None,
              **fields_) -> LapSolution:
        """The minimum-time lap under ``conditions`` (and/or condition fields given by name)."""
        return self.problem.solve(self.conditions(conditions, **fields_), warm_start)

    def sweep(self, conditions: LapConditions | None = None, *, out: str | Path | None = None, workers: int = 1,
              **swept) -> SweepResult:
        """One lap per value of one condition (``energy_cap_kwh=[2.0, 1.8]``), solved by the study runner:
        warm-started chains fixed by the values, the boundary polish, every case stored in ``out``
        (default: a temporary file) and reused from it when run again."""
        lists = {k: v for k, v in swept.items() if isinstance(v, list | tuple)}
        if len(lists) != 1:
            raise OptionError("sweep", "{option}: give exactly one condition with a list of values, e.g. "
                              "energy_cap_kwh=[2.0, 1.8, 1.6]")
        (parameter, values), = lists.items()
        fixed = {k: v for k, v in swept.items() if k != parameter}
        cases = []
        for index, value in enumerate(values):
            cond = self.conditions(conditions, **fixed, **{parameter: value})
            cases.append(ResolvedCase(case_id=grid_case_id({parameter: value}), index=index,
                                      fields={**cond.case_fields(), "car": self.car.name}, conditions=cond,
                                      car=self.car, car_ref=self.car.name, phases=self.phases))
        spec = parse_study({"name": "api_sweep", "track": self.track.name, "car": self.car.name},
                           require_cases=False)
        study = ResolvedStudy(spec=spec, path=None, track=self.track, track_ref=self.track.name, mesh=self.mesh,
                              cases=cases)
        if out is None:
            out = Path(tempfile.mkdtemp(prefix="fe_strategy_sweep_")) / "sweep.h5"
        # Serially the runner re-solves this lap's own NLP; worker processes build (load) their own.
        reuse = (lambda track, car, mesh, phases: self.problem) if workers == 1 else None
        run = run_study(study, out, workers=workers, problem_factory=reuse)
        result = SweepResult(parameter, list(values), [c.case_id for c in cases], run.path)
        by_id = {c.case_id: v for c, v in zip(cases, values, strict=True)}
        for summary in run.summaries:
            value = by_id[summary.case_id]
            result.statuses[value] = summary.status
            if summary.ok and summary.has_trajectory:
                result.solutions[value] = store.load_solution(run.path, summary.case_id)
        return result
