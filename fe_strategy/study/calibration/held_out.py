"""The held-out cases of a calibration, solved as a study: the runner's chains, polish and best-lap rules.

At the fit, every held-out case becomes a case of one study on the calibration's track and mesh, with the
fitted values as its case fields.  ``run_study`` solves it as it solves any study (cold starts, warm chains
between neighbours, the boundary polish, the inclusion re-solves), so a held-out lap is the lap a user
gets with the fitted car, not one warm step from a fitted lap.  The study's results file sits beside the
calibration record (``<record>-held_out.h5``) and is written afresh at every fit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from fe_strategy.study import store as results
from fe_strategy.study.calibration.evaluate import SolveOutcome, SolveTask, outcome_of
from fe_strategy.study.calibration.spec import CalCase, ResolvedCalibration
from fe_strategy.study.runner import run_study
from fe_strategy.study.spec import parse_study, resolve_study

__all__ = ["held_out_path", "held_out_study", "solve_held_out"]


def held_out_path(record_path: Path) -> Path:
    """The held-out study's results file of a calibration record."""
    return record_path.with_name(f"{record_path.stem}-held_out.h5")


def _case(case: CalCase, values: dict[str, float]) -> dict[str, Any]:
    fields = {k: v for k, v in case.fields.items() if v is not None}
    fields.update({n: float(values[n]) for n in case.applies})
    if case.car_key:
        fields["car"] = case.car_key            # another car: its resolved reference
    return {"id": case.case_id, **fields}


def held_out_study(cal: ResolvedCalibration, values: dict[str, float]):
    """The held-out cases as a resolved study, with these values of the free parameters."""
    data = {"name": f"{cal.name}-held_out",
            "description": f"the held-out cases of calibration {cal.name}, at the fitted values",
            "track": cal.track_ref, "car": cal.car_ref,
            "mesh": cal.spec.mesh.model_dump(exclude_none=True),
            "cases": [_case(c, values) for c in cal.held_out_cases]}
    where = cal.path if cal.path is not None else Path(f"{cal.name}.toml")
    return resolve_study(parse_study(data, where), None)


def solve_held_out(cal: ResolvedCalibration, values: dict[str, float], record_path: Path, *, workers: int,
                   factory: Callable[..., Any], sectors: dict[str, list[tuple[float, float]]],
                   speed_points: dict[str, list[float]]) -> dict[str, SolveOutcome]:
    """Solve the held-out cases as a study; each case's outcome (its figures, or its failure) by case id.
    ``sectors`` and ``speed_points``: each case's sectors and speed-trace points, in its observations' order."""
    out = held_out_path(record_path)
    run = run_study(held_out_study(cal, values), out, force=True, workers=workers, problem_factory=factory)
    outcomes: dict[str, SolveOutcome] = {}
    for summary in run.summaries:
        case = next(c for c in cal.held_out_cases if c.case_id == summary.case_id)
        task = SolveTask(case.case_id, case.car_key, case.conditions(values), tuple(sectors[case.case_id]),
                         speed_points=tuple(speed_points[case.case_id]))
        if summary.ok and summary.has_trajectory:
            outcomes[case.case_id] = outcome_of(task, results.load_solution(out, case.case_id),
                                                warm=bool(summary.warm_start_from), wall_s=summary.solve_time_s)
        else:
            outcomes[case.case_id] = SolveOutcome(case.case_id, summary.status if not summary.ok else "failed",
                                                  summary.message or "no trajectory stored", warm=False)
    return outcomes
